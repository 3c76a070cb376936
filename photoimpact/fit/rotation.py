"""Rotation growth rate lambda+ from ln|theta| against depth (Clark et al. Sec. IV B).

With the right-hand side of Eq. (theta-dynamics2) neglected and ``h = h0``, the
tilt obeys ``theta'' - (h0/m) theta' - Gamma theta = 0`` in depth, whose solution is
the paper's Eq. (zdynamics)::

    theta(z) = theta_0+ exp(lambda+ z) + theta_0- exp(lambda- z),
    lambda+ + lambda- = h0 / m.

The paper measures lambda+ as the slope of ln|theta| against z, i.e. once the
decaying mode ``theta_0-`` has died out. An intruder that enters with a small tilt
and no tilt rate starts with ``theta_0- / theta_0+ = lambda+ / |lambda-|`` (~1.3):
the decaying mode needs ``~3 / (lambda+ - lambda-)`` (12 cm at s = 1) to fall
below 5 %, longer than the whole stretch before the slow-down on most beds, and a
straight line over the stretch then reads 20-40 % low. The default fit
(``method="two_mode"``) is therefore the paper's whole solution, fitted to ln|theta|
against z with ``lambda-`` tied to ``lambda+`` by the measured ``h0``: three free
parameters (lambda+, ln|theta_0+|, theta_0-/theta_0+), no wait for the decaying
mode; with ``theta_0- = 0`` it is the paper's straight line, which
``method="line"`` fits alone (also the fallback when h0 is unknown). The line's
slope over the same window is kept as ``line_lambda_per_m`` for comparison.

The fit window of a trajectory is the longest stretch of samples between impact
and stop that

* lies deeper than ``z_min_m``: the caller passes a grain diameter past impact;
  like the paper's fits (Fig. 10), the window does not wait for the nose to be
  submerged (a long nose, 14.5 cm for s = 3, would leave nothing before the slow-down);
* lies after the last change of sign of theta (so that ``ln|theta|`` never
  meets ``theta = 0``: no NaN or infinity, and only the monotone part is fitted);
* has ``|theta|`` above its noise floor (the larger of ``theta_floor_rad`` and
  ``noise_factor`` times the tilt noise estimated from second differences);
* has the paper's error estimate ``|lambda'+ / lambda+ - 1|`` below
  ``max_lambda_error``: ``lambda'+`` is the root with the neglected term put back,
  ``c' = h0/m + (f(z)/m - g) / v^2`` in place of ``h0/m``, at the instantaneous
  speed and depth (Fig. 11a); this removes the late part where the intruder slows
  down.

The fit is robust (soft-L1 loss at a few times the ln|theta| noise, so a few bad
tilt readings do not pull it). Its standard error comes from the Jacobian at the
solution with the residual variance, inflated for the residuals' serial
correlation (AR(1): a factor ``(1 + rho) / (1 - rho)`` on the variance): the
residuals of a tracked tilt are smooth, and their raw count overstates the
information.

A trajectory is kept when ``v0 > min_v0_m_s`` (the paper's 3.5 m/s) and it spends
at least ``min_tilted_duration_s`` with ``|theta| > min_tilt_rad``, and its window
has at least ``min_points`` samples over which ``|theta|`` grows by ``min_growth``
or more. Both thresholds of the paper's selection are durations and angles, not
frame counts, so that any frame rate works: the paper's pair is 75 ms (3000 frames
at 40 kHz) above 10 deg (:data:`PAPER_MIN_TILTED_DURATION_S`,
:data:`PAPER_MIN_TILT_RAD`, :meth:`RotationParams.paper`). The defaults ask for
5 ms above 3 deg, because synthetic and short runs (stop times of 60-90 ms, tilts of
5-20 deg at rest) can never spend 75 ms above 10 deg, and let the window's point
count and growth factor guard the fit's quality.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import OptimizeWarning, least_squares

from .forcelaw import linear_fit

#: Paper's selection (Clark et al. Sec. IV B): v0 > 3.5 m/s.
PAPER_MIN_V0_M_S = 3.5
#: Paper's selection: theta > 10 deg ...
PAPER_MIN_TILT_RAD = math.radians(10.0)
#: ... for at least 3000 frames at 40 kHz, i.e. 75 ms.
PAPER_MIN_TILTED_DURATION_S = 3000 / 40000.0
#: Default tilt threshold [rad]: 3 deg, 30x the pose tracker's tilt noise (~0.1 deg).
DEFAULT_MIN_TILT_RAD = math.radians(3.0)
#: Default time above the tilt threshold [s]: 5 ms (100 frames at 20 kHz), a sustained
#: tilt rather than a few bad frames (see the module notes).
DEFAULT_MIN_TILTED_DURATION_S = 5.0e-3
#: Smallest |theta| fitted [rad]: 0.5 deg, ~10x the pose tracker's tilt noise on a
#: 96.5 mm intruder at 0.5 mm/px (0.1 px over the half-width, ~1e-3 rad).
DEFAULT_THETA_FLOOR_RAD = math.radians(0.5)
#: The floor is also at least this many times the tilt noise measured on the run.
DEFAULT_NOISE_FACTOR = 5.0
#: Largest |lambda'+/lambda+ - 1| inside the fit window (Fig. 11a: the error stays
#: small for 80-90 % of the trajectory, then grows as the intruder slows down). 0.3 at
#: the window's end is ~0.1 on average over it; tighter cuts leave windows too short on
#: beds whose static force outgrows m g quickly.
DEFAULT_MAX_LAMBDA_ERROR = 0.30
#: Fewest samples in the fit window.
DEFAULT_MIN_POINTS = 20
#: Smallest growth of |theta| across the window: 1.5 (0.4 in ln|theta|), four times
#: the ln-noise of a 0.5 deg tilt measured to 0.1 deg, and more once averaged over
#: the window's points.
DEFAULT_MIN_GROWTH = 1.5
#: The soft-L1 loss turns linear beyond this many times the window's typical
#: ln|theta| noise (noise / |theta|): the usual 1.5-3 sigma of robust regression.
ROBUST_SCALE_NOISE = 2.0
#: ... and never below this [-] (a noise-free tilt still has round-off and grid error).
ROBUST_SCALE_MIN = 1.0e-3
#: Bound on |theta_0- / theta_0+| at the window's start in the two-mode fit: far above
#: the ~1.3 of an entry without tilt rate; a fit that reaches it is rejected.
MAX_MODE_RATIO = 50.0
#: Largest serial correlation of the residuals used in the error inflation (caps the
#: variance factor (1 + rho) / (1 - rho) at 199).
MAX_RESIDUAL_CORRELATION = 0.99

METHODS = ("two_mode", "line")


@dataclass(frozen=True)
class RotationParams:
    """Selection and fit-window parameters (see the module notes).

    Attributes
    ----------
    min_v0_m_s : float
        Keep trajectories with v0 above this [m/s].
    min_tilt_rad : float
        The tilt threshold of the paper's selection [rad]; a trajectory must reach it.
    min_tilted_duration_s : float
        Time [s] the trajectory must spend with ``|theta| > min_tilt_rad``.
    theta_floor_rad : float
        Smallest |theta| in the window [rad].
    noise_factor : float
        The floor is at least this many times the measured tilt noise.
    max_lambda_error : float
        Largest ``|lambda'+/lambda+ - 1|`` in the window.
    min_points : int
        Fewest samples in the window.
    min_growth : float
        Smallest ``max|theta| / min|theta|`` across the window.
    method : str
        ``"two_mode"`` (the paper's Eq. zdynamics with lambda- = h0/m - lambda+) or
        ``"line"`` (the straight line in ln|theta|).
    """

    min_v0_m_s: float = PAPER_MIN_V0_M_S
    min_tilt_rad: float = DEFAULT_MIN_TILT_RAD
    min_tilted_duration_s: float = DEFAULT_MIN_TILTED_DURATION_S
    theta_floor_rad: float = DEFAULT_THETA_FLOOR_RAD
    noise_factor: float = DEFAULT_NOISE_FACTOR
    max_lambda_error: float = DEFAULT_MAX_LAMBDA_ERROR
    min_points: int = DEFAULT_MIN_POINTS
    min_growth: float = DEFAULT_MIN_GROWTH
    method: str = "two_mode"

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"rotation method must be one of {METHODS}, got {self.method!r}")

    @classmethod
    def paper(cls, **overrides) -> "RotationParams":
        """The paper's selection: v0 > 3.5 m/s and 75 ms with theta > 10 deg."""
        return replace(cls(min_v0_m_s=PAPER_MIN_V0_M_S, min_tilt_rad=PAPER_MIN_TILT_RAD,
                           min_tilted_duration_s=PAPER_MIN_TILTED_DURATION_S), **overrides)


@dataclass
class RotationFit:
    """The lambda+ fit of one trajectory.

    Attributes
    ----------
    lambda_plus_per_m, lambda_err_per_m : float
        lambda+ [1/m] and its standard error (NaN if rejected).
    n_points : int
        Samples in the fit window.
    reason : str
        Why the trajectory was not measured (empty when measured).
    kind : str
        Short class of ``reason`` without the run's numbers, for summaries.
    z_m, ln_theta : ndarray
        Depth and ln|theta| of all samples after the last sign change with |theta|
        above the floor (for the figure; the window is a part of them).
    error_z_m, error : ndarray
        The error estimate lambda'+/lambda+ - 1 along the trajectory.
    window : slice
        Indices of ``z_m`` / ``ln_theta`` inside the fit window.
    theta_noise_rad, floor_rad : float
        Measured tilt noise and the floor used.
    method : str
        The fit used (``"two_mode"`` or ``"line"``).
    intercept : float
        ln|theta_0+| at ``z_ref_m`` (the window's start).
    z_ref_m : float
        Depth the fitted modes are referred to [m].
    mode_ratio : float
        theta_0- / theta_0+ at ``z_ref_m`` (0 for the line).
    c_per_m : float
        h0 / m = lambda+ + lambda- used by the two-mode fit [1/m].
    line_lambda_per_m : float
        Slope of a straight line in ln|theta| over the same window [1/m].
    residual_correlation : float
        Lag-1 correlation of the fit's residuals (the error inflation uses it).
    """

    lambda_plus_per_m: float = math.nan
    lambda_err_per_m: float = math.nan
    n_points: int = 0
    reason: str = ""
    z_m: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    ln_theta: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    error_z_m: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    error: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    window: slice = field(default_factory=lambda: slice(0, 0))
    kind: str = ""
    theta_noise_rad: float = math.nan
    floor_rad: float = math.nan
    method: str = ""
    intercept: float = math.nan
    z_ref_m: float = 0.0
    mode_ratio: float = 0.0
    c_per_m: float = math.nan
    line_lambda_per_m: float = math.nan
    residual_correlation: float = math.nan

    @property
    def measured(self) -> bool:
        return not self.reason

    @property
    def z_window_m(self) -> tuple[float, float]:
        """First and last depth of the fit window [m] (NaN when there is none)."""
        zw = self.z_m[self.window]
        return (float(zw[0]), float(zw[-1])) if len(zw) else (math.nan, math.nan)

    def curve(self, z_m) -> np.ndarray:
        """The fitted ln|theta| at depths ``z_m`` (NaN where the modes cancel)."""
        return mode_curve(np.asarray(z_m, float) - self.z_ref_m, self.intercept,
                          self.lambda_plus_per_m, self.mode_ratio, self.c_per_m)


def mode_curve(u, ln_a: float, lam: float, ratio: float, c: float) -> np.ndarray:
    """``ln|A (exp(lam u) + ratio exp((c - lam) u))|`` with ``ln_a = ln|A|``.

    The paper's Eq. (zdynamics) in ln form, ``u`` the depth from the reference.
    With ``ratio = 0`` it is the straight line ``ln_a + lam u`` (``c`` unused).
    """
    u = np.asarray(u, float)
    if ratio == 0.0:
        return ln_a + lam * u
    with np.errstate(divide="ignore", invalid="ignore"):
        # factor exp(lam u) out: ln|1 + ratio exp((c - 2 lam) u)| stays finite
        inner = 1.0 + ratio * np.exp((c - 2.0 * lam) * u)
        out = ln_a + lam * u + np.log(np.abs(inner))
    out[~np.isfinite(out)] = np.nan
    return out


def tilt_noise_rad(theta_rad: np.ndarray) -> float:
    """Noise of a tilt series from its second differences (robust, MAD based).

    For white noise of deviation sigma, second differences have deviation
    ``sqrt(6) sigma``; the smooth rotation contributes ``theta'' dt^2``, negligible
    at camera rates. Returns 0 for fewer than 3 finite samples.
    """
    th = np.asarray(theta_rad, float)
    th = th[np.isfinite(th)]
    if len(th) < 3:
        return 0.0
    d2 = th[2:] - 2.0 * th[1:-1] + th[:-2]
    mad = float(np.median(np.abs(d2 - np.median(d2))))
    return 1.4826 * mad / math.sqrt(6.0)


def lambda_error(z_m, vz_m_s, *, h0_kg_m: float, mass_kg: float, gravity_m_s2: float,
                 gamma_per_m2: float, f_N) -> np.ndarray:
    """The paper's error estimate ``lambda'+ / lambda+ - 1`` along a trajectory (Fig. 11a).

    ``lambda+`` is the root of ``lambda^2 - (h0/m) lambda - Gamma = 0``;
    ``lambda'+`` the root with ``h0/m`` replaced by ``h0/m + (f(z)/m - g) / v^2``, the
    right-hand side of Eq. (theta-dynamics2) moved to the left.

    Parameters
    ----------
    z_m, vz_m_s : ndarray
        Depth [m] and downward speed [m/s].
    h0_kg_m, mass_kg, gravity_m_s2, gamma_per_m2 : float
    f_N : ndarray
        f(z) at the samples [N].

    Returns
    -------
    ndarray
        ``+inf`` where ``v = 0`` or where ``lambda'+`` is not real.
    """
    from ..model import lambda_roots

    v = np.asarray(vz_m_s, float)
    lam0 = lambda_roots(h0_kg_m, mass_kg, gamma_per_m2)[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        c = h0_kg_m / mass_kg + (np.asarray(f_N, float) / mass_kg - gravity_m_s2) / (v * v)
        rad = (0.5 * c) ** 2 + gamma_per_m2
        lam = 0.5 * c + np.sqrt(rad)
        err = lam / lam0 - 1.0
    err[~np.isfinite(err) | (rad < 0)] = np.inf
    return err


def _longest_run(mask: np.ndarray) -> slice:
    """The longest stretch of consecutive True values (the first of equal ones)."""
    if not mask.any():
        return slice(0, 0)
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    k = int(np.argmax(stops - starts))
    return slice(int(starts[k]), int(stops[k]))


def _lag1_correlation(r: np.ndarray) -> float:
    """Lag-1 autocorrelation of a residual series (0 for fewer than 3 samples)."""
    if len(r) < 3:
        return 0.0
    d = r - r.mean()
    den = float(np.dot(d, d))
    return float(np.dot(d[1:], d[:-1]) / den) if den > 0 else 0.0


@dataclass
class ModeFit:
    """Result of :func:`fit_modes`.

    Attributes
    ----------
    lambda_plus_per_m, lambda_err_per_m : float
    ln_a : float
        ln|theta_0+| at ``z_ref_m``.
    ratio : float
        theta_0- / theta_0+ at ``z_ref_m``.
    z_ref_m : float
    residual_correlation : float
    at_bound : bool
        The ratio or lambda+ ended on a bound (the fit is not trusted).
    """

    lambda_plus_per_m: float
    lambda_err_per_m: float
    ln_a: float
    ratio: float
    z_ref_m: float
    residual_correlation: float
    at_bound: bool = False


def fit_modes(z_m, ln_theta, *, c_per_m: float | None, noise_ln: float = 0.0) -> ModeFit:
    """Fit ``ln|theta|`` against z with the paper's solution, robustly.

    ``ln|theta| = ln|A| + ln|exp(lambda+ u) + r exp(lambda- u)|``, ``u = z - z[0]``,
    ``lambda- = c - lambda+`` (``c = h0/m``); with ``c_per_m`` None the straight line
    (``r = 0``).

    Parameters
    ----------
    z_m, ln_theta : ndarray
        At least 4 samples (3 for the line), z not constant.
    c_per_m : float or None
        h0/m [1/m]; None for the straight line.
    noise_ln : float
        Typical ln|theta| noise of the samples (sets the robust loss's scale).

    Returns
    -------
    ModeFit
    """
    z = np.asarray(z_m, float)
    y = np.asarray(ln_theta, float)
    z0 = float(z[0])
    u = z - z0
    a0, lam0, *_ = linear_fit(u, y)
    scale = max(ROBUST_SCALE_MIN, ROBUST_SCALE_NOISE * float(noise_ln))
    two = c_per_m is not None and math.isfinite(c_per_m)
    if two:
        c = float(c_per_m)
        lam_lo = 0.5 * c + 1e-6       # the growing root is at least h0/2m
        lam_start = max(lam0, lam_lo + 1.0)

        def resid(p):
            return mode_curve(u, p[0], p[1], p[2], c) - y

        def jac(p):
            ln_a, lam, r = p
            ep = np.exp(lam * u)
            em = np.exp((c - lam) * u)
            s_ = ep + r * em
            return np.stack([np.ones_like(u), u * (ep - r * em) / s_, em / s_], axis=1)

        x0 = [a0, lam_start, 0.0]
        lower = [-np.inf, lam_lo, -MAX_MODE_RATIO]
        upper = [np.inf, np.inf, MAX_MODE_RATIO]
    else:
        c = 0.0

        def resid(p):
            return p[0] + p[1] * u - y

        def jac(p):
            return np.stack([np.ones_like(u), u], axis=1)

        x0, lower, upper = [a0, lam0], [-np.inf, -np.inf], [np.inf, np.inf]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", (RuntimeWarning, OptimizeWarning))
        sol = least_squares(resid, x0, jac=jac, bounds=(lower, upper), loss="soft_l1",
                            f_scale=scale, x_scale="jac", max_nfev=200)
    p = sol.x
    r = resid(p)
    J = jac(p)
    n, k = J.shape
    ok = np.isfinite(r) & np.all(np.isfinite(J), axis=1)
    r, J = r[ok], J[ok]
    # robust residual variance: soft-L1 weights (1 + (r/scale)^2)^(-1/2) (IRLS form)
    w = 1.0 / np.sqrt(1.0 + (r / scale) ** 2)
    dof = max(len(r) - k, 1)
    s2 = float(np.sum(w * r * r) / dof)
    rho = min(max(_lag1_correlation(r), 0.0), MAX_RESIDUAL_CORRELATION)
    inflation = (1.0 + rho) / (1.0 - rho)
    try:
        cov = np.linalg.inv((J * w[:, None]).T @ J) * s2 * inflation
        lam_err = float(math.sqrt(max(cov[1, 1], 0.0)))
    except np.linalg.LinAlgError:
        lam_err = math.nan
    at_bound = bool(two and (abs(p[2]) >= 0.999 * MAX_MODE_RATIO or p[1] <= lam_lo * 1.0001))
    return ModeFit(float(p[1]), lam_err, float(p[0]), float(p[2]) if two else 0.0, z0, rho,
                   at_bound)


def fit_rotation(t_s, z_m, theta_rad, vz_m_s, *, v0_m_s: float, params: RotationParams =
                 RotationParams(), h0_kg_m: float = math.nan, mass_kg: float = math.nan,
                 gravity_m_s2: float = 9.81, gamma_per_m2: float | None = None,
                 f_N=None, z_min_m: float = 0.0) -> RotationFit:
    """lambda+ of one trajectory from ln|theta| against z.

    Parameters
    ----------
    t_s, z_m, theta_rad, vz_m_s : ndarray
        Samples between impact and stop (time [s], depth [m], tilt [rad], downward
        speed [m/s]).
    v0_m_s : float
        Impact speed [m/s].
    params : RotationParams
    h0_kg_m, mass_kg, gravity_m_s2 : float
        For the error estimate; with ``h0_kg_m`` NaN the error cut is not applied.
    gamma_per_m2 : float or None
        Gamma of the model [1/m^2] for the error estimate; ``None`` takes the Gamma
        implied by a first fit without the cut, ``lambda^2 - (h0/m) lambda``.
    f_N : ndarray or None
        Measured f(z) at the samples [N]; ``None`` (no force law) uses ``f = m g``
        (the paper's "f(z) ~ mg for much of the trajectory"), so the cut is not applied.
    z_min_m : float
        The window lies deeper than this [m] (a grain past impact: see the notes).

    Returns
    -------
    RotationFit
    """
    t = np.asarray(t_s, float)
    z = np.asarray(z_m, float)
    th = np.asarray(theta_rad, float)
    v = np.asarray(vz_m_s, float)
    ok = np.isfinite(t) & np.isfinite(z) & np.isfinite(th) & np.isfinite(v)
    t, z, th, v = t[ok], z[ok], th[ok], v[ok]
    f = None if f_N is None else np.asarray(f_N, float)[ok]
    p = params
    out = RotationFit()
    if not (v0_m_s > p.min_v0_m_s):
        out.kind = f"v0 not above {p.min_v0_m_s:g} m/s"
        out.reason = f"v0 = {v0_m_s:.3g} m/s is not above {p.min_v0_m_s:g} m/s"
        return out
    if len(th) < 3:
        out.kind = out.reason = "fewer than 3 samples after impact"
        return out
    abs_th = np.abs(th)
    peak = float(abs_th.max())
    if peak <= p.min_tilt_rad:
        out.kind = f"does not rotate (|theta| < {math.degrees(p.min_tilt_rad):.3g} deg)"
        out.reason = (f"does not rotate: |theta| stays below {math.degrees(p.min_tilt_rad):.3g}"
                      f" deg (max {math.degrees(peak):.3g} deg)")
        return out
    if p.min_tilted_duration_s > 0:
        dt = np.diff(t, append=t[-1])
        tilted = float(dt[abs_th > p.min_tilt_rad].sum())
        if tilted < p.min_tilted_duration_s:
            out.kind = "tilted too briefly"
            out.reason = (f"only {1e3 * tilted:.3g} ms with |theta| > "
                          f"{math.degrees(p.min_tilt_rad):.3g} deg, need "
                          f"{1e3 * p.min_tilted_duration_s:.3g} ms")
            return out
    noise = tilt_noise_rad(th)
    floor = max(p.theta_floor_rad, p.noise_factor * noise)
    out.theta_noise_rad, out.floor_rad = noise, floor
    # the last sign change between samples above the floor: those below it (exact
    # zeros, 1e-12 rad) are never fitted, and their sign is noise
    nonzero = np.flatnonzero(abs_th > floor)
    sign = np.sign(th[nonzero])
    change = np.flatnonzero(sign[1:] != sign[:-1])
    start = int(nonzero[change[-1] + 1]) if len(change) else 0
    seg = slice(start, len(th))
    above = abs_th[seg] > floor
    zs, ths, vs = z[seg][above], abs_th[seg][above], v[seg][above]
    fs = None if f is None else f[seg][above]
    if len(zs) < 2 or not np.any(zs >= z_min_m):
        out.kind = "never above the noise floor"
        out.reason = (f"|theta| never rises above its floor {math.degrees(floor):.3g} deg "
                      f"after its last sign change and deeper than {z_min_m:.3g} m")
        return out
    ln_th = np.log(ths)        # ths > floor > 0: finite
    out.z_m, out.ln_theta = zs, ln_th
    moving = (vs > 0) & (zs >= z_min_m)
    cut_ok = math.isfinite(h0_kg_m) and math.isfinite(mass_kg) and fs is not None \
        and np.isfinite(fs).any()
    if cut_ok:
        gamma = gamma_per_m2
        if gamma is None or not math.isfinite(gamma):
            deep = zs >= z_min_m
            lam_first = (_fit_window(zs[deep], ln_th[deep], noise / ths[deep], p.method,
                                     h0_kg_m / mass_kg).lambda_plus_per_m
                         if deep.sum() > 4 else math.nan)
            gamma = lam_first ** 2 - (h0_kg_m / mass_kg) * lam_first
        cut_ok = math.isfinite(gamma)
    if cut_ok:
        err = lambda_error(zs, vs, h0_kg_m=h0_kg_m, mass_kg=mass_kg,
                           gravity_m_s2=gravity_m_s2, gamma_per_m2=gamma,
                           f_N=np.nan_to_num(fs, nan=mass_kg * gravity_m_s2))
        out.error_z_m, out.error = zs, err
        good = moving & (np.abs(err) <= p.max_lambda_error)
    else:
        good = moving
    win = _longest_run(good)
    n = win.stop - win.start
    out.window, out.n_points = win, n
    if n < max(p.min_points, 3):
        out.kind = "too few points in the exponential part"
        out.reason = (f"only {n} samples in the exponential part (|theta| above "
                      f"{math.degrees(floor):.3g} deg"
                      + (f", |lambda'/lambda - 1| <= {p.max_lambda_error:g}" if cut_ok else "")
                      + f"), need {max(p.min_points, 3)}")
        return out
    growth = float(np.exp(np.ptp(ln_th[win])))
    if growth < p.min_growth:
        out.kind = "too little growth in the exponential part"
        out.reason = (f"|theta| grows only by a factor {growth:.3g} over the exponential part, "
                      f"need {p.min_growth:.3g}")
        return out
    if float(np.ptp(zs[win])) <= 0:
        out.kind = out.reason = "no depth change over the exponential part"
        return out
    c = h0_kg_m / mass_kg if (math.isfinite(h0_kg_m) and math.isfinite(mass_kg)) else None
    fit = _fit_window(zs[win], ln_th[win], noise / ths[win], p.method, c)
    out.method = "two_mode" if (p.method == "two_mode" and c is not None) else "line"
    out.line_lambda_per_m = linear_fit(zs[win], ln_th[win])[1]
    out.intercept, out.z_ref_m, out.mode_ratio = fit.ln_a, fit.z_ref_m, fit.ratio
    out.c_per_m = c if c is not None else math.nan
    out.residual_correlation = fit.residual_correlation
    if fit.at_bound or not math.isfinite(fit.lambda_plus_per_m):
        out.kind = "two-mode fit did not converge"
        out.reason = (f"the two-mode fit ended on a bound (lambda+ = {fit.lambda_plus_per_m:.3g}"
                      f" 1/m, theta_0-/theta_0+ = {fit.ratio:.3g})")
        return out
    out.lambda_plus_per_m, out.lambda_err_per_m = fit.lambda_plus_per_m, fit.lambda_err_per_m
    return out


def _fit_window(z, ln_th, noise_ln, method: str, c_per_m: float | None) -> ModeFit:
    """:func:`fit_modes` with the method's choice (the line when h0/m is unknown)."""
    noise = float(np.median(noise_ln)) if len(noise_ln) else 0.0
    return fit_modes(z, ln_th, c_per_m=c_per_m if method == "two_mode" else None,
                     noise_ln=noise)


def group_lambda(fits: list[RotationFit]) -> tuple[float, float, float, int]:
    """Group mean of lambda+, its standard error and the spread (standard deviation).

    Returns
    -------
    mean, err, spread : float
        NaN when no trajectory was measured; for one trajectory ``err`` is its fit
        error and ``spread`` NaN.
    n : int
    """
    lam = np.array([f.lambda_plus_per_m for f in fits if f.measured])
    if len(lam) == 0:
        return math.nan, math.nan, math.nan, 0
    if len(lam) == 1:
        one = [f for f in fits if f.measured][0]
        return float(lam[0]), float(one.lambda_err_per_m), math.nan, 1
    sd = float(lam.std(ddof=1))
    return float(lam.mean()), sd / math.sqrt(len(lam)), sd, len(lam)
