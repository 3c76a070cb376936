"""Gradient-squared (G^2) of flattened frames and the photoelastic forces on the nose.

Stencil
-------
The photoelastic labs' G^2 (Howell, Behringer & Veje 1999; Clark et al. 2012 and
Clark, Petersen & Behringer, Sec. III C): at each pixel, four central differences
across it, horizontal, vertical and the two diagonals, squared and weighted
1/4, 1/4, 1/8, 1/8 (the squared derivatives along the four directions: a
diagonal neighbour is sqrt(2) farther away)::

    G2 = 1/4 (I[r, u+1] - I[r, u-1])^2 + 1/4 (I[r+1, u] - I[r-1, u])^2
       + 1/8 (I[r+1, u+1] - I[r-1, u-1])^2 + 1/8 (I[r+1, u-1] - I[r-1, u+1])^2

Computed in floating point for every input dtype (integer differences wrap around
or overflow when squared in the input's own type, a known failure of G^2 codes on
12- and 16-bit frames): float64 for integer and float64 input, float32 for
float32 input. (pepe-granular's ``gSquared`` divides this sum by a further 4; the
factor is irrelevant once calibrated, but calibration and measurement must use the
same stencil, which is this one.)

Forces
------
A grain's summed G^2 is far from linear in its load at ~10 px per grain: it grows
roughly as F^2 at low load and saturates once the fringes are finer than a pixel.
A single ``newton_per_g2`` applied to a whole region therefore misreads the force
(it cannot be right both for many lightly loaded grains and for one heavily loaded
one). :func:`region_forces` sums G^2 per *grain-sized patch* along each region
and converts every patch with the inverse of the calibration curve
(``curve_g2`` -> ``curve_force_N``, monotone interpolation), then adds the
patch forces. The patches follow the signal: the region's G^2 is profiled
along its arc coordinate (1 px bins, :mod:`photoimpact.regions`), smoothed over a
third of a grain, and cut at the minima between peaks at least ~0.6 grain apart,
longer stretches being cut into pieces about one grain long; so a loaded grain is
not split between two patches, and two neighbouring loaded grains are not merged.
Without a curve the linear ``newton_per_g2`` is used on the region's sum.

The sections are measured on *one* band along the whole nose (region ``nose``,
one grain wide) and split patch by patch (:func:`_nose_force`): a patch whose
grain lies within half a grain of the apex is the tip's, the others belong to
the half of the nose they lie on. A patch lies where its peak is (the maximum of
the smoothed profile, the loaded grain), not at its G^2-weighted centre: a peak's
patch is two grains long and takes its weaker neighbours' G^2, which pull the
centre towards them (the paper-scale s = 0.5 tip read +19.9 % with the centre, its
side chains' patches next to the apex counted as the tip's; +8.1 % with the peak).
Bands and a tip disk measured apart shared the
chains near the tip: the disk (one grain in radius) took 10-24 % of each side's
chains at a blunt tip, the bands took 10-25 % of the tip's, and a grain cut by a
region boundary was read twice through the concave inverse curve, each piece on
its own (s = 0.5 at 0.75 mm/px, true pose: tip 1.22, sides 1.15-1.17 of the truth
on frames whose chains are all under 6 N; one band: 1.11, 1.02-1.07).

Noise
-----
White noise of variance ``s^2(x)`` on the flattened frame adds to a pixel's G^2 on
average ``sum_d w_d (s^2(x + e_d) + s^2(x - e_d))`` (``1.5 s^2`` for uniform noise:
the weights sum to 3/4 and each difference has variance ``2 s^2``). The camera's
noise is Poisson-Gaussian, its variance linear in the counts
(:class:`NoiseModel`, fitted by :func:`fit_noise_model` to frames of a still scene),
so the floor is a map (:func:`g2_floor_map`): higher on the grains than in the
gaps between them and under the bright part of the light. :func:`region_forces`
subtracts the floor of every patch and inverts the curve as an odd function. The
patches whose G^2 is within ``dead_zone_sigmas`` standard deviations of the noise
(the summed G^2 of white noise over N pixels has variance ``5.125 s^4 N``, from
the stencil's kernel autocorrelation; about twice that, relative to its mean, when
the negative values are clipped) are read on the secant from zero to the curve at
the dead zone's edge (:data:`DEFAULT_LOW_END`): the curve itself, steep at ~F^4
near zero load, would turn the skewed noise into force, and dropping them would
lose the weakest chains. The secant is linear in G^2, so the noise's zero mean
becomes a zero-mean force, provided the floor is right: a stencil that reads the
dark intruder, whose clipped pixels carry no noise, is left out with its floor
(:data:`DARK_NOISE_SIGMAS`), and the force band starts 3 px from the outline and
keeps to the bed (:data:`photoimpact.regions.FORCE_MARGIN_PX`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.interpolate import PchipInterpolator

from ..regions import NOSE_REGION, Region, _check_covers, _strip_spans  # noqa: F401
# the flattening's own compiled kernel, reused by the fused chunk pass (one formula)
from .flatten import _read_only

#: Weights of the horizontal, vertical and two diagonal squared central differences.
G2_WEIGHTS = (0.25, 0.25, 0.125, 0.125)
#: Mean G^2 per pixel of white noise of unit variance (each difference has variance 2).
G2_PER_NOISE_VARIANCE = 2.0 * sum(G2_WEIGHTS)
#: Patches: the profile along the arc is smoothed over this fraction of a patch.
PATCH_SMOOTH_FRACTION = 1.0 / 3.0
#: Patches: peaks closer than this fraction of a patch are merged into one patch.
PATCH_MIN_PEAK_SEPARATION = 0.8
#: Patches: a peak's patch is this many patch lengths long (a loaded grain's G^2
#: spreads over its diameter, up to 1.2 d for the large grains, plus the blur).
PATCH_PEAK_LENGTH = 2.0
#: Variance of the summed G^2 of unit white noise per pixel (large patch): twice the
#: sum of squares of the stencil's kernel autocorrelation, 2 (1.5^2 + 2 sum w_d^2).
G2_SUM_VAR_PER_PX = 2.0 * (G2_PER_NOISE_VARIANCE ** 2 + 2.0 * sum(w * w for w in G2_WEIGHTS))
#: In units of the floor: var(sum G^2) = this * sum_x floor(x)^2.
G2_SUM_VAR_PER_FLOOR2 = G2_SUM_VAR_PER_PX / G2_PER_NOISE_VARIANCE ** 2
#: The same for G^2 of ``max(noise, 0)``: the clipped values' differences are more
#: strongly correlated; Monte Carlo of unit white noise gives 4.1 (12 x 12 px patches)
#: to 4.6 (40 x 40 px) (2.0 and 2.2 unclipped, against the formula's 2.28).
G2_SUM_VAR_PER_FLOOR2_CLIPPED = 4.6
#: Patches whose floor-subtracted G^2 is within this many noise standard deviations
#: of zero are read by the low end (:data:`DEFAULT_LOW_END`), not by the curve. The
#: summed G^2 of noise is skewed (a sum of squares), and the odd inverse curve, concave
#: above zero, turns that zero-mean noise into a net negative force; dropping the
#: patches instead (the ``"zero"`` low end) leaves, at 2 sigma, +0.08 N per frame on
#: an unloaded 0.5 mm/px bed (5 % of noise-only patches above, 2.4 % below), at 3 sigma
#: a tenth of that, but loses a grain under ~0.3 N (a patch G^2 of ~3 sigma at
#: 0.75 mm/px).
DEFAULT_DEAD_ZONE_SIGMAS = 3.0
#: A flattened pixel more than this many of its noise standard deviations below the
#: unloaded bed is the dark intruder (or its blurred edge): clipped to zero it carries no
#: noise, so a G^2 stencil that reads it would have the floor map's noise (which takes
#: every pixel as bed) over-subtracted. Such stencils are left out of the profile, their
#: G^2 and their floor. At 4 sigma the bed's own noise marks ~3e-5 of the pixels, so the
#: test selects nothing there and adds no bias (2 sigma would catch 2 % of the pixels and
#: leave out the stencils around them, ~15 %, whose clipped G^2 is below average: a net
#: positive reading on an unloaded bed).
DARK_NOISE_SIGMAS = 4.0
#: Mean G^2 of the clipped noise per unit pixel variance (uniform variance): the floor
#: map's ``sum_w w ((v + v)/2 - v/pi)``, with the stencil's weights.
G2_PER_NOISE_VARIANCE_CLIPPED = sum(G2_WEIGHTS) * (1.0 - 1.0 / math.pi)
#: Patches within the dead zone: ``"secant"`` reads them on the line from zero to the
#: curve at the dead zone's edge (linear in G^2, so zero-mean noise gives zero-mean
#: force however skewed it is, and a weak chain gives part of its force instead of
#: none: the default study's sides carrying 0.3-1 N read 0.79-1.03 of the truth
#: instead of 0.52-0.89); ``"zero"`` drops them (no noise from the unloaded patches,
#: but a grain under ~0.3 N at 0.75 mm/px is lost).
DEFAULT_LOW_END = "secant"
LOW_ENDS = ("zero", "secant")
#: Noise of a per-pixel median of N frames relative to one frame's, squared (pi / 2N).
MEDIAN_VARIANCE_FACTOR = math.pi / 2.0
#: Level bins of the noise-model fit.
NOISE_FIT_BINS = 24
#: Frames whose noise is below the counts' step (the median absolute difference of
#: consecutive frames 0 in all but one level bin) get the variance of their frame
#: differences within this many counts: the rounding and any sub-count noise, not
#: the motion of the scene [counts].
NOISE_FALLBACK_MAX_DIFF = 3.0
#: G^2 is taken of the positive part of the flattened frame: between crossed
#: polarisers the photoelastic light only ever brightens a grain, so negative values
#: are noise, the (dark) intruder and its blurred edge, or grains it displaced. On
#: the synthetic stacks the dark intruder's edge otherwise leaks ~6 units of G^2
#: per side into bands starting 1.5 px out (more than a 1 N chain gives).
CLIP_NEGATIVE = True
#: Patches: a peak of the smoothed profile gets its own patch when it stands this
#: many noise standard deviations above zero.
PATCH_PEAK_SIGMAS = 3.0
#: Tilt grid [rad] on which :func:`vertical_force` evaluates the sides' normals.
VERTICAL_GRID_RAD = 1.0e-3
#: Patch methods of :func:`region_forces`.
PATCH_METHODS = ("peaks", "tiles", "region")


# --------------------------------------------------------------------------- stencil

def g2_image(img: np.ndarray) -> np.ndarray:
    """G^2 of the interior of an image (the one-pixel border is the stencil's halo).

    Parameters
    ----------
    img : ndarray, shape (H, W)
        Any real dtype (uint8, uint16, int, float32, float64).

    Returns
    -------
    ndarray, shape (H - 2, W - 2)
        float32 for float32 input, else float64; exact up to the final rounding
        (integer input is differenced in float64, where the differences and
        their squares of 16-bit values are exact).
    """
    a = np.asarray(img)
    if a.ndim != 2:
        raise ValueError(f"g2_image needs a 2-D image, got shape {a.shape}")
    dtype = np.float32 if a.dtype == np.float32 else np.float64
    a = a.astype(dtype, copy=False)
    dh = a[1:-1, 2:] - a[1:-1, :-2]
    dv = a[2:, 1:-1] - a[:-2, 1:-1]
    d1 = a[2:, 2:] - a[:-2, :-2]
    d2 = a[2:, :-2] - a[:-2, 2:]
    wh, wv, w1, w2 = (dtype(w) for w in G2_WEIGHTS)
    return wh * dh * dh + wv * dv * dv + w1 * d1 * d1 + w2 * d2 * d2


@njit(cache=True, nogil=True)
def _profile(a, r0, c0, spans, tip_u, tip_r, tip_scale, n_bins, floor, fo_r, fo_c,
             floor_scalar, prof, flo, flo2):
    """Sum G^2 of the spans' pixels into 1-px arc bins, with the noise floor per bin.

    ``a`` is a window of the frame whose top-left pixel is frame pixel ``(r0, c0)``;
    ``floor`` one whose top-left pixel is ``(fo_r, fo_c)`` (unused when
    ``floor_scalar`` >= 0, a uniform floor). Returns the total G^2. The callers take
    the positive part of ``a`` first when G^2 is of ``max(flat, 0)``
    (:func:`_kernel_window`): once per pixel rather than at each of the stencil's
    eight reads (the same values), and mark the dark intruder's pixels NaN
    (:data:`DARK_NOISE_SIGMAS`): a stencil that reads one has a NaN G^2 and is left
    out, its G^2 and its floor.

    Each span is done in three loops: its pixels' G^2 and their bins (loops the
    compiler vectorises), then the sums into the bins, run by run of consecutive
    pixels in one bin, in the spans' order (the order, and so the sums, do not
    depend on the chunking or the workers).
    """
    total = 0.0
    gbuf = np.empty(a.shape[1])
    bbuf = np.empty(a.shape[1], np.int64)
    for k in range(spans.shape[0]):
        row = spans[k, 0]
        i = int(row) - r0
        ja = int(spans[k, 1])
        m = int(spans[k, 2]) + 1 - ja
        x0 = ja - c0
        # the three rows' pixels x0 - 1 .. x0 + m: pixel q of the span is column q + 1,
        # indexed unsigned (no slices, no wrap-around checks: see _flatten_reach)
        iu, im, idn = np.uint64(i - 1), np.uint64(i), np.uint64(i + 1)
        cb = np.uint64(x0 - 1)
        one, two = np.uint64(1), np.uint64(2)
        for q in range(m):
            c = cb + np.uint64(q)
            dh = a[im, c + two] - a[im, c]
            dv = a[idn, c + one] - a[iu, c + one]
            e1 = a[idn, c + two] - a[iu, c]
            e2 = a[idn, c] - a[iu, c + two]
            gbuf[q] = 0.25 * (dh * dh + dv * dv) + 0.125 * (e1 * e1 + e2 * e2)
        if tip_scale > 0:
            for q in range(m):
                ang = math.atan2(row - tip_r, (ja + q) - tip_u) + 0.5 * math.pi
                if ang < 0:
                    ang += 2 * math.pi
                bbuf[q] = min(max(int(ang * tip_scale), 0), n_bins - 1)
        else:
            t0, dt, s0, s1 = spans[k, 3], spans[k, 4], spans[k, 5], spans[k, 6]
            for q in range(m):
                t = min(max(t0 + (ja + q) * dt, 0.0), 1.0)
                bbuf[q] = min(max(int(s0 + t * (s1 - s0)), 0), n_bins - 1)
        # the sums into the bins, a run of pixels in one bin at a time (consecutive
        # pixels of a row mostly share their bin: adding each one to the bin in memory
        # waits for the previous addition, a run's sum in registers does not)
        fr = np.uint64(max(int(row) - fo_r, 0))
        fx0 = np.uint64(max(ja - fo_c, 0))
        cur = -1
        sg = sf = sf2 = 0.0
        for q in range(m):
            g = gbuf[q]
            if not g >= 0:          # NaN: the stencil read the dark intruder
                continue
            f = floor_scalar if floor_scalar >= 0 else float(floor[fr, fx0 + np.uint64(q)])
            b = bbuf[q]
            if b != cur:
                if cur >= 0:
                    total += sg
                    prof[cur] += sg
                    flo[cur] += sf
                    flo2[cur] += sf2
                cur = b
                sg = sf = sf2 = 0.0
            sg += g
            sf += f
            sf2 += f * f
        if cur >= 0:
            total += sg
            prof[cur] += sg
            flo[cur] += sf
            flo2[cur] += sf2
    return total


@njit(cache=True, nogil=True)
def _smooth(prof, smooth_len, out):
    """The profile's running mean over ``smooth_len`` bins (``2 (smooth_len // 2) + 1``,
    shorter at the ends) into ``out``: the smoothed profile the patches' peaks are found
    on and placed at."""
    n = prof.shape[0]
    half = max(int(smooth_len // 2), 0)
    for k in range(n):
        lo, hi = max(0, k - half), min(n, k + half + 1)
        s = 0.0
        for q in range(lo, hi):
            s += prof[q]
        out[k] = s / (hi - lo)


@njit(cache=True, nogil=True)
def _segment(prof, ps, var, patch_len, smooth_len, min_sep, peak_len, peak_sigmas, bounds):
    """Cut a profile into patches; writes bin boundaries into ``bounds``, returns their count.

    ``ps`` is the profile smoothed over ``smooth_len`` bins (:func:`_smooth`).
    Patches are [bounds[k], bounds[k+1]). Each peak of the smoothed profile that
    stands ``peak_sigmas`` noise standard deviations above zero (``var``: the noise
    variance of each bin; peaks closer than ``min_sep`` bins keep the higher) gets a
    patch ``peak_len`` long centred on it, shortened to the minimum of the profile
    towards a neighbouring peak when they are closer; the stretches between peak
    patches are cut into pieces of at most ``patch_len``. (Centring patches on
    peaks of pure noise would bias them upwards.)
    """
    n = prof.shape[0]
    half = max(int(smooth_len // 2), 0)
    sd = np.empty(n)
    for k in range(n):
        lo, hi = max(0, k - half), min(n, k + half + 1)
        v = 0.0
        for q in range(lo, hi):
            v += var[q]
        sd[k] = math.sqrt(v) / (hi - lo)
    # local maxima (plateaus count once, at their first bin), significant
    cand = np.empty(n, np.int64)
    nc = 0
    for k in range(n):
        left = ps[k - 1] if k > 0 else -np.inf
        right = ps[k + 1] if k < n - 1 else -np.inf
        if ps[k] > peak_sigmas * sd[k] and ps[k] > 0.0 and ps[k] > left and ps[k] >= right:
            cand[nc] = k
            nc += 1
    order = np.argsort(-ps[cand[:nc]])
    kept = np.empty(nc, np.int64)
    nk = 0
    for o in order:
        k = cand[o]
        ok = True
        for q in range(nk):
            if abs(kept[q] - k) < min_sep:
                ok = False
                break
        if ok:
            kept[nk] = k
            nk += 1
    peaks = np.sort(kept[:nk])
    # peak patches [lo, hi)
    lo = np.empty(nk, np.int64)
    hi = np.empty(nk, np.int64)
    hw = peak_len / 2.0
    for q in range(nk):
        lo[q] = max(0, int(math.floor(peaks[q] + 0.5 - hw)))
        hi[q] = min(n, int(math.floor(peaks[q] + 0.5 + hw)))
    for q in range(nk - 1):
        if hi[q] > lo[q + 1]:
            a, b = peaks[q], peaks[q + 1]
            m = a + 1
            for k in range(a + 1, b + 1):
                if ps[k] < ps[m]:
                    m = k
            hi[q] = m
            lo[q + 1] = m
    # assemble: gaps tiled by pieces of at most patch_len
    nb = 0
    pos = 0
    for q in range(nk + 1):
        end = lo[q] if q < nk else n
        gap = end - pos
        if gap > 0:
            pieces = int(math.ceil(gap / patch_len))
            for p in range(pieces):
                bounds[nb] = pos + (gap * p) // pieces
                nb += 1
        if q < nk:
            bounds[nb] = lo[q]
            nb += 1
            pos = hi[q]
    bounds[nb] = n
    return nb + 1


# --------------------------------------------------------------------------- calibration

class G2ToForce:
    """The inverse calibration: force [N] of a grain-sized patch from its summed G^2.

    Parameters
    ----------
    photoelastic : photoimpact.scene.Photoelastic
        ``curve_g2``/``curve_force_N`` (non-linear, preferred) and/or
        ``newton_per_g2`` (linear), ``g2_range``, ``patch_px``.

    Notes
    -----
    The curve is interpolated monotonically (PCHIP) through the origin and the
    calibration points, extended above its last point along the secant of its
    last two points, and extended to negative G^2 (a noise-floor-subtracted patch
    that carries noise only) as an odd function, so that pure noise averages to
    zero force.
    """

    def __init__(self, photoelastic):
        self.photoelastic = photoelastic
        self.newton_per_g2 = photoelastic.newton_per_g2
        g = np.asarray(photoelastic.curve_g2, float)
        f = np.asarray(photoelastic.curve_force_N, float)
        self.has_curve = len(g) >= 2
        if self.has_curve:
            keep = g > 0
            g, f = g[keep], f[keep]
            self._g = np.concatenate([[0.0], g])
            self._f = np.concatenate([[0.0], f])
            self._pchip = PchipInterpolator(self._g, self._f, extrapolate=False)
            self._top_slope = (self._f[-1] - self._f[-2]) / (self._g[-1] - self._g[-2])
            #: knots and power-form coefficients (4, n-1) for the compiled kernel
            self.knots = np.ascontiguousarray(self._pchip.x, float)
            self.coeffs = np.ascontiguousarray(self._pchip.c, float)
        else:
            self.knots = np.zeros(1)
            self.coeffs = np.zeros((4, 0))
            self._top_slope = 0.0
        if not self.has_curve and self.newton_per_g2 is None:
            raise ValueError("the calibration has neither curve_g2 nor newton_per_g2")
        rng = photoelastic.g2_range
        self.g2_high = float(rng[1]) if len(rng) == 2 else (float(g[-1]) if self.has_curve
                                                            else math.inf)
        self.patch_px = photoelastic.patch_px

    def force(self, g2) -> np.ndarray:
        """Patch force [N] for patch G^2 (odd in G^2, linear above the curve)."""
        g = np.asarray(g2, float)
        if not self.has_curve:
            return self.newton_per_g2 * g
        a = np.abs(g)
        top = self._g[-1]
        out = np.where(a <= top, self._pchip(np.minimum(a, top)),
                       self._f[-1] + (a - top) * self._top_slope)
        return np.sign(g) * out


# --------------------------------------------------------------------------- forces

@dataclass(frozen=True)
class RegionForce:
    """Photoelastic force measured on one region of one frame.

    Attributes
    ----------
    force_N : float
        Sum of the patch forces [N] (normal to the side for ``left``/``right``,
        vertical for ``tip``); NaN when the region has no pixels.
    fz_up_N : float
        Its upward component [N]: each patch force times the upward component of
        the inward normal at the patch (the force itself for the tip).
    g2_sum : float
        Raw summed G^2 of the region (before the floor is subtracted).
    n_px : int
        Pixels summed (inside the frame).
    coverage : float
        Fraction of the region inside the frame.
    n_patches : int
        Patches the region was cut into.
    out_of_range : bool
        Some patch's G^2 exceeded the calibrated range (``g2_range``).
    max_patch_g2 : float
        Largest patch G^2 (after the floor).
    """

    force_N: float
    fz_up_N: float
    g2_sum: float
    n_px: int
    coverage: float
    n_patches: int
    out_of_range: bool
    max_patch_g2: float


def _profile_bins(region: Region) -> tuple[float, float, float, int]:
    """Arc-coordinate layout of a region's profile: tip centre and scale, number of bins.

    A side band's bins run along its arc coordinate (one per px); the tip disk's
    around the tip, ``scale`` px of arc per radian.
    """
    if region.tip_uv is not None:
        tu, tr, scale = region.tip_uv
        return float(tu), float(tr), float(scale), int(math.ceil(2 * math.pi * scale)) + 1
    return 0.0, 0.0, 0.0, int(math.ceil(float(region.spans[:, 6].max()))) + 1


def region_g2_profile(flat: np.ndarray, region: Region, origin=(0, 0), *,
                      g2_floor=0.0, clip_negative: bool = CLIP_NEGATIVE):
    """G^2 of a region's pixels, summed into 1-px bins of its arc coordinate.

    Parameters
    ----------
    flat : ndarray, shape (h, w)
        Window of the flattened frame whose top-left pixel is frame pixel ``origin``;
        it must hold the region's box plus a one-pixel halo
        (:func:`photoimpact.regions.union_window`).
    region : Region
    origin : (int, int)
        (row, col) of ``flat[0, 0]`` in the frame.
    g2_floor : float or ndarray
        Noise floor of G^2 per pixel: a number, or a window aligned with ``flat``
        (:func:`g2_floor_map` cut to the same window).
    clip_negative : bool
        Take G^2 of ``max(flat, 0)``: the photoelastic light only ever brightens a
        grain, so negative values are noise, the intruder or grains it displaced.

    Returns
    -------
    profile : ndarray (n_bins,)
        Summed G^2 per arc bin.
    floor : ndarray (n_bins,)
        Summed noise floor per bin.
    floor_sq : ndarray (n_bins,)
        Summed squared floor per bin (for the noise variance).
    total : float
        Summed G^2 of the region.
    """
    if region.n_px == 0:
        z = np.zeros(0)
        return z, z, z, 0.0
    _check_covers(region, flat.shape, origin, halo=1)
    tu, tr, scale, n_bins = _profile_bins(region)
    prof = np.zeros(n_bins)
    flo = np.zeros(n_bins)
    flo2 = np.zeros(n_bins)
    # float64 (exact for every input): the stencil's vectorised loop narrows the
    # differences of widened float32 values to float32 (see _chunk_kernel)
    a, fl_arr, fl_scalar = _kernel_window(flat, g2_floor, clip_negative)
    total = _profile(a, int(origin[0]), int(origin[1]), _f64(region.spans), float(tu),
                     float(tr), float(scale), n_bins, fl_arr,
                     int(origin[0]), int(origin[1]), fl_scalar, prof, flo, flo2)
    return prof, flo, flo2, float(total)


def patch_bounds(profile: np.ndarray, patch_px: float, method: str = "peaks",
                 noise_var=None) -> np.ndarray:
    """Boundaries of the grain-sized patches along a G^2 profile (1-px bins).

    Parameters
    ----------
    profile : ndarray (n_bins,)
        G^2 per bin (after the noise floor).
    patch_px : float
        Patch length [px] (about one grain diameter).
    noise_var : ndarray (n_bins,), optional
        Noise variance of each bin's G^2; peaks must stand
        :data:`PATCH_PEAK_SIGMAS` of it above zero (default: no noise).
    method : str
        ``"peaks"``: patches centred on the profile's peaks (module docstring);
        ``"tiles"``: fixed tiles of ``patch_px`` from the start of the arc;
        ``"region"``: one patch for the whole region.

    Returns
    -------
    ndarray of int
        Increasing bin indices, from 0 to ``len(profile)``; patch k is
        ``[b[k], b[k+1])``.
    """
    n = len(profile)
    if n == 0:
        return np.zeros(1, np.int64)
    if method == "region":
        return np.array([0, n], np.int64)
    if method == "tiles":
        k = max(1, int(round(n / patch_px)))
        return np.unique(np.round(np.linspace(0, n, k + 1)).astype(np.int64))
    if method != "peaks":
        raise ValueError(f"method must be one of {PATCH_METHODS}, got {method!r}")
    bounds = np.empty(n + 2, np.int64)
    var = np.zeros(n) if noise_var is None else np.ascontiguousarray(noise_var, float)
    profile = np.ascontiguousarray(profile, float)
    smoothed = np.empty(n)
    _smooth(profile, float(PATCH_SMOOTH_FRACTION * patch_px), smoothed)
    m = _segment(profile, smoothed, var, float(patch_px),
                 float(PATCH_SMOOTH_FRACTION * patch_px),
                 float(PATCH_MIN_PEAK_SEPARATION * patch_px),
                 float(PATCH_PEAK_LENGTH * patch_px), float(PATCH_PEAK_SIGMAS), bounds)
    return np.unique(bounds[:m])


@njit(cache=True, nogil=True)
def _curve_force(g, knots, coeffs, top_slope, linear):
    """Odd inverse calibration of one patch (see :class:`G2ToForce`), compiled."""
    if coeffs.shape[1] == 0:
        return linear * g
    a = abs(g)
    n = knots.shape[0]
    top = knots[n - 1]
    if a >= top:
        f_top = ((coeffs[0, n - 2] * (top - knots[n - 2]) + coeffs[1, n - 2])
                 * (top - knots[n - 2]) + coeffs[2, n - 2]) * (top - knots[n - 2]) \
            + coeffs[3, n - 2]
        v = f_top + (a - top) * top_slope
    else:
        lo, hi = 0, n - 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if knots[mid] <= a:
                lo = mid
            else:
                hi = mid
        dx = a - knots[lo]
        v = ((coeffs[0, lo] * dx + coeffs[1, lo]) * dx + coeffs[2, lo]) * dx + coeffs[3, lo]
    return v if g >= 0 else -v


@njit(cache=True, nogil=True)
def _patch_bounds(sig, ps, flo2, var_per_floor2, method, patch_len, smooth_len, min_sep,
                  peak_len, peak_sigmas, cuts, bounds):
    """Patch boundaries of a profile (``method`` 0 peaks, 1 tiles, 2 one patch between
    the ``cuts``; ``ps``: the profile smoothed by :func:`_smooth`); writes into
    ``bounds``, returns their count."""
    n_bins = sig.shape[0]
    if method == 0:
        return _segment(sig, ps, var_per_floor2 * flo2, patch_len, smooth_len, min_sep,
                        peak_len, peak_sigmas, bounds)
    nb = 0
    if method == 1:
        k = max(1, int(round(n_bins / patch_len)))
        for q in range(k + 1):
            b = int(round(n_bins * q / k))
            if nb == 0 or b > bounds[nb - 1]:
                bounds[nb] = b
                nb += 1
        return nb
    bounds[0] = 0
    nb = 1
    for cut in cuts:
        b = min(max(int(round(cut)), 0), n_bins)
        if b > bounds[nb - 1]:
            bounds[nb] = b
            nb += 1
    if n_bins > bounds[nb - 1]:
        bounds[nb] = n_bins
        nb += 1
    return nb


@njit(cache=True, nogil=True)
def _peak_at(ps, lo, hi):
    """Arc coordinate (bin centre) of the maximum of the smoothed profile ``ps`` over
    ``[lo, hi)`` (the first of equal maxima)."""
    best = -np.inf
    at = 0.5 * (lo + hi)
    for b in range(lo, hi):
        if ps[b] > best:
            best = ps[b]
            at = b + 0.5
    return at


@njit(cache=True, nogil=True)
def _patch_forces(prof, sig, flo2, bounds, nb, var_per_floor2, dead_zone, knots, coeffs,
                  top_slope, linear, g2_high, normals, nose, apex_arc, left_first, tip_half,
                  ps, out):
    """Convert the patches ``[bounds[q], bounds[q+1])`` of a profile into forces, compiled.

    The per-patch loop of :func:`_region_force` (``nose`` False: every patch is the
    region's, row 0 of ``out``; its upward component is taken with the normal at the
    patch's middle bin, or the force itself when ``normals`` has no rows) and of
    :func:`_nose_force` (``nose`` True: each patch goes to the tip, row 2, when its
    peak (:func:`_peak_at` on the smoothed profile ``ps``) lies within ``tip_half`` of
    ``apex_arc``, else to the half of the nose it lies on, rows 0 and 1; the normal
    is taken at that peak, the tip's force as vertical). A patch within
    ``|dead_zone|`` noise standard deviations of zero gives no force when
    ``dead_zone`` > 0, and the secant's when it is < 0 (the line from zero to the
    curve at the dead zone's edge; :data:`DEFAULT_LOW_END`; :func:`_dead_zone_code`
    makes the code). Writes ``out[q]``: force, upward
    component, raw G^2 of the patches, number of patches, out-of-range flag, largest
    patch G^2 (-inf without a patch).
    """
    for q in range(out.shape[0]):
        out[q, 0] = 0.0
        out[q, 1] = 0.0
        out[q, 2] = 0.0
        out[q, 3] = 0.0
        out[q, 4] = 0.0
        out[q, 5] = -np.inf
    for q in range(nb - 1):
        lo, hi = bounds[q], bounds[q + 1]
        if hi <= lo:
            continue
        g = 0.0
        v2 = 0.0
        raw = 0.0
        for b in range(lo, hi):
            g += sig[b]
            v2 += flo2[b]
            raw += prof[b]
        sec = 0
        if nose:
            # the patch lies where its grain is: the peak of the profile smoothed as
            # _segment smooths it (a peak's patch is two patch lengths long, and its
            # G^2-weighted centre leans towards whatever neighbour it holds)
            at = _peak_at(ps, lo, hi)
            if tip_half > 0 and abs(at - apex_arc) < tip_half:
                sec = 2
            elif (at < apex_arc) == (left_first > 0):
                sec = 0
            else:
                sec = 1
            c = int(at)
        else:
            c = (lo + hi) // 2
        out[sec, 2] += raw
        out[sec, 3] += 1.0
        out[sec, 5] = max(out[sec, 5], g)
        if g > g2_high:
            out[sec, 4] = 1.0
        thr = abs(dead_zone) * math.sqrt(var_per_floor2 * v2)
        if abs(g) <= thr:
            if dead_zone >= 0 or not thr > 0:
                continue
            f = g * (_curve_force(thr, knots, coeffs, top_slope, linear) / thr)
        else:
            f = _curve_force(g, knots, coeffs, top_slope, linear)
        out[sec, 0] += f
        if sec == 2 or normals.shape[0] == 0:
            out[sec, 1] += f
        else:
            out[sec, 1] += f * normals[min(max(c, 0), normals.shape[0] - 1), 1]


@njit(cache=True, nogil=True)
def _region_force(a, r0, c0, spans, tip_u, tip_r, tip_scale, n_bins, floor, fo_r, fo_c,
                  floor_scalar, var_per_floor2, method, patch_len, smooth_len, min_sep, peak_len,
                  peak_sigmas, dead_zone, knots, coeffs, top_slope, linear, g2_high, normals, out):
    """The whole of :func:`region_forces` for one region, compiled.

    ``method``: 0 peaks, 1 tiles, 2 one patch. ``normals`` (n, 2): outward normal per
    arc bin, or shape (0, 2) for a vertical force. Writes into ``out``: force, its
    upward component, raw G^2, number of patches, out-of-range flag, largest patch G^2.
    """
    prof = np.zeros(n_bins)
    flo = np.zeros(n_bins)
    flo2 = np.zeros(n_bins)
    total = _profile(a, r0, c0, spans, tip_u, tip_r, tip_scale, n_bins, floor, fo_r, fo_c,
                     floor_scalar, prof, flo, flo2)
    sig = prof - flo
    bounds = np.empty(n_bins + 2, np.int64)
    ps = np.empty(n_bins)
    if method == 0:
        _smooth(sig, smooth_len, ps)
    nb = _patch_bounds(sig, ps, flo2, var_per_floor2, method, patch_len, smooth_len, min_sep,
                       peak_len, peak_sigmas, np.zeros(0), bounds)
    res = np.empty((1, 6))
    _patch_forces(prof, sig, flo2, bounds, nb, var_per_floor2, dead_zone, knots, coeffs,
                  top_slope, linear, g2_high, normals, False, 0.0, 0.0, 0.0, ps, res)
    for q in range(6):
        out[q] = res[0, q]
    out[2] = total


@njit(cache=True, nogil=True)
def _nose_force(a, r0, c0, spans, n_bins, floor, fo_r, fo_c, floor_scalar, var_per_floor2,
                method, patch_len, smooth_len, min_sep, peak_len, peak_sigmas, dead_zone, knots,
                coeffs, top_slope, linear, g2_high, normals, apex_arc, left_first, tip_half, out):
    """Forces of the nose band, split into left, right and tip patch by patch, compiled.

    The band's G^2 profile along the whole nose is cut into patches as in
    :func:`_region_force` (``method`` 2: one patch per section, the bins before the
    tip window, in it and after it) and converted by :func:`_patch_forces`: each patch
    goes to the tip when its peak (:func:`_peak_at`, on the profile smoothed once for
    the patching and the peaks) lies within ``tip_half`` of ``apex_arc``, else to
    the half of the nose it lies on. Writes ``out[q]`` for q = left, right, tip:
    force, its upward component (the inward normal's at the patch's peak; the tip's
    force is taken as vertical), raw G^2 of
    its patches, number of patches, out-of-range flag, largest patch G^2 (NaN for a
    section without a patch).
    """
    prof = np.zeros(n_bins)
    flo = np.zeros(n_bins)
    flo2 = np.zeros(n_bins)
    _profile(a, r0, c0, spans, 0.0, 0.0, 0.0, n_bins, floor, fo_r, fo_c, floor_scalar, prof,
             flo, flo2)
    sig = prof - flo
    bounds = np.empty(n_bins + 2, np.int64)
    # the one-patch method: one patch per section (the bins before, in and after the tip
    # window; a nose without a tip is cut at the apex)
    cuts = np.empty(2)
    cuts[0] = apex_arc - tip_half
    cuts[1] = apex_arc + tip_half
    ps = np.empty(n_bins)
    _smooth(sig, smooth_len, ps)
    nb = _patch_bounds(sig, ps, flo2, var_per_floor2, method, patch_len, smooth_len, min_sep,
                       peak_len, peak_sigmas, cuts, bounds)
    _patch_forces(prof, sig, flo2, bounds, nb, var_per_floor2, dead_zone, knots, coeffs,
                  top_slope, linear, g2_high, normals, True, apex_arc, left_first, tip_half,
                  ps, out)
    for q in range(3):
        if out[q, 3] == 0:
            out[q, 5] = np.nan


def region_forces(flat: np.ndarray, regions: dict, calibration, *, origin=(0, 0),
                  g2_floor=0.0, patch_px: float | None = None, method: str = "peaks",
                  dead_zone_sigmas: float = DEFAULT_DEAD_ZONE_SIGMAS,
                  low_end: str = DEFAULT_LOW_END, clip_negative: bool = CLIP_NEGATIVE,
                  names=("left", "right", "tip")) -> dict:
    """Photoelastic force on each force region of one frame.

    Parameters
    ----------
    flat : ndarray, shape (h, w)
        Window of the flattened frame (:func:`photoimpact.stages.flatten.flatten`)
        holding every region's box plus a one-pixel halo, top-left at ``origin``.
    regions : dict of str -> Region
        From :func:`photoimpact.regions.regions_for_frame`. When it holds the nose
        band (``nose``, which comes with the force regions), ``left``, ``right`` and
        ``tip`` are measured on it and split patch by patch (:func:`_nose_force`;
        their ``n_px`` and ``coverage`` are the band's); otherwise each region is
        measured on its own.
    calibration : G2ToForce or photoimpact.scene.Photoelastic
        The calibration (curve and/or ``newton_per_g2``).
    origin : (int, int)
        Frame (row, col) of ``flat[0, 0]``.
    g2_floor : float or ndarray
        Noise floor of G^2 per pixel, a number or a window aligned with ``flat``
        (:func:`g2_floor_map`); subtracted from every patch.
    patch_px : float, optional
        Patch length along the region [px]; default the calibration's ``patch_px``.
    method : str
        Patching, see :func:`patch_bounds`; with a linear calibration only, the
        region is one patch.
    dead_zone_sigmas : float
        Patches within this many noise standard deviations of zero are read by the
        low end (0 to turn off).
    low_end : {"secant", "zero"}
        How they are read (:data:`DEFAULT_LOW_END`): on the secant from zero to the
        curve at the dead zone's edge, or as no force.
    clip_negative : bool
        See :func:`region_g2_profile`; must match the calibration's setting.
    names : iterable of str
        Regions to measure (those absent from ``regions`` are skipped).

    Returns
    -------
    dict of str -> RegionForce
    """
    conv = calibration if isinstance(calibration, G2ToForce) else G2ToForce(calibration)
    if patch_px is None:
        patch_px = conv.patch_px
    if conv.has_curve and (patch_px is None or not patch_px > 0):
        raise ValueError("patch_px is needed for the calibration curve")
    var_per_floor2 = G2_SUM_VAR_PER_FLOOR2_CLIPPED if clip_negative else G2_SUM_VAR_PER_FLOOR2
    if method not in PATCH_METHODS:
        raise ValueError(f"method must be one of {PATCH_METHODS}, got {method!r}")
    code = PATCH_METHODS.index(method) if conv.has_curve else 2
    plen = float(patch_px) if patch_px else 1.0
    a, fl_arr, fl_scalar = _kernel_window(flat, g2_floor, clip_negative)
    linear = float(conv.newton_per_g2) if conv.newton_per_g2 is not None else 0.0
    out = {}
    nose = regions.get(NOSE_REGION)
    if nose is not None and nose.split is not None:
        # the force regions measured as one band along the nose, split patch by patch
        wanted = [n for n in names if n in ("left", "right", "tip")
                  and (n != "tip" or nose.split[2] > 0)]
        if nose.n_px == 0:
            for name in wanted:
                out[name] = RegionForce(float("nan"), float("nan"), 0.0, 0, nose.coverage, 0,
                                        False, float("nan"))
            return out
        _check_covers(nose, flat.shape, origin, halo=1)
        n_bins = nose.arc_normals.shape[0] + 1     # the whole nose's length, as measure_chunk
        res3 = np.zeros((3, 6))
        _nose_force(a, int(origin[0]), int(origin[1]), _f64(nose.spans), n_bins, fl_arr,
                    int(origin[0]), int(origin[1]), fl_scalar, float(var_per_floor2), code,
                    plen,
                    float(PATCH_SMOOTH_FRACTION * plen), float(PATCH_MIN_PEAK_SEPARATION * plen),
                    float(PATCH_PEAK_LENGTH * plen), float(PATCH_PEAK_SIGMAS),
                    _dead_zone_code(dead_zone_sigmas, low_end), _f64(conv.knots),
                    _f64(conv.coeffs),
                    float(conv._top_slope), linear, float(conv.g2_high), _f64(nose.arc_normals),
                    float(nose.split[0]), float(nose.split[1]), float(nose.split[2]), res3)
        for name in wanted:
            q = ("left", "right", "tip").index(name)
            r = res3[q]
            out[name] = RegionForce(float(r[0]), float(r[1]), float(r[2]), nose.n_px,
                                    nose.coverage, int(r[3]), bool(r[4]), float(r[5]))
        return out
    res = np.zeros(6)
    for name in names:
        region = regions.get(name)
        if region is None:
            continue
        if region.n_px == 0:
            out[name] = RegionForce(float("nan"), float("nan"), 0.0, 0, region.coverage, 0,
                                    False, float("nan"))
            continue
        _check_covers(region, flat.shape, origin, halo=1)
        tu, tr, scale, n_bins = _profile_bins(region)
        normals = region.arc_normals
        normals = _NO_NORMALS if normals is None else _f64(normals)
        _region_force(a, int(origin[0]), int(origin[1]), _f64(region.spans), float(tu),
                      float(tr), float(scale), n_bins, fl_arr, int(origin[0]), int(origin[1]),
                      fl_scalar, float(var_per_floor2), code, plen,
                      float(PATCH_SMOOTH_FRACTION * plen),
                      float(PATCH_MIN_PEAK_SEPARATION * plen), float(PATCH_PEAK_LENGTH * plen),
                      float(PATCH_PEAK_SIGMAS), _dead_zone_code(dead_zone_sigmas, low_end),
                      _f64(conv.knots),
                      _f64(conv.coeffs), float(conv._top_slope), linear, float(conv.g2_high),
                      normals, res)
        out[name] = RegionForce(float(res[0]), float(res[1]), float(res[2]), region.n_px,
                                region.coverage, int(res[3]), bool(res[4]), float(res[5]))
    return out


def _f64(a) -> np.ndarray:
    """A float64 C-contiguous writable array, the kernels' type for small inputs."""
    a = np.ascontiguousarray(a, np.float64)
    return a if a.flags.writeable else a.copy()


def _dead_zone_code(dead_zone_sigmas: float, low_end: str) -> float:
    """The kernels' dead-zone argument: its width, negative for the secant low end."""
    if low_end not in LOW_ENDS:
        raise ValueError(f"low_end must be one of {LOW_ENDS}, got {low_end!r}")
    if not dead_zone_sigmas >= 0:
        raise ValueError(f"dead_zone_sigmas must be >= 0, got {dead_zone_sigmas}")
    return -float(dead_zone_sigmas) if low_end == "secant" else float(dead_zone_sigmas)


def _dark_scale(clip_negative: bool) -> float:
    """The dark test's factor of ``sqrt(floor)`` on one pixel (0: no test).

    A pixel's noise variance is ``floor / G2_PER_NOISE_VARIANCE_CLIPPED`` (uniform
    variance); the test is for clipped G^2, whose floor assumes every pixel is bed.
    """
    if not clip_negative:
        return 0.0
    return DARK_NOISE_SIGMAS / math.sqrt(G2_PER_NOISE_VARIANCE_CLIPPED)


def dark_threshold_map(g2_floor, clip_negative: bool = CLIP_NEGATIVE) -> np.ndarray:
    """Per pixel, the flattened level below which a pixel is the dark intruder.

    ``-DARK_NOISE_SIGMAS`` noise standard deviations (:func:`_dark_scale`); ``-inf``
    where there is no floor or without clipping (no pixel is dark).

    Parameters
    ----------
    g2_floor : float or ndarray (H, W)
        The noise floor, uniform or a map (:func:`g2_floor_map`).
    clip_negative : bool

    Returns
    -------
    ndarray of float32, the shape of ``g2_floor``
    """
    fl = np.asarray(g2_floor, np.float64)
    k = _dark_scale(clip_negative)
    thr = np.asarray(-k * np.sqrt(np.maximum(fl, 0.0)))
    thr[~(thr < 0)] = -np.inf
    return thr.astype(np.float32)


_DARK_CACHE: dict = {}


def _dark_map_of(floor: np.ndarray, clip_negative: bool) -> np.ndarray:
    """:func:`dark_threshold_map` of a run's floor map, made once (the last map kept:
    a run passes the same floor with every chunk)."""
    # the same memory (the cache holds the map, so its address is not reused) and shape
    key = (floor.__array_interface__["data"][0], floor.shape, floor.strides,
           bool(clip_negative))
    hit = _DARK_CACHE.get("map")
    if hit is None or hit[0] != key:
        hit = (key, floor, _read_only(dark_threshold_map(floor, clip_negative)))
        _DARK_CACHE["map"] = hit
    return hit[2]


def _kernel_window(flat, g2_floor, clip_negative):
    """The flattened window, floor array and uniform floor for the kernels.

    The window as a float64 copy, its positive part with ``clip_negative`` and the
    dark intruder's pixels NaN (:func:`dark_threshold_map`): float64 is exact for
    every input, and the stencil's vectorised loop, given float32, narrows the
    differences of the widened values to float32. The floor map is taken as float32
    (:func:`g2_floor_map`'s dtype).
    """
    a = np.array(flat, np.float64, order="C")
    if clip_negative:
        dark = a < dark_threshold_map(g2_floor)            # a scalar floor broadcasts
        a = np.where(a > 0, a, 0.0)       # NaN -> 0 as well, as max(v, 0) in the stencil
        a[dark] = np.nan
    if np.ndim(g2_floor) == 0:
        fl_arr, fl_scalar = _NO_FLOOR, float(g2_floor)
        if fl_scalar < 0:
            raise ValueError(f"g2_floor must be >= 0, got {fl_scalar}")
    else:
        fl_arr, fl_scalar = _read_only(g2_floor, np.float32), -1.0
        if fl_arr.shape != flat.shape:
            raise ValueError(f"g2_floor window {fl_arr.shape} must match flat {flat.shape}")
    return a, fl_arr, fl_scalar


_NO_FLOOR = _read_only(np.zeros((1, 1), np.float32))
_NO_NORMALS = np.zeros((0, 2))


@dataclass(frozen=True)
class NoiseModel:
    """Poisson-Gaussian camera noise: variance ``read_var + gain * counts`` [counts^2].

    Attributes
    ----------
    read_var : float
        Variance at zero counts (read noise and the black level's share) [counts^2].
    gain : float
        Variance per count (1 / electrons per count) [counts].
    """

    read_var: float
    gain: float

    def variance(self, counts) -> np.ndarray:
        """Noise variance of one frame at the given counts (>= 0)."""
        return np.maximum(self.read_var + self.gain * np.asarray(counts, float), 0.0)


#: Widest span of integer frame differences whose per-bin medians are counted
#: (:func:`_integer_bin_mads`); wider spans take ``np.median``.
MAX_COUNTED_SPAN = 1 << 16


@njit(cache=True, nogil=True)
def _bin_histograms(dv, idx, lo, med2, hist):  # pragma: no cover - compiled
    """Per level bin, the histogram of ``dv - lo`` (``med2`` empty) or of ``|2 dv -
    med2[bin]|`` into ``hist`` (n_bins, span)."""
    for i in range(dv.shape[0]):
        for j in range(dv.shape[1]):
            b = idx[j]
            if med2.shape[0] == 0:
                hist[b, dv[i, j] - lo] += 1
            else:
                hist[b, abs(2 * dv[i, j] - med2[b])] += 1


def _hist_medians(hist: np.ndarray) -> np.ndarray:
    """Median of each row's counted integers (0, 1, ... span - 1), as ``np.median``
    gives it (an even count: the mean of the two middle values); NaN for none."""
    cum = np.cumsum(hist, axis=1)
    n = cum[:, -1]
    out = np.full(hist.shape[0], np.nan)
    for b in np.flatnonzero(n > 0):
        lo = int(np.searchsorted(cum[b], (n[b] - 1) // 2, side="right"))
        hi = int(np.searchsorted(cum[b], n[b] // 2, side="right"))
        out[b] = 0.5 * (lo + hi)
    return out


def _integer_bin_mads(dv: np.ndarray, idx: np.ndarray, n_bins: int) -> np.ndarray | None:
    """Median absolute deviation of each level bin's integer differences.

    The same numbers as ``np.median(np.abs(d - np.median(d)))`` per bin, from two
    histograms instead of two partial sorts per bin (written out: numpy has no
    grouped median). Medians of integers are integers or half-integers, so
    ``2 |d - m|`` is an integer and the second median is counted exactly too.
    None when the differences span more than :data:`MAX_COUNTED_SPAN`.
    """
    if dv.size == 0 or n_bins < 1:
        return np.full(max(n_bins, 0), np.nan)
    if idx.min() < 0 or idx.max() >= n_bins:     # the compiled loop does not check
        raise ValueError("level bin index out of range")
    lo, hi = int(dv.min()), int(dv.max())
    span = hi - lo + 1
    if 2 * span > MAX_COUNTED_SPAN:
        return None
    idx = np.ascontiguousarray(idx, np.int64)
    hist = np.zeros((n_bins, span), np.int64)
    _bin_histograms(dv, idx, lo, np.zeros(0, np.int64), hist)
    med = _hist_medians(hist) + lo
    med2 = np.rint(2.0 * np.nan_to_num(med)).astype(np.int64)   # exact: 2 m is an integer
    hist2 = np.zeros((n_bins, 2 * span), np.int64)
    _bin_histograms(dv, idx, lo, med2, hist2)
    return _hist_medians(hist2) / 2.0


def fit_noise_model(frames, mask=None) -> NoiseModel:
    """Fit the noise variance against the counts from frames of a still scene.

    Consecutive frames are differenced (the scene cancels, the noise variance
    doubles); the pixels are binned by their mean level and a robust variance of
    each bin (median absolute deviation) is fitted by a line.

    Parameters
    ----------
    frames : array_like, shape (n >= 2, H, W)
    mask : ndarray of bool, shape (H, W), optional
        Pixels to use (default all).

    Returns
    -------
    NoiseModel
    """
    raw = np.asarray(frames)
    a = raw.astype(np.float64)
    if a.ndim != 3 or len(a) < 2:
        raise ValueError("fit_noise_model needs at least two frames")
    level = a.mean(axis=0)
    sel = np.ones(level.shape, bool) if mask is None else np.asarray(mask, bool)
    lv = level[sel]
    edges = np.unique(np.quantile(lv, np.linspace(0, 1, NOISE_FIT_BINS + 1)))
    idx = np.clip(np.searchsorted(edges, lv, side="right") - 1, 0, len(edges) - 2)
    n_bins = len(edges) - 1
    if raw.dtype.kind in "iu" and raw.dtype.itemsize <= 4 and n_bins > 0:
        dv = np.ascontiguousarray(np.diff(raw.astype(np.int64), axis=0)[:, sel])
        mads = _integer_bin_mads(dv, idx, n_bins)
    else:
        dv = (a[1:] - a[:-1])[:, sel]
        mads = None
    counts = (np.bincount(idx, minlength=n_bins) * dv.shape[0] if n_bins > 0
              else np.zeros(0, np.int64))
    xs, ys, ws = [], [], []
    for b in range(n_bins):
        if counts[b] < 50:
            continue
        if mads is None:
            d = dv[:, idx == b].ravel()
            mad = np.median(np.abs(d - np.median(d)))
        else:
            mad = mads[b]
        xs.append(float(lv[idx == b].mean()))
        ys.append(float((1.4826 * mad) ** 2 / 2.0))
        ws.append(int(counts[b]))
    x, y, w = np.array(xs), np.array(ys), np.array(ws, float)
    # a bin whose median absolute difference is 0 has its noise below the counts' step
    # (nearly noise-free frames): its relative weight 1/y^2 would be infinite, so it is
    # left out of the fit (with fewer than two bins left, the plain variance is used)
    keep = y > 0
    x, y, w = x[keep], y[keep], w[keep]
    if len(x) < 2:
        # the noise is below the counts' step nearly everywhere: the variance of the
        # small differences only (a moving intruder in the frames differs by far more,
        # and the plain variance took it for noise: 207 counts^2 on noise-free frames)
        d = dv.astype(np.float64).ravel()
        small = d[np.abs(d) <= NOISE_FALLBACK_MAX_DIFF]
        return NoiseModel(float(np.mean(small ** 2) / 2.0) if small.size else 0.0, 0.0)
    if np.ptp(x) <= 1e-12 * max(abs(x).max(), 1.0):
        return NoiseModel(float(np.average(y, weights=w)), 0.0)
    # weighted least squares in relative terms (each bin's variance has ~sqrt(2/n) error)
    wt = w / y ** 2
    A = np.stack([np.ones_like(x), x], axis=1)
    coef = np.linalg.lstsq(A * np.sqrt(wt)[:, None], y * np.sqrt(wt), rcond=None)[0]
    return NoiseModel(float(coef[0]), float(max(coef[1], 0.0)))


def g2_floor_map(static, illumination, noise: NoiseModel, *, static_variance_factor=0.0,
                 clip_negative: bool = CLIP_NEGATIVE) -> np.ndarray:
    """Mean G^2 per pixel of the noise on flattened frames, as a map.

    Parameters
    ----------
    static : ndarray (H, W)
        Unloaded scene [counts] (sets the shot noise).
    illumination : ndarray (H, W)
        The flattening's divisor [counts].
    noise : NoiseModel
    static_variance_factor : float
        Variance of the subtracted static scene relative to one frame's
        (``1/n`` for a mean of n frames, ``MEDIAN_VARIANCE_FACTOR / n`` for a median).
    clip_negative : bool
        The floor of G^2 of ``max(flat, 0)`` (see Notes).

    Returns
    -------
    ndarray of float32, shape (H, W)

    Notes
    -----
    For ``clip_negative`` each squared difference ``(max(n1, 0) - max(n2, 0))^2`` of
    independent centred Gaussians has the mean ``(v1 + v2)/2 - sqrt(v1 v2)/pi``
    instead of ``v1 + v2``.
    """
    var = noise.variance(np.asarray(static, np.float64)) * (1.0 + static_variance_factor)
    var /= np.asarray(illumination, np.float64) ** 2
    pad = np.pad(var, 1, mode="edge")
    h, w = var.shape
    acc = np.zeros((h, w))
    wh, wv, w1, w2 = G2_WEIGHTS
    for (dr, dc), wt in (((0, 1), wh), ((1, 0), wv), ((1, 1), w1), ((1, -1), w2)):
        va = pad[1 + dr:1 + dr + h, 1 + dc:1 + dc + w]
        vb = pad[1 - dr:1 - dr + h, 1 - dc:1 - dc + w]
        if clip_negative:
            # E[(max(a,0) - max(b,0))^2] = (va + vb)/2 - sqrt(va vb)/pi for
            # independent centred Gaussians
            acc += wt * (0.5 * (va + vb) - np.sqrt(va * vb) / math.pi)
        else:
            acc += wt * (va + vb)
    return acc.astype(np.float32)


def g2_noise_floor(flat_frames, *, clip_negative: bool = CLIP_NEGATIVE) -> float:
    """Mean G^2 per pixel of flattened frames that show no load (noise only).

    Parameters
    ----------
    flat_frames : ndarray, shape (n, h, w) or (h, w)
        Flattened windows of unloaded frames (e.g. the bed before impact).
    clip_negative : bool
        As in :func:`region_forces`.

    Returns
    -------
    float
    """
    a = np.asarray(flat_frames, dtype=np.float64)
    if a.ndim == 2:
        a = a[None]
    if clip_negative:
        a = np.maximum(a, 0.0)
    return float(np.mean([g2_image(f).mean() for f in a]))


def vertical_force(F_left, F_right, F_tip, theta, geom) -> np.ndarray:
    """Upward (decelerating) vertical component of the photoelastic forces on the nose.

    ``F_left`` and ``F_right`` push along each half's inward normal, ``F_tip``
    straight up (SPEC.md). A straight side has one normal; a curved half (an
    ellipse) has its normal weighted as the collisional model weights the
    surface, ``cos^2(phi) dl`` (:meth:`photoimpact.geometry.IntruderGeometry.surface`),
    at the current tilt.

    Parameters
    ----------
    F_left, F_right, F_tip : float or array_like
        Forces [N] (NaN for a missing tip counts as 0).
    theta : float or array_like
        Tilt [rad] of each frame.
    geom : IntruderGeometry

    Returns
    -------
    ndarray
        F_z [N], positive upwards.
    """
    from ..geometry import SECTION_LEFT, SECTION_RIGHT

    th = np.atleast_1d(np.asarray(theta, float))
    fl = np.broadcast_to(np.asarray(F_left, float), th.shape)
    fr = np.broadcast_to(np.asarray(F_right, float), th.shape)
    ft = np.broadcast_to(np.nan_to_num(np.asarray(F_tip, float), nan=0.0), th.shape)
    out = np.full(th.shape, np.nan)
    ok = np.isfinite(th)
    if not ok.any():
        return out if np.ndim(theta) else out[0]
    # the up-components on a grid of tilts, interpolated (smooth in theta: the error of
    # a 1 mrad grid is ~1e-7); geom.surface is too slow to call per frame
    lo, hi = float(th[ok].min()), float(th[ok].max())
    grid = np.linspace(lo, hi, max(2, int(math.ceil((hi - lo) / VERTICAL_GRID_RAD)) + 1))
    comps = np.zeros((len(grid), 2))
    for k, t in enumerate(grid):
        surf = geom.surface(float(t), leading_only=False)
        up = surf.normals[:, 1]       # upward component of the inward normal -n (z down)
        w = np.clip(surf.cos_phi, 0.0, None) ** 2 * surf.lengths_m
        for j, code in enumerate((SECTION_LEFT, SECTION_RIGHT)):
            sel = surf.section == code
            ws = w[sel] if w[sel].sum() > 0 else surf.lengths_m[sel]
            comps[k, j] = float((ws * up[sel]).sum() / ws.sum())
    cl = np.interp(th[ok], grid, comps[:, 0])
    cr = np.interp(th[ok], grid, comps[:, 1])
    out[ok] = fl[ok] * cl + fr[ok] * cr + ft[ok]
    return out if np.ndim(theta) else out[0]


@dataclass
class FrameForces:
    """Photoelastic forces of a run of frames (one value per frame, NaN where none).

    Attributes
    ----------
    F_left_N, F_right_N, F_tip_N : ndarray
        Region forces [N] (``F_tip_N`` all NaN for a nose without a tip).
    F_z_N : ndarray
        Upward component of their sum [N], patch by patch (:func:`region_forces`).
    g2_left, g2_right, g2_tip : ndarray
        Raw summed G^2 of the regions.
    out_of_range : ndarray of bool
        Some patch above the calibrated range in that frame.
    coverage : ndarray
        Smallest coverage of the force regions (< 1: partly out of the frame).
    """

    F_left_N: np.ndarray
    F_right_N: np.ndarray
    F_tip_N: np.ndarray
    F_z_N: np.ndarray
    g2_left: np.ndarray
    g2_right: np.ndarray
    g2_tip: np.ndarray
    out_of_range: np.ndarray
    coverage: np.ndarray


def frame_forces(frames, u_px, r_px, theta_rad, *, geom, m_per_px: float,
                 grain_diameter_m: float, background, calibration, g2_floor=None,
                 margin_px: float | None = None, method: str = "peaks",
                 dead_zone_sigmas: float = DEFAULT_DEAD_ZONE_SIGMAS,
                 low_end: str = DEFAULT_LOW_END, clip_negative: bool = CLIP_NEGATIVE,
                 surface_row: float | None = None) -> FrameForces:
    """Regions, flattening and forces for a run of frames (e.g. one chunk).

    For each frame the regions are placed from its pose, only their window is
    flattened, and they are measured as :func:`region_forces` does, in one compiled
    pass over the chunk (:func:`measure_chunk`).

    Parameters
    ----------
    frames : sequence of ndarray (H, W)
        The frames (any dtype), e.g. a chunk from :meth:`FrameStack.chunks`.
    u_px, r_px, theta_rad : array_like
        Pose of each frame (NaN: no forces).
    geom : IntruderGeometry
    m_per_px, grain_diameter_m : float
    background : photoimpact.stages.flatten.Background
    calibration : G2ToForce or Photoelastic
    g2_floor : ndarray (H, W) or float, optional
        Noise floor map (:func:`g2_floor_map`); default 0.
    margin_px : float, optional
        Gap between outline and force band; default
        :func:`photoimpact.regions.default_force_margin_px` of the intruder's appearance.
    method, dead_zone_sigmas, low_end, clip_negative
        See :func:`region_forces`.
    surface_row : float, optional
        Bed surface row: region pixels above the bed are left out.

    Returns
    -------
    FrameForces
    """
    m = measure_chunk(np.asarray(frames), u_px, r_px, theta_rad, geom=geom, m_per_px=m_per_px,
                      grain_diameter_m=grain_diameter_m, background=background,
                      calibration=calibration, g2_floor=g2_floor, surface_row=surface_row,
                      margin_px=margin_px, method=method, dead_zone_sigmas=dead_zone_sigmas,
                      low_end=low_end, clip_negative=clip_negative)
    return FrameForces(m["F_left_N"], m["F_right_N"], m["F_tip_N"], m["F_z_N"], m["g2_left"],
                       m["g2_right"], m["g2_tip"], m["out_of_range"], m["coverage"])


# --------------------------------------------------------------------------- fused chunk

@njit(cache=True, nogil=True)
def _world_normals(body, cos_t, sin_t):
    out = np.empty_like(body)
    for k in range(body.shape[0]):
        out[k, 0] = body[k, 0] * cos_t + body[k, 1] * sin_t
        out[k, 1] = -body[k, 0] * sin_t + body[k, 1] * cos_t
    return out


@njit(cache=True, nogil=True)
def _flatten_reach(frames, k, static, inv, spans, r0, c0, hh, apex_arc, clip_neg,
                   floor_scalar, dark, fo_r, fo_c, dark_scalar, win):
    """Flatten into ``win`` the pixels of frame ``k`` that the G^2 stencil of ``spans`` reads.

    ``win`` is the window of the frame whose top-left pixel is ``(r0, c0)``, ``hh``
    rows high. Each row gets the columns that the spans of its own and its two
    neighbouring rows reach (their pixels and a one-pixel halo), as one run per half
    of the band (spans before and after ``apex_arc``, the two arms of a pointed
    nose); the rest of the window is left as it is. The values are those the whole
    window would get (:func:`photoimpact.stages.flatten._flatten_c`, then float64):
    ``(frame - static) * inv`` in float32, its positive part with ``clip_neg``, NaN
    below the dark threshold (the map ``dark``, aligned with the floor's at
    ``(fo_r, fo_c)``, when ``floor_scalar`` < 0, else ``dark_scalar``).

    The pixels are indexed with unsigned integers rather than sliced: a slice costs
    ~13 ns in compiled code, there are thousands a frame, and a signed index is
    checked for wrap-around, which keeps the loop from being vectorised.
    """
    lo = np.full((2, hh), np.iinfo(np.int64).max, np.int64)
    hi = np.full((2, hh), -1, np.int64)
    for q in range(spans.shape[0]):
        i = int(spans[q, 0]) - r0
        a = int(spans[q, 1]) - c0 - 1
        b = int(spans[q, 2]) - c0 + 1
        g = 0 if spans[q, 5] < apex_arc else 1
        for d in range(i - 1, i + 2):
            lo[g, d] = min(lo[g, d], a)
            hi[g, d] = max(hi[g, d], b)
    uc0 = np.uint64(c0)
    for i in range(hh):
        ur = np.uint64(r0 + i)
        ui = np.uint64(i)
        ud = np.uint64(r0 + i - fo_r)
        for g in range(2):
            if hi[g, i] < lo[g, i]:
                continue
            ja = np.uint64(lo[g, i])
            jb = np.uint64(hi[g, i] + 1)
            if clip_neg and floor_scalar < 0:
                for j in range(ja, jb):
                    c = uc0 + j
                    v = (np.float32(frames[k, ur, c]) - static[ur, c]) * inv[ur, c]
                    win[ui, j] = v if v > 0 else (
                        np.nan if v < dark[ud, c - np.uint64(fo_c)] else 0.0)
            elif clip_neg:
                for j in range(ja, jb):
                    c = uc0 + j
                    v = (np.float32(frames[k, ur, c]) - static[ur, c]) * inv[ur, c]
                    win[ui, j] = v if v > 0 else (np.nan if v < dark_scalar else 0.0)
            else:
                for j in range(ja, jb):
                    c = uc0 + j
                    win[ui, j] = (np.float32(frames[k, ur, c]) - static[ur, c]) * inv[ur, c]


@njit(cache=True, nogil=True)
def _chunk_kernel(frames, static, inv, floor, fo_r, fo_c, floor_scalar, u, r, th, nbn,
                  apex_arc, left_first, tip_half, npts, nn, na, has_tip, margin, band, clip,
                  clip_neg, dark, dark_scalar, var_per_floor2, method, patch_len, smooth_len,
                  min_sep, peak_len,
                  peak_sigmas, dead_zone, knots, coeffs, top_slope, linear, g2_high, out):
    """Regions, flattening and forces of a chunk of frames.

    Each frame's nose band (:mod:`photoimpact.regions`' ``nose``) is scan-converted
    from its pose, its box (plus the stencil's one-pixel halo) is flattened with
    :mod:`photoimpact.stages.flatten`'s kernel, and it is measured by
    :func:`_nose_force`. ``floor`` is the floor map, its top-left pixel frame pixel
    ``(fo_r, fo_c)``. ``out[k]``: F_left, F_right, F_tip, F_z, G2 left, right, tip,
    out-of-range sections (bits 1 left, 2 right, 4 tip), smallest coverage (NaN
    where not measured).
    """
    n = u.shape[0]
    for k in range(n):
        for q in range(out.shape[1]):
            out[k, q] = np.nan
        if not (math.isfinite(u[k]) and math.isfinite(r[k]) and math.isfinite(th[k])):
            continue
        c, s = math.cos(th[k]), math.sin(th[k])
        # the force regions: one band along the whole nose, split into left, right and
        # tip patch by patch
        sb, fb_, bb, npb = _strip_spans(npts, nn, na, c, s, u[k], r[k], margin,
                                        margin + band, 0.0, 0.0, 0.0, 0, clip[0], clip[1],
                                        clip[2], clip[3])
        if npb > 0:
            r0, c0 = bb[0] - 1, bb[2] - 1
            hh, ww = bb[1] - bb[0] + 2, bb[3] - bb[2] + 2
            # only the pixels the stencil reads: the band's box is ~9x its pixels along
            # a pointed nose
            win = np.empty((hh, ww))
            _flatten_reach(frames, k, static, inv, sb, r0, c0, hh, apex_arc, clip_neg,
                           floor_scalar, dark, fo_r, fo_c, dark_scalar, win)
            res3 = np.zeros((3, 6))
            _nose_force(win, r0, c0, sb, nbn.shape[0] + 1, floor, fo_r, fo_c, floor_scalar,
                        var_per_floor2, method, patch_len, smooth_len, min_sep, peak_len,
                        peak_sigmas, dead_zone, knots, coeffs, top_slope, linear, g2_high,
                        _world_normals(nbn, c, s), apex_arc, left_first, tip_half, res3)
            fz = 0.0
            oor = 0.0
            for reg in range(3):
                if reg == 2 and not has_tip:
                    continue
                out[k, reg] = res3[reg, 0]
                out[k, 4 + reg] = res3[reg, 2]
                fz += res3[reg, 1]
                if res3[reg, 4] > 0:
                    oor += 2.0 ** reg
            out[k, 3] = fz
            out[k, 7] = oor
            out[k, 8] = npb / fb_ if fb_ > 0 else 1.0
        elif fb_ > 0:
            out[k, 8] = 0.0


def measure_chunk(frames, u_px, r_px, theta_rad, *, geom, m_per_px: float,
                  grain_diameter_m: float, background, calibration=None, g2_floor=None,
                  bright_threshold: float | None = None, surface_row: float | None = None,
                  margin_px: float | None = None, method: str = "peaks",
                  dead_zone_sigmas: float = DEFAULT_DEAD_ZONE_SIGMAS,
                  low_end: str = DEFAULT_LOW_END, clip_negative: bool = CLIP_NEGATIVE,
                  min_edge_px: float | None = None) -> dict:
    """Forces and bright-pixel counts of a chunk of frames in compiled passes.

    The same measurement as :func:`frame_forces` (regions placed from each pose,
    the force window flattened, :func:`region_forces`) and as the cluster zones'
    bright-pixel counts (:func:`photoimpact.stages.clusters.count_zones`, called
    when ``bright_threshold`` is given), without per-frame Python.

    Parameters
    ----------
    frames : ndarray, shape (n, H, W)
        A chunk of frames (any dtype the flattening accepts).
    u_px, r_px, theta_rad : array_like (n,)
        Pose of each frame (NaN: nothing measured).
    geom, m_per_px, grain_diameter_m
        Intruder and scale.
    background : photoimpact.stages.flatten.Background
    calibration : G2ToForce or Photoelastic, optional
        Needed for the forces; without it only the bright pixels are counted.
    g2_floor : ndarray (H, W) or float, optional
        Noise floor map (:func:`g2_floor_map`).
    bright_threshold : float, optional
        Counts the zones' bright pixels when given (``photoelastic.bright_threshold``).
    surface_row : float, optional
        Regions keep to the bed.
    margin_px, method, dead_zone_sigmas, low_end, clip_negative
        As in :func:`frame_forces` (``margin_px`` None: the force band's default,
        :func:`photoimpact.regions.default_force_margin_px`, and the cluster zones'
        own, :func:`photoimpact.regions.default_margin_px`; a number sets both).
    min_edge_px : float, optional
        As in :func:`photoimpact.stages.clusters.count_zones`.

    Returns
    -------
    dict of ndarray
        ``F_left_N, F_right_N, F_tip_N, F_z_N, g2_left, g2_right, g2_tip``, ``out_of_range``
        (bool: a grain patch above the calibrated range), ``out_of_range_sections``
        (int: bit 1 left, 2 right, 4 tip), ``coverage``, ``n_bright_cluster``,
        ``n_bright_edge`` (NaN where not measured).
    """
    # one array type whether the chunk is a read-only memory map or a writable array
    frames = _read_only(frames)
    if frames.ndim != 3:
        raise ValueError(f"frames must be (n, H, W), got {frames.shape}")
    n = frames.shape[0]
    zone_margin_px = margin_px           # None: the zones' own default
    res = {key: np.full(n, np.nan) for key in CHUNK_KEYS}
    if calibration is not None:
        forces = ChunkForces(frames.shape[1:], geom=geom, m_per_px=m_per_px,
                             grain_diameter_m=grain_diameter_m, background=background,
                             calibration=calibration, g2_floor=g2_floor,
                             surface_row=surface_row, margin_px=margin_px, method=method,
                             dead_zone_sigmas=dead_zone_sigmas, low_end=low_end,
                             clip_negative=clip_negative)
        out = forces(frames, u_px, r_px, theta_rad)
        res = {key: out[:, j].copy() for j, key in enumerate(CHUNK_KEYS)}
    res["out_of_range_sections"] = np.nan_to_num(res["out_of_range"]).astype(np.int64)
    res["out_of_range"] = res["out_of_range_sections"] > 0
    res["n_bright_cluster"] = np.full(n, np.nan)
    res["n_bright_edge"] = np.full(n, np.nan)
    if bright_threshold is not None:
        from .clusters import count_zones      # clusters imports this module
        res["n_bright_cluster"], res["n_bright_edge"] = count_zones(
            frames, u_px, r_px, theta_rad, geom=geom, m_per_px=m_per_px,
            grain_diameter_m=grain_diameter_m, background=background,
            bright_threshold=bright_threshold, surface_row=surface_row,
            margin_px=zone_margin_px, min_edge_px=min_edge_px)
    return res


#: The columns of :class:`ChunkForces`' output, in order (``out_of_range``: the sections
#: with a patch above the calibrated range, bits 1 left, 2 right, 4 tip; NaN where not
#: measured).
CHUNK_KEYS = ("F_left_N", "F_right_N", "F_tip_N", "F_z_N", "g2_left", "g2_right", "g2_tip",
              "out_of_range", "coverage")


class ChunkForces:
    """:func:`measure_chunk`'s compiled force pass, its inputs fixed for a run prepared once.

    Everything but the frames and their poses (the force band's template, the curve's
    knots, the floor and dark maps, the clip box) is made ready at construction, so
    that a chunk costs the compiled pass and a few argument conversions: the driver
    measures a run in chunks of 16 frames, and preparing the same inputs for each chunk
    cost ~60 us of Python more a chunk, with :func:`photoimpact.stages.clusters.ZoneCounts`
    (median of 12 interleaved passes over 40 chunks of a bench stack).

    Parameters
    ----------
    shape : tuple (H, W)
        Frame shape [px].
    geom, m_per_px, grain_diameter_m, background, calibration, g2_floor, surface_row,
    margin_px, method, dead_zone_sigmas, low_end, clip_negative
        As in :func:`measure_chunk` (``calibration`` required).

    Calling it with ``(frames (n, H, W), u_px, r_px, theta_rad)`` returns an ``(n, 9)``
    array, the columns :data:`CHUNK_KEYS`.
    """

    def __init__(self, shape, *, geom, m_per_px: float, grain_diameter_m: float, background,
                 calibration, g2_floor=None, surface_row: float | None = None,
                 margin_px: float | None = None, method: str = "peaks",
                 dead_zone_sigmas: float = DEFAULT_DEAD_ZONE_SIGMAS,
                 low_end: str = DEFAULT_LOW_END, clip_negative: bool = CLIP_NEGATIVE):
        from ..regions import default_force_margin_px, region_template

        h, w = (int(v) for v in shape)
        if margin_px is None:
            margin_px = default_force_margin_px(geom.intruder.appearance)
        tpl = region_template(geom, m_per_px, grain_diameter_m, margin_px)
        conv = calibration if isinstance(calibration, G2ToForce) else G2ToForce(calibration)
        if method not in PATCH_METHODS:
            raise ValueError(f"method must be one of {PATCH_METHODS}, got {method!r}")
        code = PATCH_METHODS.index(method) if conv.has_curve else 2
        plen = float(conv.patch_px) if conv.patch_px else 1.0
        if g2_floor is None or np.ndim(g2_floor) == 0:
            fl_arr = _NO_FLOOR
            fl_scalar = 0.0 if g2_floor is None else float(g2_floor)
            dk_arr = _NO_FLOOR
            dk_scalar = float(dark_threshold_map(fl_scalar, clip_negative))
        else:
            fl_arr = _read_only(g2_floor, np.float32)
            fl_scalar = -1.0
            dk_arr = _dark_map_of(fl_arr, clip_negative)
            dk_scalar = -math.inf
        top = 1 if surface_row is None else max(1, int(math.ceil(float(surface_row) + 0.5)))
        clip = np.array([top, h - 2, 1, w - 2], np.int64)
        nose = tpl.band                  # the force band's strip (its own joins)
        self.has_tip = bool(tpl.has_tip)
        self._head = (np.ascontiguousarray(background.static, np.float32),
                      np.ascontiguousarray(background.inv_illumination, np.float32), fl_arr,
                      0, 0, float(fl_scalar))
        self._tail = (
            _f64(nose.bin_normals),
            float(tpl.nose_split[0]), float(tpl.nose_split[1]), float(tpl.nose_split[2]),
            _f64(nose.pts), _f64(nose.normals), _f64(nose.arc), self.has_tip,
            float(tpl.margin_px), float(tpl.band_px), clip, bool(clip_negative),
            dk_arr, float(dk_scalar),
            float(G2_SUM_VAR_PER_FLOOR2_CLIPPED if clip_negative else G2_SUM_VAR_PER_FLOOR2),
            int(code), plen, float(PATCH_SMOOTH_FRACTION * plen),
            float(PATCH_MIN_PEAK_SEPARATION * plen), float(PATCH_PEAK_LENGTH * plen),
            float(PATCH_PEAK_SIGMAS), _dead_zone_code(dead_zone_sigmas, low_end),
            _f64(conv.knots),
            _f64(conv.coeffs), float(conv._top_slope), float(conv.newton_per_g2 or 0.0),
            float(conv.g2_high))

    def __call__(self, frames, u_px, r_px, theta_rad) -> np.ndarray:
        frames = _read_only(frames)
        if frames.ndim != 3:
            raise ValueError(f"frames must be (n, H, W), got {frames.shape}")
        out = np.empty((frames.shape[0], len(CHUNK_KEYS)))
        _chunk_kernel(frames, *self._head, _f64(u_px), _f64(r_px), _f64(theta_rad),
                      *self._tail, out)
        return out
