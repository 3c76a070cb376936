"""Low-pass differentiation of a tracked pose: velocity, acceleration, angular velocity.

A zero-phase Butterworth low-pass (``scipy.signal.sosfiltfilt``) is applied to the
position, and the derivatives are central differences of the smoothed series. The
cutoff far below the frame rate makes central differences exact to
``(2 pi f_c / fps)^2 / 6`` (below 1e-4 for the defaults).

Ends (impact, rest, gaps)
-------------------------
Zero-phase filters ring at the ends of a series: they see a step or a kink where
the data stop. Each contiguous piece of finite samples (and each piece between
the ``breaks`` the caller gives, e.g. the impact and the stop, where the
acceleration jumps) is therefore extended beyond both ends with a *local
polynomial* (degree :data:`END_POLY_DEGREE`) fitted by least squares to the
samples within :data:`END_WINDOW_PERIODS` cutoff periods of the end. The filter then
sees a series that continues with the value, slope and curvature it had at the
end, so it neither rings nor forces the acceleration to zero there (as odd,
point-reflective padding does). Filtering a polynomial of degree < 2N (N the
Butterworth order) leaves it unchanged, so the extension itself is not distorted.
The filter runs on the deviation from a cubic trend with the padded series' value
and slope at both ends, so that it does not start up on a slope. Where two pieces
meet at a break, both are extended by one joint fit that shares the value and the
slope there (a C1 knot, :func:`_knot_fit`); when the acceleration before the first
break is known (``first_break_accel``: free fall before an impact), that side takes it
instead of a cubic of its own.

Default cutoff
--------------
:func:`default_cutoff_hz` balances noise against signal: it is the cutoff at
which the position noise (the larger of the white estimate of
:func:`estimate_noise` and the noise at the filter's pass-band edge,
:func:`band_noise`, where the pose's correlated errors are), differentiated
twice through the filter, has an RMS of
:data:`DEFAULT_ACCEL_NOISE_FRACTION` of the signal's acceleration scale (the
largest acceleration of the series smoothed well below the cutoff, so that it is the
motion's and not the noise's). Because the noise power of the second
derivative grows as ``f_c^5``, the cutoff depends only on the fifth root of the
noise and the scale: a factor 2 error in the noise moves it by 15 %. For
0.1 px of pose noise at 0.5 mm/px, 40 kHz and a peak deceleration of 150 m/s^2
this gives about 200 Hz.

Local cutoff
------------
That cutoff is set by the *peak* deceleration (at the entry), but an impact's
deceleration falls by a factor 3-5 within a few centimetres, and there the same
noise is a 3-5 times larger fraction of the signal. :func:`local_cutoffs` applies the
same rule to the local scale (the largest deceleration within a cutoff period;
``differentiate(..., local_cutoff=True)``, which ``photoimpact process`` uses),
``f_c (A(t) / A_peak)^(2/5)``, down to :data:`LOCAL_MIN_FRACTION` of the base, and
keeps the base cutoff at the peak and at the breaks (the impact speed is the knot's
at the base cutoff). The output is interpolated, sample by sample, between the
outputs of a bank of fixed cutoffs (:data:`LOCAL_STEPS_PER_OCTAVE` per octave), each
filtered exactly as above. On the default study's tracked impacts the acceleration
error where the misses of f(z) were came from the pose (its errors against the bed's
grains while the intruder's top is out of the frame, 0.03 px in the filter's band),
not from the filter's rounding of the entry: applied to the *true* depth with each
run's cutoff, the same filter gives 129-131 of 135 f(z) bins within 10 %, the
tracked depth 120. The local cutoff, and the white noise estimate for the knots'
window rule (:func:`differentiate`), take the tracked depth's to 128.

Examples
--------
>>> import numpy as np
>>> fps = 40000.0
>>> t = np.arange(4000) / fps
>>> z = 3.0 * t - 20.0 * t ** 2
>>> zs, vz, az = differentiate(t, z, fps)
>>> bool(np.allclose(vz, 3.0 - 40.0 * t, atol=1e-6))
True
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit
from scipy import signal

#: Order N of the Butterworth low-pass; ``sosfiltfilt`` applies it twice, so the
#: zero-phase magnitude response is ``1 / (1 + (f/f_c)^(2N))`` (order 4: flat to
#: degree-7 polynomials, -80 dB per decade).
BUTTER_ORDER = 4
#: Target RMS of the noise part of the second derivative, as a fraction of the
#: signal's acceleration scale. Chosen on synthetic impacts with truth, noise against
#: the filter's bias: on the bench's four 40 kHz, 0.5 mm/px stacks the az error is
#: 1.5-2.9 % of the peak at 2 %, 0.5-1.1 % at 1 % and 0.3-0.9 % at 0.5 %, but at 0.5 %
#: the impact speed of tests/test_kinematics.py's stiff exact trajectory misses its
#: 0.25 % (the knot windows grow with the cutoff's period).
DEFAULT_ACCEL_NOISE_FRACTION = 0.01
#: Lowest cutoff, as a fraction of the frame rate (keeps the filter design well
#: conditioned for series that are pure noise).
MIN_CUTOFF_FRACTION = 2.0e-4
#: Highest cutoff, as a fraction of the frame rate (well below Nyquist, so central
#: differences of the smoothed series stay exact).
MAX_CUTOFF_FRACTION = 0.1
#: Degree of the local polynomial that extends each piece beyond its ends.
END_POLY_DEGREE = 2
#: Degree of the joint polynomial on each side of a break (value and slope shared):
#: cubic, so the jerk just after an impact does not bias the impact speed.
KNOT_POLY_DEGREE = 3
#: Length of the joint fit on each side of a break, in cutoff periods (with the
#: cubic model: impact-speed noise 0.16 % of v0 and bias < 0.1 % for 0.1 px pose
#: noise at 0.5 mm/px, 40 kHz, 3.5 m/s; measured in tests/test_kinematics.py).
KNOT_WINDOW_PERIODS = 2.0
#: Candidate knot windows on each side, as fractions of :data:`KNOT_WINDOW_PERIODS`
#: (longest first).
KNOT_WINDOW_FRACTIONS = (1.0, 0.7, 0.5, 0.35, 0.25)
#: Lepski's rule: a window's impact speed must agree with every shorter window's
#: within this many of the shorter one's standard errors.
KNOT_AGREEMENT_SIGMAS = 2.5
#: Bounds of the outlier rejection's passes, as multiples of ``outlier_bound``
#: (``differentiate(..., outlier_bound=...)``), loosest first: a glitch near a break
#: bends the knot fit there, and with it the smoothed series by more than the bound over
#: tens of samples around it; a first pass at the final bound took those good samples
#: for outliers too. Each pass takes the samples beyond its bound from the series as
#: measured, replaces them by the last pass's smoothed series and filters again.
OUTLIER_PASS_FACTORS = (4.0, 2.0, 1.0, 1.0)
#: Length of the end fit in cutoff periods (1/f_c): the filter's own memory.
END_WINDOW_PERIODS = 1.0
#: Length of the polynomial extension in cutoff periods: the filter's start-up
#: transient on the extension has decayed to ~1e-6 of the signal's slope by then.
PAD_PERIODS = 6.0
#: Fewest samples in an end fit.
MIN_END_SAMPLES = 8
#: Iterations of the cutoff <-> acceleration-scale fixed point (converges fast:
#: the cutoff moves with the fifth root of the scale).
CUTOFF_ITERATIONS = 3
#: The fixed point stops once a step moves the cutoff by less than this fraction.
#: Each step shrinks the next one ~10x (measured on tracked depths at 40 kHz:
#: 200 -> 248 -> 239.4 -> 239.3 Hz), so a step under 5 % leaves the cutoff within
#: ~0.5 % of the fixed point, where the acceleration noise (~f_c^2.5) moves ~1 %.
CUTOFF_TOLERANCE = 0.05
#: Normal-consistent MAD factor (1 / Phi^-1(3/4)).
MAD_TO_SIGMA = 1.482602218505602
#: Band noise (:func:`band_noise`): smoothing cutoff of the reference, as a fraction
#: of the cutoff being tried (the motion has no power left above it).
BAND_SMOOTH_FRACTION = 0.25
#: Band noise: lower edge of the band whose spectral density is measured, as a
#: fraction of the cutoff (the upper edge is the cutoff itself).
BAND_LOW_FRACTION = 0.5
#: Band noise: Welch segments span this many periods of the cutoff (or half the piece).
BAND_SEGMENT_PERIODS = 16.0
#: Band noise: fewest spectral bins across the band for a piece to count.
BAND_MIN_BINS = 2
#: Band noise: the band estimate replaces the white one only when it exceeds it by
#: more than this many of its own standard errors (Welch's mean over m independent
#: spectral values has a relative error 1/sqrt(m) in power, half that in amplitude;
#: on white noise the band estimate would otherwise lift the noise by its scatter).
BAND_EXCESS_SIGMAS = 3.0
#: Sum of squares of the third-difference stencil (1, -3, 3, -1): var(D^3 e) = 20 var(e).
THIRD_DIFF_VAR = 20.0
#: Local cutoff (:func:`local_cutoffs`): exponent of the local-to-peak acceleration ratio.
#: The cutoff of :func:`default_cutoff_hz` grows as the acceleration scale to the power
#: 2/5 (the noise power of the second derivative grows as ``f_c^5``), so this keeps the
#: acceleration noise the same fraction of the local deceleration as the base cutoff
#: keeps it of the peak.
LOCAL_SCALE_EXPONENT = 0.4
#: Local cutoff: lowest local cutoff, as a fraction of the base (peak) cutoff: a guard
#: for series whose acceleration nearly vanishes away from the peak. On the default
#: study's tracked impacts the rule itself stays above it (local over base cutoff: at
#: least 0.54, the flat nose's; 0.9-1 for the noses whose deceleration hardly falls),
#: so floors of 0.125-0.5 give the same f(z).
LOCAL_MIN_FRACTION = 0.25
#: Local cutoff: the local acceleration scale is the largest ``|a|`` of the base
#: smoothing within this many base cutoff periods on either side (the filter's memory:
#: a sample's smoothed value draws on about one period of the series around it).
LOCAL_SCALE_WINDOW_PERIODS = 1.0
#: Local cutoff: the octaves of the local cutoff are averaged over this many base
#: periods, so that the blended filter changes slowly against its own memory.
LOCAL_SMOOTH_PERIODS = 1.0
#: Local cutoff, second rule (:func:`ici_steps`, Katkovnik's intersection of confidence
#: intervals, the ICI form of Lepski's method): down the bank from the base cutoff, a
#: sample takes the lowest cutoff whose acceleration still agrees with every higher
#: one's within this many of their noise standard deviations (:func:`derivative_noise`):
#: where the deceleration changes slowly (late in a pointed nose's run it is still ~75 %
#: of its peak, so the first rule keeps the base cutoff) the lower cutoffs only remove
#: noise. 0 turns the rule off. Measured: the bench stacks' az error 0.41-1.21 -> 0.37-0.84 %
#: of the peak; f(z) bins within 10 %: default study 123 -> 125 of 135, paper-scale
#: 304 -> 309 of 313, h0 within 1.9 and 2.4 %. (With the cutoff's pilot at 100 Hz, the
#: default study's noise misread on three runs widened the intervals and the rule moved
#: h0 of s = 2 and 3 by +5.2 and +4.3 %.)
LOCAL_ICI_SIGMAS = 1.5
#: Lowest cutoff of the second rule, as a fraction of the base (two octaves: the bank's
#: lowest member; the rule's intervals, not this floor, stop it on the bench stacks).
LOCAL_ICI_MIN_FRACTION = 0.25
#: Local cutoff: the bank of fixed cutoffs between which the output is interpolated
#: has this many members per octave (neighbours 19 % apart: their outputs differ by
#: a small fraction of either's smoothing, so the interpolation is close to a filter of
#: the intermediate cutoff).
LOCAL_STEPS_PER_OCTAVE = 4


def _runs(finite: np.ndarray, breaks) -> list[tuple[int, int, float]]:
    """Pieces ``(a, b, knot)``: index ranges [a, b) of finite samples, also cut at ``breaks``.

    ``knot`` is the (fractional) break position where a piece starts after a
    break, else ``a``.
    """
    n = len(finite)
    edges = np.diff(np.concatenate([[0], finite.astype(np.int8), [0]]))
    runs = list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))
    cuts = {}
    if breaks is not None:
        for brk in np.atleast_1d(np.asarray(breaks, float)):
            if np.isfinite(brk) and 0 < math.ceil(brk) < n:
                cuts[int(math.ceil(brk))] = float(brk)
    out = []
    for a, b in runs:
        inner = sorted(k for k in cuts if a < k < b)
        bounds = [int(a)] + inner + [int(b)]
        for i in range(len(bounds) - 1):
            lo = bounds[i]
            out.append((lo, bounds[i + 1], cuts.get(lo, float(lo)) if i > 0 else float(lo)))
    return out


def estimate_noise(y, breaks=None) -> float:
    """Standard deviation of white noise on a smooth series, from its third differences.

    The third difference of a smooth signal sampled far above its bandwidth is
    negligible, and that of white noise of variance ``s^2`` has variance ``20 s^2``;
    a median absolute deviation makes the estimate robust to the few samples where
    the signal itself jumps (impact, stop).

    Parameters
    ----------
    y : array_like
        The series (NaN where missing; pieces are taken separately).
    breaks : array_like of float, optional
        Sample positions where the signal may be discontinuous (see :func:`differentiate`).

    Returns
    -------
    float
        Noise standard deviation in the units of ``y`` (NaN with fewer than 8 samples).
    """
    y = np.asarray(y, float)
    parts = []
    for a, b, _ in _runs(np.isfinite(y), breaks):
        if b - a >= 4:
            seg = y[a:b]
            parts.append(seg[3:] - 3.0 * seg[2:-1] + 3.0 * seg[1:-2] - seg[:-3])
    if not parts:
        return float("nan")
    d3 = np.concatenate(parts)
    if len(d3) < 5:
        return float("nan")
    mad = np.median(np.abs(d3 - np.median(d3)))
    return float(MAD_TO_SIGMA * mad / math.sqrt(THIRD_DIFF_VAR))


def _noise_gain(power: int, order: int) -> float:
    """``int_0^inf x^power / (1 + x^(2 order))^2 dx`` (zero-phase Butterworth, twice).

    Closed form: with ``p = (power + 1) / (2 order)``,
    ``(1 - p) pi / (2 order sin(pi p))`` (a Beta integral).
    """
    p = (power + 1) / (2.0 * order)
    return (1.0 - p) * math.pi / (2.0 * order * math.sin(math.pi * p))


def derivative_noise(noise, cutoff_hz, fps, deriv=2, order=BUTTER_ORDER) -> float:
    """RMS of the noise part of the ``deriv``-th derivative after the low-pass.

    Parameters
    ----------
    noise : float
        White noise standard deviation of the samples (units of y).
    cutoff_hz, fps : float
        Cutoff and sampling rate [Hz].
    deriv : int
        0 (value), 1 (velocity) or 2 (acceleration).
    order : int
        Butterworth order.

    Returns
    -------
    float
        Units of y / s^deriv.
    """
    gain = _noise_gain(2 * deriv, order)
    var = noise ** 2 * (2.0 / fps) * (2 * math.pi) ** (2 * deriv) * cutoff_hz ** (2 * deriv + 1) * gain
    return math.sqrt(var)


def default_cutoff_hz(fps, noise, accel_scale, *,
                      accel_noise_fraction=DEFAULT_ACCEL_NOISE_FRACTION,
                      order=BUTTER_ORDER) -> float:
    """Default low-pass cutoff from the frame rate, the noise and the signal's scale.

    The cutoff at which the noise part of the smoothed second derivative has an
    RMS of ``accel_noise_fraction * accel_scale``::

        f_c = [ (eps A)^2 fps / (2 (2 pi)^4 s^2 G) ]^(1/5)

    with ``G = int x^4 / (1 + x^(2N))^2 dx`` for the zero-phase Butterworth of
    order N, clipped to ``[MIN_CUTOFF_FRACTION, MAX_CUTOFF_FRACTION] * fps``.

    Parameters
    ----------
    fps : float
        Frame rate [Hz].
    noise : float
        White noise standard deviation of the samples (e.g. px or m), from
        :func:`estimate_noise`.
    accel_scale : float
        Acceleration scale of the signal in the same length unit per s^2 (e.g. the
        peak deceleration).
    accel_noise_fraction : float
        Target noise-to-scale ratio of the second derivative.
    order : int
        Butterworth order.

    Returns
    -------
    float
        Cutoff [Hz].
    """
    fps = float(fps)
    lo, hi = MIN_CUTOFF_FRACTION * fps, MAX_CUTOFF_FRACTION * fps
    if not (np.isfinite(noise) and np.isfinite(accel_scale)):
        return lo
    if noise <= 0:
        return hi
    if accel_scale <= 0:
        return lo
    target = accel_noise_fraction * accel_scale
    fc5 = target ** 2 * fps / (2.0 * (2 * math.pi) ** 4 * noise ** 2 * _noise_gain(4, order))
    fc = fc5 ** 0.2
    return float(min(max(fc, lo), hi))


def cutoff_problem(cutoff_hz: float, fps: float) -> str | None:
    """Why ``cutoff_hz`` cannot be a low-pass cutoff at ``fps`` frames/s (None if it can).

    A cutoff must lie below half the frame rate (Nyquist) and at or above
    :data:`MIN_CUTOFF_FRACTION` of it, where the filter's design is still well
    conditioned.
    """
    lo, hi = MIN_CUTOFF_FRACTION * fps, 0.5 * fps
    if not (math.isfinite(cutoff_hz) and lo <= cutoff_hz < hi):
        return (f"must be at least {lo:g} Hz and below half the frame rate, {hi:g} Hz, at "
                f"{fps:g} frames/s; got {cutoff_hz:g}")
    return None


def _end_fit(y: np.ndarray, a: int, b: int, n_fit: int, at_start: bool):
    """Local polynomial at one free end of the piece ``y[a:b]``.

    Returns ``(origin, scale, coeffs)``: the extension is
    ``polyval((i - origin) / scale, coeffs)`` at absolute sample index ``i``.
    """
    m = min(n_fit, b - a)
    deg = min(END_POLY_DEGREE, m - 1)
    idx = np.arange(a, a + m) if at_start else np.arange(b - m, b)
    origin = float(a if at_start else b - 1)
    c = np.polynomial.polynomial.polyfit((idx - origin) / n_fit, y[idx], deg)
    return origin, n_fit, c


@njit(cache=True, nogil=True)
def _knot_moments(y, l0, l1, r0, r1, knot, n_max, scale, degree, q2_left):  # pragma: no cover
    """Power sums of the samples on both sides of a break, nearest the break first.

    The C1-knot model's normal equations for any window (the ``n`` samples nearest
    the break on a side) are sums of ``x^p`` and ``x^p y`` over the window, so the
    running sums over the longest window give every shorter window's in O(1): the
    Lepski search of :func:`_knot_fit` solves eleven 6 x 6 systems instead of eleven
    least-squares problems of up to ~3,000 rows (with ``x`` within [-1, 1] and
    degree 3 the normal equations lose nothing: condition ~1e5).

    The left side is ``y[l0:l1]`` read from ``l1 - 1`` down, the right ``y[r0:r1]``
    from ``r0`` up, each at most ``n_max`` samples; ``x = (i - knot) / scale``. A finite
    ``q2_left`` is a known ``x^2`` term of the left side, taken off its samples first.
    Returns ``sxx0, sxy0, sxx1, sxy1``: row ``q`` holds the sums over the ``q + 1``
    samples nearest the break of ``x^0 .. x^(2 degree)`` and of ``x^0 .. x^degree``
    times ``y``. Compiled, with numpy's operations in numpy's order (``np.vander``'s
    running products, ``np.cumsum``'s running sums): the same sums, bit for bit.
    """
    n_pow = 2 * degree + 1
    m0 = l1 - max(l0, l1 - n_max)
    m1 = min(r1, r0 + n_max) - r0
    sxx0 = np.empty((max(m0, 0), n_pow))
    sxy0 = np.empty((max(m0, 0), degree + 1))
    sxx1 = np.empty((max(m1, 0), n_pow))
    sxy1 = np.empty((max(m1, 0), degree + 1))
    for side in range(2):
        m = m0 if side == 0 else m1
        sxx = sxx0 if side == 0 else sxx1
        sxy = sxy0 if side == 0 else sxy1
        for q in range(m):
            i = l1 - 1 - q if side == 0 else r0 + q
            x = (float(i) - knot) / scale
            yi = y[i]
            if side == 0 and math.isfinite(q2_left):
                yi = yi - q2_left * x * x
            p = 1.0
            for k in range(n_pow):
                if k == 1:
                    p = x
                elif k > 1:
                    p = p * x
                sxx[q, k] = p if q == 0 else sxx[q - 1, k] + p
                if k <= degree:
                    py = p * yi
                    sxy[q, k] = py if q == 0 else sxy[q - 1, k] + py
    return sxx0, sxy0, sxx1, sxy1


@njit(cache=True, nogil=True)
def _knot_system(sxx0, sxy0, m0, sxx1, sxy1, m1, degree, deg_left):
    """Normal equations of the C1-knot model over the ``m0`` / ``m1`` samples nearest the
    break (running sums of :func:`_knot_moments`), solved.

    Columns: ``x^0`` and ``x^1`` on both sides, then ``x^k`` (2 <= k <= ``deg_left``) left,
    then (2 <= k <= ``degree``) right.
    Compiled: as numpy calls on 6 x 6 arrays the eleven solves of a knot cost ~0.6 ms.

    Returns
    -------
    coef : ndarray, cov : ndarray (the inverse of the normal matrix),
    powers, sides : ndarray of int (side -1: both)
    """
    nb_max = 2 + 2 * max(degree - 1, 0)
    pw = np.empty(nb_max, np.int64)
    sd = np.empty(nb_max, np.int64)
    pw[0], sd[0], pw[1], sd[1] = 0, -1, 1, -1
    nb = 2
    for k in range(2, min(deg_left, m0 - 1) + 1):
        pw[nb], sd[nb] = k, 0
        nb += 1
    for k in range(2, min(degree, m1 - 1) + 1):
        pw[nb], sd[nb] = k, 1
        nb += 1
    mat = np.zeros((nb, nb))
    vec = np.zeros(nb)
    for side in range(2):
        m = m0 if side == 0 else m1
        if m <= 0:
            continue
        sxx = sxx0 if side == 0 else sxx1
        sxy = sxy0 if side == 0 else sxy1
        for a in range(nb):
            if sd[a] != -1 and sd[a] != side:
                continue
            vec[a] += sxy[m - 1, pw[a]]
            for b in range(nb):
                if sd[b] == -1 or sd[b] == side:
                    mat[a, b] += sxx[m - 1, pw[a] + pw[b]]
    cov = np.linalg.inv(mat)
    coef = cov @ vec
    return coef, cov, pw[:nb].copy(), sd[:nb].copy()


@njit(cache=True, nogil=True)
def _knot_windows(sxx0, sxy0, sxx1, sxy1, ns, degree, deg_left, n_fit, noise,
                  right_curvature):  # pragma: no cover
    """The windows ``(n_left, n_right)`` that :func:`_knot_fit`'s Lepski search picks.

    The right side first (the left at its longest), then the left: for each window
    length in ``ns`` (longest first) that leaves more samples than coefficients, the
    slope at the knot and its standard error from :func:`_knot_system` (the running
    sums of :func:`_knot_moments`), then Lepski's rule: the longest window whose
    slope agrees with every shorter one's within ``KNOT_AGREEMENT_SIGMAS`` of the
    shorter one's standard error (the shortest if none does). With ``right_curvature``
    the right side's windows are compared by the right side's ``x^2`` coefficient
    instead of the slope (the acceleration just after the knot). Compiled: as Python
    around the compiled solves, ten solves cost ~0.25 ms a knot (42 knots a
    trajectory), mostly call overhead; the same arithmetic, so the same windows.
    """
    n_left = ns[0]
    n_right = ns[0]
    k = ns.shape[0]
    slopes = np.empty(k)
    ses = np.empty(k)
    wins = np.empty(k, np.int64)
    for side in range(2):                  # 0: the right side, 1: the left
        m = 0
        for q in range(k):
            nl, nr = (n_left, ns[q]) if side == 0 else (ns[q], n_right)
            m0 = min(nl, sxx0.shape[0])
            m1 = min(nr, sxx1.shape[0])
            n_cols = 2 + max(0, min(deg_left, m0 - 1) - 1) + max(0, min(degree, m1 - 1) - 1)
            if m0 + m1 <= n_cols:
                continue
            coef, cov, pw, sd = _knot_system(sxx0, sxy0, m0, sxx1, sxy1, m1, degree, deg_left)
            c = 1                          # the slope's column, or the right x^2's
            if right_curvature and side == 0:
                for col in range(pw.shape[0]):
                    if pw[col] == 2 and sd[col] == 1:
                        c = col
            se = noise * math.sqrt(max(cov[c, c], 0.0))
            slopes[m] = coef[c] / n_fit
            ses[m] = se / n_fit
            wins[m] = ns[q]
            m += 1
        if m > 1:
            pick = m - 1
            for i in range(m):
                agree = True
                for j in range(i + 1, m):
                    if not abs(slopes[i] - slopes[j]) <= KNOT_AGREEMENT_SIGMAS * ses[j]:
                        agree = False
                        break
                if agree:
                    pick = i
                    break
            if side == 0:
                n_right = wins[pick]
            else:
                n_left = wins[pick]
    return n_left, n_right


@njit(cache=True, nogil=True)
def _knot_fit(y, l0, l1, r0, r1, knot, n_fit, ns, degree, noise, q2_left, left_c,
              right_c):  # pragma: no cover
    """Joint fit across a break where only the second derivative may jump (C1 knot).

    Model, with ``x = (i - knot) / n_fit``: ``c0 + c1 x + sum_k cL_k x^k`` left of the
    knot and ``c0 + c1 x + sum_k cR_k x^k`` right of it (k = 2..degree; value and
    slope shared). Sharing the value and slope halves the noise of the velocity at
    the break (the impact speed) compared with one-sided fits.

    Each side's window is chosen by Lepski's rule among the lengths ``ns``
    (:data:`KNOT_WINDOW_FRACTIONS` of ``n_fit``; the right side first, with the left
    at full length, then the left; :func:`_knot_windows`): the longest window whose
    slope at the knot agrees with the slope of every shorter window within
    :data:`KNOT_AGREEMENT_SIGMAS` of the shorter one's standard error (from the white
    ``noise``; NaN: the longest windows). A long window beats the noise down; it is
    given up on the side where the signal changes faster than the polynomial follows
    (the drag transient of a flat nose relaxes within ~2 ms of impact), while the
    other side (free fall, rest) keeps its long window.

    A finite ``q2_left`` is the left side's ``x^2`` coefficient, known (free fall
    before an impact): the left side is then ``c0 + c1 x + q2_left x^2``, with only the
    shared value and slope fitted, and the right side's window is chosen by the
    agreement of its acceleration at the knot instead of the slope (the slope is held
    by the free fall's long window; the deceleration at the entry is what a short
    window must not lose, and what a long one bends).

    The left piece is ``y[l0:l1]``, the right ``y[r0:r1]``. Writes the coefficients
    of the extensions, in ``x``, of the left piece beyond its end into ``left_c`` and
    of the right piece before its start into ``right_c`` (``degree + 1`` each).
    """
    n_max = ns[0]
    for q in range(ns.shape[0]):
        n_max = max(n_max, ns[q])
    known = math.isfinite(q2_left)
    deg_left = 1 if known else degree
    sxx0, sxy0, sxx1, sxy1 = _knot_moments(y, l0, l1, r0, r1, knot, n_max, n_fit, degree,
                                           q2_left)
    n_left = ns[0]
    n_right = ns[0]
    if math.isfinite(noise) and noise > 0:
        n_left, n_right = _knot_windows(sxx0, sxy0, sxx1, sxy1, ns, degree, deg_left, n_fit,
                                        noise, known)
    coef, _, powers, sides = _knot_system(sxx0, sxy0, min(n_left, sxx0.shape[0]), sxx1, sxy1,
                                          min(n_right, sxx1.shape[0]), degree, deg_left)
    for k in range(degree + 1):
        left_c[k] = 0.0
        right_c[k] = 0.0
    for q in range(coef.shape[0]):
        k = powers[q]
        if k < 2:
            left_c[k] = coef[q]
            right_c[k] = coef[q]
        elif sides[q] == 0:
            left_c[k] = coef[q]
        else:
            right_c[k] = coef[q]
    if known:
        left_c[2] = q2_left


def _short_piece(seg: np.ndarray, dt: float):
    """One least-squares polynomial over a piece too short for the filter."""
    n = len(seg)
    deg = min(END_POLY_DEGREE, n - 1)
    if deg < 1:
        return seg.copy(), np.full(n, np.nan), np.full(n, np.nan)
    x = (np.arange(n) - 0.5 * (n - 1)) / max(n - 1, 1)
    poly = np.polynomial.polynomial
    c = poly.polyfit(x, seg, deg)
    scale = 1.0 / (max(n - 1, 1) * dt)
    c1 = poly.polyder(c)
    d2 = poly.polyval(x, poly.polyder(c1)) * scale ** 2 if deg >= 2 else np.full(n, np.nan)
    return poly.polyval(x, c), poly.polyval(x, c1) * scale, d2


class _Sos:
    """A Butterworth low-pass as second-order sections, with its steady-state initial
    conditions (``scipy.signal.sosfilt_zi``) and the odd padding ``sosfiltfilt`` uses."""

    def __init__(self, order: int, cutoff_hz: float, fps: float):
        self.sos = signal.butter(order, cutoff_hz, fs=fps, output="sos")
        self.zi = signal.sosfilt_zi(self.sos)
        n_sections = self.sos.shape[0]
        ntaps = 2 * n_sections + 1 - min(int((self.sos[:, 2] == 0).sum()),
                                         int((self.sos[:, 5] == 0).sum()))
        self.edge = 3 * ntaps


#: Pilot cutoff of the default cutoff's fixed point [Hz] (clipped to
#: ``[MIN_CUTOFF_FRACTION, MAX_CUTOFF_FRACTION] * fps``). The first band noise
#: (:func:`band_noise`) is measured against the series smoothed at a quarter of it, and
#: the fixed point only lowers the noise after that step, so the pilot must sit where the
#: motion's leak into the band is below the pose's own band noise. The leak is the
#: motion's (an impact lasts tens of ms whatever the camera), not the frame rate's: on
#: the default study's noise-free true depths (20 kHz) the band reads 44-196 um at
#: 100 Hz and 1-6 um at 200 Hz, against the tracked depths' 4-16 um at 200 Hz. A pilot
#: of 0.5 % of the frame rate (100 Hz there) took the leak for noise on 3 of 24 runs
#: (0.13-0.28 px for a tracked error of 0.005-0.02 px; cutoffs 78-96 Hz instead of
#: 170-200).
PILOT_CUTOFF_HZ = 200.0
#: Filter designs kept (:func:`_sos_design`): the fixed point's first smoothing (every
#: series of every trajectory starts with it) and a run's bank of local cutoffs, which the
#: depth, x and theta share (:func:`_apply_local`, :func:`_ici_cutoffs`: up to nine
#: cutoffs a run). Designing them took ~40 % of the derivatives' time, 1-2 ms a design.
SOS_CACHE_SIZE = 64


def _pilot_hz(fps: float) -> float:
    """:data:`PILOT_CUTOFF_HZ` within the cutoff bounds of a series sampled at ``fps``."""
    return float(min(max(PILOT_CUTOFF_HZ, MIN_CUTOFF_FRACTION * fps), MAX_CUTOFF_FRACTION * fps))


@functools.lru_cache(maxsize=SOS_CACHE_SIZE)
def _sos_design(order: int, cutoff_hz: float, fps: float) -> _Sos:
    """:class:`_Sos` of these exact arguments, designed once (~0.9 ms a design; the
    arrays are never written to)."""
    return _Sos(order, cutoff_hz, fps)


def _filter(order: int, cutoff_hz: float, fps: float) -> _Sos:
    """The low-pass of :func:`_apply`, from the cache of designs (:func:`_sos_design`)."""
    return _sos_design(int(order), float(cutoff_hz), float(fps))


@njit(cache=True, nogil=True)
def _sos_pass(sos, x, zi, out):  # pragma: no cover - compiled
    """``scipy.signal.sosfilt(sos, x, zi=zi)[0]`` into ``out``: the same direct-form II
    transposed sections, the same operations in the same order (the same bits), without
    scipy's argument handling (~0.1 ms of a call's ~0.12 ms on a few thousand samples)."""
    ns = sos.shape[0]
    z0 = np.empty(ns)
    z1 = np.empty(ns)
    for s in range(ns):
        z0[s] = zi[s, 0]
        z1[s] = zi[s, 1]
    for n in range(x.shape[0]):
        xc = x[n]
        for s in range(ns):
            xn = sos[s, 0] * xc + z0[s]
            z0[s] = sos[s, 1] * xc - sos[s, 4] * xn + z1[s]
            z1[s] = sos[s, 2] * xc - sos[s, 5] * xn
            xc = xn
        out[n] = xc


@njit(cache=True, nogil=True)
def _filtfilt(sos, zi, edge, x, out):  # pragma: no cover - compiled
    """``scipy.signal.sosfiltfilt(sos, x)`` (its default odd padding) into ``out``, the
    same operations: the odd extension by ``edge`` samples, :func:`_sos_pass` forward
    and backward, each from the steady state ``zi`` scaled by its first sample. Written
    out so that the initial conditions are computed once per filter rather than once per
    call, without scipy's argument checks (~0.6 ms a call there, of which the two passes
    are ~0.15 ms), and without the GIL; ``x`` must be longer than ``edge`` (the pieces'
    padding sees to it). ``tests/test_kinematics.py`` checks it against scipy, bit for
    bit."""
    n = edge
    m = x.shape[0]
    ext = np.empty(m + 2 * n)
    x0 = 2 * x[0]
    x1 = 2 * x[m - 1]
    for k in range(n):
        ext[k] = x0 - x[n - k]
        ext[n + m + k] = x1 - x[m - 2 - k]
    for k in range(m):
        ext[n + k] = x[k]
    y = np.empty_like(ext)
    _sos_pass(sos, ext, zi * ext[0], y)
    back = y[::-1].copy()
    _sos_pass(sos, back, zi * back[0], y)
    for k in range(m):
        out[k] = y[m + n - 1 - k]


@njit(cache=True, nogil=True)
def _polyval(x, c):  # pragma: no cover - compiled
    """``numpy.polynomial.polynomial.polyval(x, c)`` for a number, the same operations
    (Horner's scheme from ``c[-1] + x * 0``)."""
    v = c[c.shape[0] - 1] + x * 0.0
    for i in range(2, c.shape[0] + 1):
        v = c[c.shape[0] - i] + v * x
    return v


@njit(cache=True, nogil=True)
def _polyval_der(x, c):  # pragma: no cover - compiled
    """``polyval(x, polyder(c))`` (numpy.polynomial.polynomial), the same operations."""
    n = c.shape[0]
    if n <= 1:
        return _polyval(x, c[:1] * 0.0)
    der = np.empty(n - 1)
    for j in range(n - 1, 0, -1):
        der[j - 1] = j * (c[j] * 1.0)
    return _polyval(x, der)


@njit(cache=True, nogil=True)
def _smooth_piece(y, a, b, dt, sos, zi, edge, n_pad, head_at, head_c, tail_at, tail_c, ys, d1,
                  d2):  # pragma: no cover - compiled
    """Filter and differentiate ``y[a:b]`` extended by the polynomials ``head``/``tail``
    into ``ys``, ``d1``, ``d2`` (their ``[a:b]``).

    ``head_at`` = (origin, scale) and ``head_c`` its coefficients: the extension is
    ``polyval((i - origin) / scale, head_c)`` at sample ``i`` (likewise the tail).
    The filter starts from the steady state of a constant input: a series that
    starts or ends on a slope makes it ring (amplitude ~ slope / (2 pi f_c)), and
    the padding damps that less than its second derivative needs (0.5 % of the
    deceleration at the ends when v / |a| = 10 s). So the deviation from the cubic
    with the padded series' value and slope at both ends is filtered, and the
    cubic, which the filter passes unchanged (degree < 2N), is added back.
    Compiled, with numpy's operations in numpy's order.
    """
    n = b - a
    m = n + 2 * n_pad
    padded = np.empty(m)
    for k in range(n_pad):
        padded[k] = _polyval((float(a - n_pad + k) - head_at[0]) / head_at[1], head_c)
        padded[n_pad + n + k] = _polyval((float(b + k) - tail_at[0]) / tail_at[1], tail_c)
    for k in range(n):
        padded[n_pad + k] = y[a + k]
    s0 = _polyval_der((float(a - n_pad) - head_at[0]) / head_at[1], head_c) / head_at[1]
    s1 = _polyval_der((float(b + n_pad - 1) - tail_at[0]) / tail_at[1], tail_c) / tail_at[1]
    span = m - 1.0
    trend = np.empty(m)
    _cubic_trend(padded[0], padded[m - 1], span * s0, span * s1, trend)
    smooth = np.empty(m)
    _filtfilt(sos, zi, edge, padded - trend, smooth)
    smooth += trend
    g1 = np.empty(m)
    g2 = np.empty(m)
    _gradient(smooth, dt, g1)
    _gradient(g1, dt, g2)
    for k in range(n):
        ys[a + k] = smooth[n_pad + k]
        d1[a + k] = g1[n_pad + k]
        d2[a + k] = g2[n_pad + k]


@njit(cache=True, nogil=True)
def _cubic_trend(y0, y1, g0, g1, out):  # pragma: no cover - compiled
    """The cubic Hermite trend of :func:`_smooth_piece` into ``out`` (m,): value ``y0``
    and scaled slope ``g0`` at ``u = 0``, ``y1`` and ``g1`` at ``u = 1``,
    ``u = i / (m - 1)``; numpy's operations on the whole array in the same order,
    one sample at a time (the same values; a dozen temporaries fewer)."""
    m = out.shape[0]
    span = m - 1.0
    for i in range(m):
        u = i / span
        v = u - 1.0
        out[i] = (((2.0 * u - 3.0) * u * u + 1.0) * y0 + v * v * u * g0
                  + (3.0 - 2.0 * u) * u * u * y1 + v * u * u * g1)


@njit(cache=True, nogil=True)
def _gradient(f, dt, out):  # pragma: no cover - compiled
    """``np.gradient(f, dt)`` into ``out`` (central differences inside, one-sided at the
    two ends; at least 2 samples), the same operations."""
    n = f.shape[0]
    for i in range(1, n - 1):
        out[i] = (f[i + 1] - f[i - 1]) / (2.0 * dt)
    out[0] = (f[1] - f[0]) / dt
    out[n - 1] = (f[n - 1] - f[n - 2]) / dt


def _apply(y, dt, fps, cutoff_hz, runs, order, noise=float("nan"), before=None):
    """Filter every piece; returns the smoothed series, derivatives and the end window.

    ``before``: ``(break, accel)``, the known second derivative of the piece that ends
    at that break (:func:`differentiate`'s ``first_break_accel``), or None.

    The end fits (least squares, numpy's) and the pieces too short to filter are
    done here; the knots and the filtering of every piece in one compiled call
    (:func:`_apply_pieces`), which releases the GIL: the derivatives run on a thread
    beside the force and cluster workers, and as ~60 numpy calls a filter pass they
    held it for ~1 ms a pass, 28 passes a trajectory.
    """
    f = _filter(order, cutoff_hz, fps)
    period = fps / cutoff_hz
    n_fit = _end_samples(fps, cutoff_hz)
    n_knot = max(MIN_END_SAMPLES, int(round(KNOT_WINDOW_PERIODS * period)))
    n_pad = max(n_fit, int(math.ceil(PAD_PERIODS * period)))
    n = len(y)
    ys, d1, d2 = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    m = len(runs)
    long = np.array([b - a >= MIN_END_SAMPLES for a, b, _ in runs], bool)
    # a C1 knot between two long pieces that meet at a break (not a gap)
    knot_after = np.array([j < m - 1 and runs[j][1] == runs[j + 1][0] and long[j]
                           and long[j + 1] for j in range(m)], bool)
    ends = np.zeros((m, 2, 2))
    coef = np.zeros((m, 2, KNOT_POLY_DEGREE + 1))
    n_coef = np.full((m, 2), KNOT_POLY_DEGREE + 1, np.int64)
    for j, (a, b, _) in enumerate(runs):
        if not long[j]:
            ys[a:b], d1[a:b], d2[a:b] = _short_piece(y[a:b], dt)
            continue
        for side, joined in ((0, j > 0 and knot_after[j - 1]), (1, knot_after[j])):
            if not joined:
                origin, scale, c = _end_fit(y, a, b, n_fit, side == 0)
                ends[j, side] = origin, scale
                coef[j, side, :len(c)] = c
                n_coef[j, side] = len(c)
    ns = np.array([max(MIN_END_SAMPLES, int(round(fr * n_knot))) for fr in KNOT_WINDOW_FRACTIONS],
                  np.int64)
    # the known x^2 term of a knot's left side, x = (i - knot) / n_knot
    q2 = np.full(m, np.nan)
    if before is not None:
        for j in range(m - 1):
            if knot_after[j] and runs[j + 1][2] == before[0]:
                q2[j] = 0.5 * before[1] * (n_knot * dt) ** 2
    bounds = np.array([[a, b] for a, b, _ in runs], np.int64).reshape(m, 2)
    knots = np.array([k for _, _, k in runs], float)
    _apply_pieces(np.ascontiguousarray(y, dtype=float), float(dt), f.sos, f.zi, int(f.edge),
                  int(n_knot), int(n_pad), bounds, knots, long, knot_after, q2, ns,
                  KNOT_POLY_DEGREE, float(noise), ends, coef, n_coef, ys, d1, d2)
    return ys, d1, d2, n_fit


@njit(cache=True, nogil=True)
def _apply_pieces(y, dt, sos, zi, edge, n_knot, n_pad, bounds, knots, long, knot_after, q2, ns,
                  degree, noise, ends, coef, n_coef, ys, d1, d2):  # pragma: no cover - compiled
    """The knots (:func:`_knot_fit`) and the filtering (:func:`_smooth_piece`) of
    :func:`_apply`'s long pieces. ``ends[j, 0 | 1]`` = (origin, scale) and ``coef[j, 0 | 1,
    :n_coef]`` are piece ``j``'s head and tail extensions: the end fits given, the
    knots' written here (``q2[j]``: the known ``x^2`` term of the left side of the knot
    after piece ``j``, NaN where none)."""
    m = bounds.shape[0]
    for j in range(m - 1):
        if knot_after[j]:
            _knot_fit(y, bounds[j, 0], bounds[j, 1], bounds[j + 1, 0], bounds[j + 1, 1],
                      knots[j + 1], n_knot, ns, degree, noise, q2[j], coef[j, 1],
                      coef[j + 1, 0])
            for side, jj in ((1, j), (0, j + 1)):
                ends[jj, side, 0] = knots[j + 1]
                ends[jj, side, 1] = n_knot
                n_coef[jj, side] = degree + 1
    for j in range(m):
        if long[j]:
            _smooth_piece(y, bounds[j, 0], bounds[j, 1], dt, sos, zi, edge, n_pad, ends[j, 0],
                          coef[j, 0, :n_coef[j, 0]], ends[j, 1], coef[j, 1, :n_coef[j, 1]], ys,
                          d1, d2)


def band_noise(y, smooth, fps, cutoff_hz, runs, noise_white) -> float:
    """White-noise equivalent of the noise just below ``cutoff_hz``.

    Pose errors are not white: the grain texture that an edge probe sees changes
    slowly as the intruder moves, so the errors are correlated over many frames and
    their spectral density below ~1 kHz exceeds what the third differences (which
    weigh the highest frequencies) report; it is that band, the filter's pass-band
    edge, whose noise reaches the acceleration. ``smooth`` is the series smoothed at
    ``BAND_SMOOTH_FRACTION * cutoff_hz`` (:func:`_apply`; well below the cutoff the
    motion has little power left, though some leaks into the residual); the
    residual's one-sided spectral density ``P`` is averaged over
    ``[BAND_LOW_FRACTION, 1] * cutoff_hz`` (Welch, scipy.signal), and the white
    noise of the same density, ``sqrt(P fps / 2)``, is returned.

    Returns
    -------
    float
        Noise standard deviation (units of y): ``noise_white`` where the band does
        not exceed it beyond its own scatter (:data:`BAND_EXCESS_SIGMAS`), NaN when
        no piece is long enough to resolve the band.
    """
    from scipy.signal import welch

    want = int(2 ** math.ceil(math.log2(BAND_SEGMENT_PERIODS * fps / cutoff_hz)))
    num = den = 0.0
    m = 0          # independent spectral values averaged (bins x disjoint segments)
    for a, b, _ in runs:
        res = (y[a:b] - smooth[a:b])
        res = res[np.isfinite(res)]
        # segments as long as the piece allows (down to one): a piece too short for
        # BAND_SEGMENT_PERIODS still resolves the band with fewer, noisier segments,
        # and falling back to the white estimate there would drop the noise ~10x at
        # one cutoff and not the next (measured: the fixed point then jumps 150 -> 430 Hz)
        nper = min(want, int(2 ** math.floor(math.log2(max(len(res), 2)))))
        if fps / nper > (1.0 - BAND_LOW_FRACTION) * cutoff_hz / BAND_MIN_BINS:
            continue  # too short to resolve the band
        f, p = welch(res, fs=fps, nperseg=nper)
        band = (f >= BAND_LOW_FRACTION * cutoff_hz) & (f <= cutoff_hz)
        if band.sum() >= BAND_MIN_BINS:
            num += float(np.mean(p[band])) * len(res)
            den += len(res)
            m += int(band.sum()) * max(1, len(res) // nper)
    if den == 0:
        return float("nan")
    band_sigma = math.sqrt(num / den * fps / 2.0)
    if (math.isfinite(noise_white)
            and band_sigma <= noise_white * (1.0 + BAND_EXCESS_SIGMAS * 0.5 / math.sqrt(m))):
        return noise_white
    return band_sigma


def _end_samples(fps: float, cutoff_hz: float) -> int:
    """Samples in each end fit of a piece filtered at ``cutoff_hz`` (:func:`_apply`)."""
    return max(MIN_END_SAMPLES, int(round(END_WINDOW_PERIODS * fps / cutoff_hz)))


def _interior(n: int, runs, fps: float, cutoff_hz: float) -> np.ndarray:
    """Samples more than half an end window from the ends of their piece (all of a
    piece too short for that)."""
    interior = np.zeros(n, bool)
    h = _end_samples(fps, cutoff_hz) // 2
    for a, b, _ in runs:
        if b - a > 2 * h + 1:
            interior[a + h:b - h] = True
        else:
            interior[a:b] = True
    return interior


def _near_breaks(n: int, runs, half: int) -> np.ndarray:
    """Samples within ``half`` samples of a break between two pieces (not a gap)."""
    near = np.zeros(n, bool)
    for j in range(1, len(runs)):
        if runs[j - 1][1] == runs[j][0]:
            a = runs[j][0]
            near[max(0, a - half):min(n, a + half)] = True
    return near


def ici_steps(d2_bank, sigmas, n_sigmas) -> np.ndarray:
    """Intersection of confidence intervals down a bank of smoothings.

    Parameters
    ----------
    d2_bank : sequence of ndarray, shape (n,)
        The second derivative smoothed at decreasing cutoffs (member 0: the base).
    sigmas : sequence of float
        Noise standard deviation of each member's second derivative.
    n_sigmas : float
        Half-width of each interval, in standard deviations.

    Returns
    -------
    ndarray of int, shape (n,)
        Per sample, the last member whose interval ``d2 +- n_sigmas sigma`` still
        intersects the intervals of all the members before it (0 where a member is
        missing or the first two disagree).
    """
    n = len(d2_bank[0])
    lo = np.full(n, -np.inf)
    hi = np.full(n, np.inf)
    alive = np.ones(n, bool)
    steps = np.zeros(n, np.int64)
    for k, (a, sig) in enumerate(zip(d2_bank, sigmas)):
        fin = np.isfinite(a)
        lo = np.where(fin, np.maximum(lo, a - n_sigmas * sig), lo)
        hi = np.where(fin, np.minimum(hi, a + n_sigmas * sig), hi)
        alive &= fin & (lo <= hi)
        steps[alive] = k
    return steps


def local_cutoffs(d2: np.ndarray, fps: float, cutoff_hz: float, runs,
                  min_fraction: float = LOCAL_MIN_FRACTION) -> np.ndarray:
    """Per-sample cutoffs that follow the local acceleration scale.

    The base cutoff ``cutoff_hz`` (:func:`default_cutoff_hz`) makes the noise of the
    second derivative a fixed fraction of the *peak* acceleration; where the
    acceleration is smaller (an impact's deceleration decays by a factor 3-5 within
    a few centimetres of the entry), the same rule applied to the local scale ``A(t)``
    gives the lower cutoff ``f_c (A(t) / A_peak)^(2/5)``, and the smoothed
    acceleration keeps the same *relative* accuracy along the whole trajectory
    instead of carrying the noise that the peak allowed.

    Parameters
    ----------
    d2 : ndarray, shape (n,)
        Second derivative smoothed at ``cutoff_hz`` (NaN where missing).
    fps, cutoff_hz : float
        Frame rate and base cutoff [Hz].
    runs : list
        The pieces of :func:`differentiate`.
    min_fraction : float
        Lowest local cutoff as a fraction of ``cutoff_hz``.

    Returns
    -------
    ndarray, shape (n,)
        Local cutoffs [Hz], within ``[min_fraction, 1] * cutoff_hz`` (and not below
        :data:`MIN_CUTOFF_FRACTION` of the frame rate).
    """
    from scipy.ndimage import maximum_filter1d

    n = len(d2)
    period = fps / cutoff_hz
    mag = np.abs(np.where(np.isfinite(d2), d2, 0.0))
    # the peak over every sample, the pieces' ends too: an impact's deceleration peaks
    # right after the break, where the knot's polynomial carries the piece
    peak = float(mag.max(initial=0.0))
    floor = max(min_fraction, MIN_CUTOFF_FRACTION * fps / cutoff_hz)
    if not peak > 0 or floor >= 1.0:
        return np.full(n, float(cutoff_hz))
    half = max(1, int(round(LOCAL_SCALE_WINDOW_PERIODS * period)))
    # at a break (impact, stop) the acceleration jumps: the jump is the scale there, and
    # the knot's speed at the break keeps the base cutoff's windows (measured on the
    # 40 kHz bench stacks: a lower cutoff there moved one impact speed by 0.6 %)
    mag[_near_breaks(n, runs, half)] = peak
    scale = maximum_filter1d(mag, 2 * half + 1, mode="nearest")
    ratio = np.clip(scale / peak, floor ** (1.0 / LOCAL_SCALE_EXPONENT), 1.0)
    return _smoothed_cutoffs(LOCAL_SCALE_EXPONENT * np.log2(ratio), cutoff_hz, period, floor)


def _smoothed_cutoffs(octaves: np.ndarray, base_hz: float, period: float,
                      floor: float) -> np.ndarray:
    """Per-sample cutoffs [Hz] ``base_hz * 2**octaves``, the octaves averaged over
    :data:`LOCAL_SMOOTH_PERIODS` base periods (``period`` samples each) and kept within
    ``[floor, 1]`` of the base."""
    from scipy.ndimage import uniform_filter1d

    width = max(1, int(round(LOCAL_SMOOTH_PERIODS * period)))
    octaves = uniform_filter1d(np.asarray(octaves, float), width, mode="nearest")
    return float(base_hz) * 2.0 ** np.clip(octaves, math.log2(floor), 0.0)


def _bank_cutoff(base_hz: float, k: int, fps: float) -> float:
    """Cutoff [Hz] of the bank's member ``k`` steps below ``base_hz``."""
    return max(base_hz * 2.0 ** (-k / LOCAL_STEPS_PER_OCTAVE), MIN_CUTOFF_FRACTION * fps)


def _apply_local(y, dt, fps, cutoffs, base_hz, runs, order, noise, base_out, bank=None,
                 before=None):
    """Filter with per-sample cutoffs: the outputs of a bank of fixed cutoffs,
    :data:`LOCAL_STEPS_PER_OCTAVE` to the octave down from ``base_hz`` (whose
    output ``base_out`` is given), interpolated sample by sample in the octave of
    the cutoff."""
    q = LOCAL_STEPS_PER_OCTAVE * np.log2(np.where(np.isfinite(cutoffs) & (cutoffs > 0),
                                                  cutoffs, base_hz) / base_hz)
    q = np.minimum(q, 0.0)
    lowest = int(math.floor(q.min()))
    if lowest >= 0:
        return base_out
    members = []
    for j in range(lowest, 0):
        if bank is not None and -j in bank:
            members.append(bank[-j])
            continue
        members.append(_apply(y, dt, fps, _bank_cutoff(base_hz, -j, fps), runs, order,
                              noise, before)[:3])
    members.append(base_out)
    j0 = np.clip(np.floor(q).astype(int) - lowest, 0, len(members) - 1)
    j1 = np.minimum(j0 + 1, len(members) - 1)
    frac = q - (j0 + lowest)
    idx = np.arange(len(q))
    out = []
    for c in range(3):
        bank = np.stack([m[c] for m in members])
        out.append((1.0 - frac) * bank[j0, idx] + frac * bank[j1, idx])
    return tuple(out)


def _ici_cutoffs(y, dt, fps, base_hz, runs, order, knot_noise, noise, d2, cutoffs,
                 before=None):
    """The local cutoffs ``cutoffs`` lowered where :func:`ici_steps` allows (not within a
    base period of a break, where the knot's impact speed keeps the base), smoothed in
    octaves like :func:`local_cutoffs`; also returns the bank it filtered, for
    :func:`_apply_local` to reuse."""
    n = len(y)
    floor = max(LOCAL_ICI_MIN_FRACTION, MIN_CUTOFF_FRACTION * fps / base_hz)
    k_max = int(math.floor(LOCAL_STEPS_PER_OCTAVE * math.log2(1.0 / floor) + 1e-9))
    if k_max < 1 or not (np.isfinite(noise) and noise > 0):
        return cutoffs, None
    bank = {k: _apply(y, dt, fps, _bank_cutoff(base_hz, k, fps), runs, order,
                      knot_noise, before)[:3] for k in range(1, k_max + 1)}
    sig = [derivative_noise(noise, base_hz if k == 0 else _bank_cutoff(base_hz, k, fps), fps,
                            2, order) for k in range(k_max + 1)]
    steps = ici_steps([d2] + [bank[k][2] for k in range(1, k_max + 1)], sig,
                      LOCAL_ICI_SIGMAS).astype(float)
    period = fps / base_hz
    steps[_near_breaks(n, runs, max(1, int(round(LOCAL_SCALE_WINDOW_PERIODS * period))))] = 0
    ici = _smoothed_cutoffs(-steps / LOCAL_STEPS_PER_OCTAVE, base_hz, period, floor)
    return np.minimum(cutoffs, ici), bank


def differentiate(t_s, y, fps=None, cutoff_hz=None, *, breaks=None,
                  accel_noise_fraction=DEFAULT_ACCEL_NOISE_FRACTION,
                  order=BUTTER_ORDER, local_cutoff=False, return_info=False,
                  outlier_bound=None, first_break_accel=None):
    """Smoothed series and its first two time derivatives, zero-phase low-passed.

    Parameters
    ----------
    t_s : array_like, shape (n,)
        Sample times [s], uniformly spaced by ``1 / fps`` (used to check the
        spacing and, without ``fps``, to infer it).
    y : array_like, shape (n,)
        Samples (e.g. z in m, or theta in rad). NaN marks missing samples: each
        contiguous piece of finite samples is processed on its own and the
        outputs are NaN where ``y`` is.
    fps : float, optional
        Sampling rate [Hz]; default ``1 / median(diff(t_s))``.
    cutoff_hz : float or array_like of shape (n,), optional
        Low-pass cutoff [Hz]; default :func:`default_cutoff_hz` from the noise
        (the larger of the white estimate of :func:`estimate_noise` and the least of
        the pass-band-edge estimates of :func:`band_noise` met on the way) and the
        acceleration scale of the series, iterated to a fixed point (then lowered
        where the acceleration is smaller than its peak, see ``local_cutoff``). An
        array gives each sample its own cutoff (e.g. ``info["local_cutoff_hz"]`` of
        another series, so that both resolve the same times; NaN entries take the
        largest).
    breaks : array_like of float, optional
        Sample positions (fractional indices) where the derivative or second
        derivative may jump, e.g. the impact frame and the stop frame: the series is
        cut before the first sample at or after each break, and each piece gets its
        own polynomial end extensions, so the filter does not smear the jump.
    accel_noise_fraction : float
        See :func:`default_cutoff_hz`.
    order : int
        Butterworth order (the zero-phase response is of order 2N).
    local_cutoff : bool
        With the default cutoff only: give each sample the cutoff of
        :func:`local_cutoffs` (the default cutoff where the acceleration peaks,
        lower where it is smaller), so that the acceleration's noise stays the same
        fraction of the local deceleration (see the module's *Local cutoff*;
        ``photoimpact process`` uses it). Off, the default cutoff is one for the
        whole series.
    return_info : bool
        Also return a dict with ``cutoff_hz`` (the base cutoff, where the
        acceleration peaks), ``local_cutoff_hz`` (each sample's, shape (n,)),
        ``noise`` (white noise std of y), ``accel_scale`` and ``end_window``
        (samples in each end fit of the base cutoff), and with ``outlier_bound``
        ``outliers`` (bool, shape (n,)).
    outlier_bound : float or array_like of shape (n,), optional
        Largest believable distance of a sample from the smoothed series (units of
        y). Samples beyond it are outliers: they are replaced by the smoothed series
        and the series is filtered again, with the bounds of
        :data:`OUTLIER_PASS_FACTORS` in turn (the cutoff chosen afresh each time),
        so that a short glitch of the measurement (a pose misread for ten frames) is
        neither differentiated nor lets the knots at the breaks lean on it. The
        outputs are those of the last pass; ``y`` itself is not changed.
    first_break_accel : float, optional
        The second derivative of ``y`` before the first of ``breaks``, when it is
        known (units of y per s^2): free fall before an impact, ``g`` for the depth
        (downwards positive) and 0 for x and the tilt. The knot at that break then
        takes it for its left side instead of fitting a cubic there, and chooses its
        right side's window by the acceleration just after the break (see
        :func:`_knot_fit`; on ten paper-scale flat-nose impacts the deceleration over
        the first 5 mm was 5-30 m/s^2 RMS off without it, 1-6 with it).

    Returns
    -------
    y_smooth, dy, d2y : ndarray, shape (n,)
        Smoothed series, dy/dt and d2y/dt2 (units of y per s and per s^2); NaN
        where ``y`` is NaN (and the derivatives of pieces of 1 or 2 samples).
    info : dict
        Only with ``return_info``.

    Raises
    ------
    ValueError
        When ``t_s`` and ``y`` differ in length or the samples are not uniformly
        spaced at ``1 / fps``.
    """
    if outlier_bound is not None:
        return _differentiate_robust(t_s, y, fps, cutoff_hz, outlier_bound, return_info,
                                     breaks=breaks, accel_noise_fraction=accel_noise_fraction,
                                     order=order, local_cutoff=local_cutoff,
                                     first_break_accel=first_break_accel)
    t_in = np.asarray(t_s)
    eps_t = np.finfo(t_in.dtype).eps if np.issubdtype(t_in.dtype, np.floating) else 0.0
    y = np.asarray(y, dtype=float)
    t = t_in.astype(float)
    if y.ndim != 1 or t.shape != y.shape:
        raise ValueError(f"t_s and y must be 1-D of the same length, got {t.shape} and {y.shape}")
    n = len(y)
    if fps is None:
        k = np.flatnonzero(np.isfinite(t))
        if len(k) < 2:
            raise ValueError("fps is needed for a single sample")
        # from the whole span, not the median step: the steps of rounded (e.g.
        # float32) time stamps are quantised to their resolution, the span is not
        span = float(t[k[-1]] - t[k[0]])
        if not span > 0:
            raise ValueError("t_s must increase")
        fps = (k[-1] - k[0]) / span
    fps = float(fps)
    dt = 1.0 / fps
    ft = np.isfinite(t)
    if ft.sum() >= 2:
        k = np.flatnonzero(ft)
        dev = np.abs((t[k] - t[k[0]]) - (k - k[0]) * dt)
        # allow 0.1 % of a frame of jitter (and float rounding) in the time stamps
        if dev.max() > 1e-3 * dt + 4 * max(eps_t, np.finfo(float).eps) * np.abs(t[k]).max():
            raise ValueError("t_s is not uniformly spaced at 1/fps")
    runs = _runs(np.isfinite(y), breaks)
    before = None
    if first_break_accel is not None and breaks is not None:
        first = [float(b) for b in np.atleast_1d(np.asarray(breaks, float)) if np.isfinite(b)]
        if first and np.isfinite(first_break_accel):
            before = (min(first), float(first_break_accel))
    if runs:
        # precision: filter deviations from an offset, not large absolute values
        offset = float(np.median(y[np.isfinite(y)]))
        y = y - offset
    info = {"cutoff_hz": None, "local_cutoff_hz": np.full(n, np.nan), "noise": float("nan"),
            "accel_scale": float("nan"), "end_window": 0}
    auto = cutoff_hz is None
    cutoffs = None
    if not auto and np.ndim(cutoff_hz) == 1:
        cutoffs = np.asarray(cutoff_hz, dtype=float)
        if cutoffs.shape != (n,):
            raise ValueError(f"per-sample cutoff_hz must have the shape of y {(n,)}, got "
                             f"{cutoffs.shape}")
        fin = np.isfinite(cutoffs)
        cutoff_hz = float(cutoffs[fin].max()) if fin.any() else float("nan")
    if n == 0 or not runs:
        out = (np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan))
        return (*out, info) if return_info else out
    if cutoff_hz is None:
        noise_white = noise = estimate_noise(y, breaks)
        fc = _pilot_hz(fps)
        scale = float("nan")
        for it in range(CUTOFF_ITERATIONS):
            # one smoothing serves both: the band noise's reference and the scale, the
            # largest acceleration of the series smoothed at BAND_SMOOTH_FRACTION * fc
            # (its noise is 4^2.5 = 32x weaker than at fc, so the scale is the motion's
            # and does not grow with the noise a higher cutoff lets in)
            smooth, _, a2, _ = _apply(y, dt, fps, BAND_SMOOTH_FRACTION * fc, runs, order,
                                      noise, before)
            interior = _interior(n, runs, fps, fc)
            vals = np.abs(a2[interior & np.isfinite(a2)])
            scale = float(vals.max()) if len(vals) else float("nan")
            # the band noise can only be overestimated: the motion leaks into the
            # residual, the more the lower the band (at 40 kHz the leak doubles the
            # pose's true band noise at 200 Hz and makes it ~10x at 100-150 Hz), so the
            # estimate is the least of the bands measured. Taking each step's afresh
            # fed the leak back (a lower cutoff, a leakier band, a lower cutoff: the
            # fixed point did not converge, and gave 90-320 Hz for one intruder).
            band = band_noise(y, smooth, fps, fc, runs, noise_white)
            if math.isfinite(band):
                noise = max(noise_white, band if it == 0 else min(noise, band))
            fc_new = default_cutoff_hz(fps, noise, scale,
                                       accel_noise_fraction=accel_noise_fraction, order=order)
            if abs(fc_new - fc) <= CUTOFF_TOLERANCE * fc:
                fc = fc_new
                break
            fc = fc_new
        cutoff_hz = fc
        info["accel_scale"] = scale
        info["noise"] = noise
    cutoff_hz = float(cutoff_hz)
    if not (0 < cutoff_hz < 0.5 * fps):
        raise ValueError(f"cutoff_hz must be in (0, fps/2), got {cutoff_hz:g}")
    if not np.isfinite(info["noise"]) and breaks is not None:
        info["noise"] = estimate_noise(y, breaks)
    # the knots' Lepski rule takes the white estimate: the standard error it compares
    # the windows' slopes with is least squares' for independent samples, which is what
    # the white estimate measures; the band estimate (a white equivalent at the
    # cutoff, which the motion's leak inflates: 50-200 um against the 10-20 um of the
    # tracked depth's true error on four of the default study's runs, with the pilot
    # then at 100 Hz there) made the rule keep windows that an entry transient had
    # already bent (f(z) bins within 10 % of the truth there: 120 with it, 124 with the
    # white estimate, at the fixed cutoff)
    knot_noise = noise_white if auto else info["noise"]
    ys, d1, d2, n_fit = _apply(y, dt, fps, cutoff_hz, runs, order, knot_noise, before)
    bank = None
    if auto and local_cutoff:
        cutoffs = local_cutoffs(d2, fps, cutoff_hz, runs)
        if LOCAL_ICI_SIGMAS > 0:
            cutoffs, bank = _ici_cutoffs(y, dt, fps, cutoff_hz, runs, order, knot_noise,
                                         noise, d2, cutoffs, before)
    if cutoffs is not None:
        if np.any(cutoffs[np.isfinite(cutoffs)] <= 0):
            raise ValueError("per-sample cutoff_hz must be > 0")
        ys, d1, d2 = _apply_local(y, dt, fps, cutoffs, cutoff_hz, runs, order, knot_noise,
                                  (ys, d1, d2), bank, before)
        info["local_cutoff_hz"] = np.where(np.isfinite(cutoffs), cutoffs, cutoff_hz)
    else:
        info["local_cutoff_hz"] = np.full(n, cutoff_hz)
    ys += offset
    info["cutoff_hz"] = cutoff_hz
    info["end_window"] = n_fit
    if return_info:
        return ys, d1, d2, info
    return ys, d1, d2


def _differentiate_robust(t_s, y, fps, cutoff_hz, bound, return_info, **kw):
    """:func:`differentiate` with its ``outlier_bound``: filter, replace the samples
    farther than a multiple of ``bound`` from the smoothed series by it, filter again,
    the multiple shrinking from pass to pass (:data:`OUTLIER_PASS_FACTORS`)."""
    y = np.asarray(y, dtype=float)
    bound = np.broadcast_to(np.asarray(bound, dtype=float), y.shape)
    if np.any(bound[np.isfinite(bound)] <= 0):
        raise ValueError("outlier_bound must be > 0")
    out = np.zeros(y.shape, bool)
    ys, d1, d2, info = differentiate(t_s, y, fps, cutoff_hz, return_info=True, **kw)
    for factor in OUTLIER_PASS_FACTORS:
        with np.errstate(invalid="ignore"):
            far = np.abs(y - ys) > factor * bound     # against the samples as measured
        if np.array_equal(far, out):
            continue                                  # nothing changes at this bound
        out = far
        ys, d1, d2, info = differentiate(t_s, np.where(out, ys, y), fps, cutoff_hz,
                                         return_info=True, **kw)
    info["outliers"] = out
    if return_info:
        return ys, d1, d2, info
    return ys, d1, d2
