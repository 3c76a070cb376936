"""Background flattening: remove the static scene and the uneven illumination.

The paper takes G^2 "after removing background-light inhomogeneities"
(Clark, Petersen & Behringer, Sec. IV). This stage makes brightness, and
therefore G^2 and the bright-pixel threshold, mean the same everywhere in the
frame::

    flattened = (frame - static) / illumination

Method
------
1. **Static scene.** ``static`` is the per-pixel median of frames recorded
   before impact. The bed is unloaded and at rest then, so below the surface
   the median is the unloaded bed with its grain texture, with the noise
   reduced by about sqrt(2 n / pi) for n frames. *Assumption: the stack starts
   with at least* ``MIN_PRE_IMPACT_FRAMES`` *frames before impact* (the paper's
   recordings and the synthetic ones start a few milliseconds before it; for
   calibration frames pass the unloaded ones). Above the bed the median
   removes the falling intruder only where it covers a pixel in fewer than half
   of those frames (at 40 kHz the intruder moves a fraction of a pixel per
   frame, so above the bed ``static`` usually still shows it; the force and
   cluster stages only use the bed). With fewer pre-impact frames, and the
   whole stack given, the static scene is the per-pixel ``FALLBACK_QUANTILE``
   quantile of frames spread through the whole stack (the upper quantile for a
   dark intruder, the lower one for a bright one): it removes the intruder
   wherever it covers a pixel in fewer than a quarter of the frames, but bright
   chains and grains moved by the impact bias it, so ``Background.method`` and a
   warning say so.
2. **Illumination.** The camera sees ``black + L(x) * t(x)``: a black level,
   the smooth illumination ``L`` and the scene's own transmission ``t``. Every
   material seen under the light gives a level ``black + coef * L`` with its own
   ``coef``; the fit uses four, measured on blocks of ``static``:

   - the unloaded *grains* (bed blocks of ``2 * smooth_px``: mean of the
     brighter half of the pixels, which does not depend on how much of the block
     the gaps fill),
   - the dark *gaps* between grains (same blocks: minimum after a 3 x 3 median,
     i.e. the interstices; used when clearly darker than the grains),
   - the *lit background* above the bed (blocks of ``smooth_px``: mean),
   - the *intruder* hanging above the bed in the pre-impact frames (uniform
     blocks above the bed that are not lit background).

   ``log(level - black) = log coef_material + P(u, r)`` with ``P`` a 2-D
   polynomial of degree ``degree`` shared by all materials is a linear least
   squares problem for a given black level; the black level is the minimum of
   its profile likelihood (bounded scalar search). Two materials of different
   brightness under an uneven light identify it (the dark intruder and the gaps
   most strongly: a wrong black level bends their levels against the lit
   background's); with one material, or when the profile's curvature gives a
   standard error above ``BLACK_LEVEL_MAX_SE_FRACTION`` of the grain level, it
   is taken as given (default 0, with a warning). The fit
   is robust: outliers are first sought against a plane, with concentration
   steps on the better half of each material's blocks (least trimmed squares,
   which a third of outlying blocks cannot mislead), then blocks beyond
   ``OUTLIER_Z`` robust deviations are rejected at each degree up to
   ``degree``. Blocks within ``smooth_px`` of the surface row are left out
   (grains stick out of the surface). ``illumination = (coef_grains -
   coef_gaps) * L``: the contrast between an unloaded grain and the gaps beside
   it, in counts, a smooth positive field over the whole frame (held within the
   range it takes on the fitted blocks where no block constrains it). This unit
   does not depend on the black level, so that a calibration stack and an
   impact stack of one set-up share it even when their black levels are found
   with different errors (in a bed without visible gaps the unit is the grain
   level above black). On the synthetic world's stacks (light varying by
   +-25 %) it follows the true light to 1-2 % r.m.s. and finds the black level
   to a few counts with a dark intruder in view (to ~20 counts of 100 without
   one, from grains, gaps and lit background alone); only the last pixels of the
   frame's corners, where the polynomial extrapolates, may be off by 5-10 %.
3. **Flattening.** ``flattened = (frame - static) / illumination`` in float32
   for any input dtype (no integer arithmetic, so no overflow). Unloaded grains
   give 0 plus noise; a grain lit by its load gives its brightening in units of
   the local grain-gap contrast, the same number under the dim and the bright
   part of the light. Only the window asked for is computed.
4. **Bright pixels.** A pixel is *bright* when it exceeds its unloaded value by
   more than ``threshold`` times the local background brightness, i.e. when
   ``flattened > threshold`` (the paper's "10 % greater than the background
   intensity", Sec. II A), the background brightness being measured by the
   illumination field (the local grain-gap contrast) rather than by the pixel's
   own static value, which in the dark gaps between grains is close to the black
   level, where 10 % of it is within the noise.
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from numba import njit

__all__ = ["Background", "estimate_background", "flatten", "bright_mask",
           "MIN_PRE_IMPACT_FRAMES", "FALLBACK_QUANTILE"]

#: Fewest pre-impact frames for the per-pixel median ("a handful"); below this
#: the static scene comes from the whole stack (module docstring, step 1).
MIN_PRE_IMPACT_FRAMES = 5
#: At most this many frames, evenly spaced, enter the per-pixel median or
#: quantile: the noise of the static scene is then < 9 % of one frame's and the
#: cost stays a few hundred milliseconds.
MAX_BACKGROUND_FRAMES = 201
#: Per-pixel quantile over the whole stack when too few pre-impact frames exist
#: (upper quantile for a dark intruder, 1 - this for a bright one).
FALLBACK_QUANTILE = 0.75
#: Side of the lit-background blocks of the illumination fit [px] (bed blocks are
#: ``BED_BLOCK_FACTOR`` times larger): the light is sampled finely where there is
#: no texture, and every block is far smaller than the light's variations.
DEFAULT_BLOCK_PX = 16
#: With the grain size known, lit-background blocks are this many grain diameters
#: on a side (16 px at the paper's 10 px per grain), and at least MIN_BLOCK_PX.
BLOCK_GRAIN_DIAMETERS = 1.6
MIN_BLOCK_PX = 6
#: Bed blocks are this many times ``smooth_px`` on a side: at the paper's ~10 px
#: per grain a block then holds about ten grains, whose levels spread by ~10 %
#: from grain to grain.
BED_BLOCK_FACTOR = 2
#: Largest excursion [log units] of the illumination field beyond the range it
#: takes on the fitted blocks (guards the polynomial where no block constrains it).
ILLUMINATION_CLIP_LOG = 0.1
#: Degree of the 2-D polynomial of log L: a cubic follows vignetting and an
#: off-centre light (cos^4 fall-off) across the frame without following grains.
DEFAULT_ILLUMINATION_DEGREE = 3
#: Blocks whose residual exceeds this many robust standard deviations are rejected.
OUTLIER_Z = 4.0
#: A fitted black level whose standard error exceeds this fraction of the grains'
#: level is not used (0 is assumed, with a warning): an error of 5 % of the grain
#: level bends the flattened brightness by ~2.5 % across a +-25 % light.
BLACK_LEVEL_MAX_SE_FRACTION = 0.05
#: Step of the numerical curvature of the black level's profile likelihood, as a
#: fraction of the grains' level.
BLACK_LEVEL_STEP_FRACTION = 0.01
#: Concentration steps (fits to the better half of the blocks) before outlier rejection.
N_TRIM_STEPS = 4
#: The gaps between grains enter the fit as a second material of the bed when their
#: level is below this fraction of the grains' level.
GAP_CONTRAST_MAX = 0.8
#: A block above the bed is uniform (lit background or intruder, not an edge) when
#: its pixels' relative standard deviation is at most this.
UNIFORM_BLOCK_MAX_CV = 0.03
#: Fewest uniform non-background blocks above the bed that enter the fit as a
#: third material (the intruder).
MIN_OBJECT_BLOCKS = 4
#: Floor of a group's robust relative scatter in the fit (noise-free images).
MIN_RELATIVE_SCATTER = 0.005
#: A row belongs to the textured bed when its relative texture (mean absolute
#: horizontal difference / median level) exceeds this (surface detection only;
#: the scene's ``bed.surface_row`` is used when given).
BED_TEXTURE_MIN = 0.02


@dataclass(frozen=True, eq=False)
class Background:
    """The unloaded scene and the illumination of one recording.

    Attributes
    ----------
    static : ndarray of float32, shape (H, W)
        The unloaded scene [counts]: median of the pre-impact frames.
    illumination : ndarray of float32, shape (H, W)
        Smooth illumination field > 0 [counts]: the contrast between an
        unloaded grain and the gaps at each pixel (module docstring, step 2).
    black_level : float
        Camera black level found by the illumination fit [counts].
    surface_row : float or None
        Bed surface row used to tell bed from lit background.
    method : str
        How ``static`` was obtained (one line, for run.json).
    inv_illumination : ndarray of float32
        ``1 / illumination``, precomputed for :func:`flatten`.
    """

    static: np.ndarray
    illumination: np.ndarray
    black_level: float = 0.0
    surface_row: float | None = None
    method: str = ""
    inv_illumination: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        static = np.ascontiguousarray(self.static, dtype=np.float32)
        illum = np.ascontiguousarray(self.illumination, dtype=np.float32)
        if static.ndim != 2 or illum.shape != static.shape:
            raise ValueError(f"static {static.shape} and illumination {illum.shape} must be "
                             "2-D arrays of the same shape")
        if not np.all(illum > 0) or not np.all(np.isfinite(illum)):
            raise ValueError("illumination must be finite and > 0 everywhere")
        object.__setattr__(self, "static", static)
        object.__setattr__(self, "illumination", illum)
        object.__setattr__(self, "inv_illumination", (1.0 / illum).astype(np.float32))

    @property
    def shape(self) -> tuple[int, int]:
        """Frame shape (H, W)."""
        return self.static.shape


# ---------------------------------------------------------------------------------------------
# static scene


def _evenly_spaced(n: int, k: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, k)).round().astype(np.int64))


def _merge_network(n: int) -> list[tuple[int, int]]:
    """Comparators ``(a, b)``, ``a < b``, of Batcher's odd-even merge sort of ``n`` values.

    The network of the next power of two, without the comparators that reach past
    ``n`` (those positions hold +inf, so such a comparator never moves anything).
    """
    p2 = 1 << max(0, (n - 1).bit_length())
    pairs = []
    p = 1
    while p < p2:
        k = p
        while k >= 1:
            for j in range(k % p, p2 - k, 2 * k):
                for i in range(min(k, p2 - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return [(a, b) for a, b in pairs if b < n]


@functools.lru_cache(maxsize=8)
def _median_network(n: int) -> np.ndarray:
    """The comparators of :func:`_merge_network` that the middle position(s) depend on,
    as an (m, 2) int64 array (157 of 191 for 32 values)."""
    need = {n // 2} if n % 2 else {n // 2 - 1, n // 2}
    keep = []
    for a, b in reversed(_merge_network(n)):
        if a in need or b in need:
            keep.append((a, b))
            need |= {a, b}
    out = np.array(keep[::-1], np.int64).reshape(-1, 2)
    out.flags.writeable = False
    return out


@njit(cache=True, nogil=True)
def _median_kernel(sub, pairs, out):  # pragma: no cover - compiled
    """Per-pixel median of integer frames ``sub`` (n, H, W) into ``out`` (H, W) float32.

    Row by row, the frames' values go through the comparators ``pairs``, each a
    min/max over the whole row (which the compiler vectorises), and the middle value,
    or the mean of the two middle values in float64, is taken.
    """
    n, h, w = sub.shape
    half = n // 2
    buf = np.empty((n, w), sub.dtype)
    for i in range(h):
        for k in range(n):
            buf[k, :] = sub[k, i, :]
        for q in range(pairs.shape[0]):
            ra = buf[pairs[q, 0]]
            rb = buf[pairs[q, 1]]
            for j in range(w):
                x = ra[j]
                y = rb[j]
                ra[j] = min(x, y)
                rb[j] = max(x, y)
        o = out[i]
        if n % 2:
            for j in range(w):
                o[j] = np.float32(buf[half, j])
        else:
            lo = buf[half - 1]
            hi = buf[half]
            for j in range(w):
                o[j] = np.float32((np.float64(lo[j]) + np.float64(hi[j])) / 2.0)


def _median_frames(sub: np.ndarray) -> np.ndarray:
    """Per-pixel median of frames ``(n, H, W)`` as float32, what ``np.median(sub, axis=0)`` gives.

    Integer frames (no NaN to propagate) go through a sorting network instead
    (:func:`_median_kernel`; written by hand because numpy sorts or partitions each
    pixel's few values on their own, ~36 ms for 32 frames of 584 x 256 uint16, where
    the network's min/max over whole rows takes ~6 ms); the median is the same middle
    value, or the mean of the two middle values in float64.
    """
    if sub.dtype.kind not in "iu" or len(sub) == 0 or sub.ndim != 3:
        return np.median(sub, axis=0).astype(np.float32)
    out = np.empty(sub.shape[1:], np.float32)
    _median_kernel(_read_only(sub), _median_network(len(sub)), out)
    return out


def _static_scene(frames_pre, all_frames, appearance, min_pre_frames, fallback_quantile):
    n_pre = 0 if frames_pre is None else len(frames_pre)
    if n_pre >= min_pre_frames:
        sub = np.asarray(frames_pre[_evenly_spaced(n_pre, MAX_BACKGROUND_FRAMES)])
        return (_median_frames(sub),
                f"per-pixel median of {len(sub)} of {n_pre} pre-impact frames")
    if all_frames is not None and len(all_frames) >= min_pre_frames:
        q = fallback_quantile if appearance == "dark" else 1.0 - fallback_quantile
        n_all = len(all_frames)
        sub = np.asarray(all_frames[_evenly_spaced(n_all, MAX_BACKGROUND_FRAMES)])
        method = (f"fallback: only {n_pre} pre-impact frames (< {min_pre_frames}); per-pixel "
                  f"{q:.2f} quantile of {len(sub)} frames spread over all {n_all}")
        warnings.warn(f"background: {method}; bright chains and moved grains may bias it",
                      stacklevel=3)
        return np.quantile(sub, q, axis=0).astype(np.float32), method
    if n_pre == 0:
        raise ValueError("estimate_background needs at least one frame")
    sub = np.asarray(frames_pre[:])
    method = f"per-pixel median of only {n_pre} pre-impact frames (noisy)"
    warnings.warn(f"background: {method}", stacklevel=3)
    return np.median(sub.reshape((-1,) + sub.shape[-2:]), axis=0).astype(np.float32), method


# ---------------------------------------------------------------------------------------------
# illumination


def detect_surface_row(static: np.ndarray, *, min_run_px: int = DEFAULT_BLOCK_PX) -> float:
    """Top row of the textured bed in a static image.

    Parameters
    ----------
    static : ndarray, shape (H, W)
        Unloaded scene (see :func:`estimate_background`).
    min_run_px : int
        The bed is the first run of at least this many textured rows.

    Returns
    -------
    float
        Row of the bed surface; 0 when every row is textured, H when none is.
    """
    img = np.asarray(static, dtype=np.float32)
    level = np.median(img, axis=1)
    texture = np.mean(np.abs(np.diff(img, axis=1)), axis=1)
    textured = texture > BED_TEXTURE_MIN * np.maximum(level, 1e-12)
    h = img.shape[0]
    run = max(1, min(min_run_px, h))
    # first row r where rows r .. r+run-1 are all textured
    csum = np.concatenate([[0], np.cumsum(textured)])
    full = np.flatnonzero(csum[run:] - csum[:-run] == run)
    return float(full[0]) if len(full) else float(h)


def _poly_terms(x: np.ndarray, y: np.ndarray, degree: int) -> list[np.ndarray]:
    """Monomials x^i y^j, 1 <= i + j <= degree (the constant is a separate scale)."""
    return [x ** i * y ** (d - i) for d in range(1, degree + 1) for i in range(d + 1)]


def _norm_coords(n: int, centres: np.ndarray) -> np.ndarray:
    return 2.0 * centres / max(n - 1, 1) - 1.0


def _block_stats(static: np.ndarray, b: int, row_lo: float, row_hi: float, stat):
    """A statistic of ``b`` x ``b`` blocks tiling rows [row_lo, row_hi) and all columns.

    The blocks reach the edges of the range (neighbours overlap slightly where the
    side is not a multiple of ``b``), so the fit sees the frame's corners.
    Returns (values, row centres, column centres), 1-D over blocks.
    """
    h, w = static.shape
    lo, hi = max(0, int(math.ceil(row_lo))), min(h, int(math.floor(row_hi)))
    if hi - lo < b or w < b:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    r0 = np.linspace(lo, hi - b, int(math.ceil((hi - lo) / b))).round().astype(int)
    c0 = np.linspace(0, w - b, int(math.ceil(w / b))).round().astype(int)
    idx_r = (r0[:, None] + np.arange(b)[None, :]).ravel()
    idx_c = (c0[:, None] + np.arange(b)[None, :]).ravel()
    blocks = static[np.ix_(idx_r, idx_c)].astype(np.float64)
    blocks = blocks.reshape(len(r0), b, len(c0), b).transpose(0, 2, 1, 3)
    blocks = blocks.reshape(len(r0), len(c0), b * b)
    rr, cc = np.meshgrid(r0 + (b - 1) / 2.0, c0 + (b - 1) / 2.0, indexing="ij")
    return stat(blocks).ravel(), rr.ravel(), cc.ravel()


def _brighter_half_mean(blocks: np.ndarray) -> np.ndarray:
    """Mean of the brighter half of each block's pixels: the unloaded grains' level."""
    n = blocks.shape[-1]
    return np.partition(blocks, n // 2, axis=-1)[..., n // 2:].mean(axis=-1)


def _median1d(a: np.ndarray) -> float:
    """``np.median`` of a 1-D float array, the same value at a fifth of the cost.

    numpy's own steps (the partition at the middle and the last position, the mean
    of the one or two middle values, NaN when the last is NaN) without its generic
    axis handling (~25 us a call; the robust fit below takes ~250 medians of a few
    hundred values).
    """
    n = a.shape[0]
    if n == 0 or a.ndim != 1 or a.dtype.kind != "f":
        return np.median(a)
    k = n // 2
    part = np.partition(a, [k - 1, k, -1] if n % 2 == 0 else [k, -1])
    if np.isnan(part[-1]):
        return part.dtype.type(np.nan)
    return part[k] if n % 2 else (part[k - 1] + part[k]) / 2.0


def _fit_illumination(static, surface_row, block_px, degree, black_level):
    """Robust fit of block statistics to ``offset + coef_g * L`` (module docstring).

    Returns (illumination = coef_bed * L on the full grid, offset, note).
    """
    h, w = static.shape
    b = int(max(2, min(block_px, h, w)))
    mean = lambda x: x.mean(axis=-1)                                  # noqa: E731
    # the bed: grain level on blocks of BED_BLOCK_FACTOR * b (a block then holds
    # several grains, whose level spreads from grain to grain)
    bb = min(BED_BLOCK_FACTOR * b, h, w)
    bed_v, bed_r, bed_c = _block_stats(static, bb, surface_row + b, h, _brighter_half_mean)
    # the dark gaps between grains: the block's minimum after a 3 x 3 median (which
    # removes hot and dead pixels but keeps the interstices wider than a pixel)
    import cv2
    smooth = cv2.medianBlur(np.ascontiguousarray(static, np.float32), 3)
    gap_v, _, _ = _block_stats(smooth, bb, surface_row + b, h, lambda x: x.min(axis=-1))
    air_v, air_r, air_c = _block_stats(static, b, 0, surface_row - b, mean)
    air_cv = _block_stats(static, b, 0, surface_row - b,
                          lambda x: x.std(axis=-1) / np.maximum(np.abs(x.mean(axis=-1)),
                                                                1e-12))[0]
    # gaps count as a material of their own only where they are clearly darker
    # than the grains (a bed seen without dark gaps has no such second level)
    gaps = bed_v.size > 0 and np.median(gap_v) < GAP_CONTRAST_MAX * np.median(bed_v)
    if not gaps:
        gap_v = gap_v[:0]
    y_raw = np.concatenate([bed_v, gap_v, air_v])
    if y_raw.size == 0:
        raise ValueError(f"frame of {h}x{w} px too small for the illumination fit")
    n_bed = bed_v.size + gap_v.size
    is_air = np.r_[np.zeros(n_bed, bool), np.ones(air_v.size, bool)]
    uniform = np.r_[np.zeros(n_bed, bool), air_cv <= UNIFORM_BLOCK_MAX_CV]
    rr = np.r_[bed_r, bed_r[:gap_v.size], air_r]
    cc = np.r_[bed_c, bed_c[:gap_v.size], air_c]
    terms = np.stack(_poly_terms(_norm_coords(w, cc), _norm_coords(h, rr), degree), axis=-1)
    n_terms = terms.shape[1]

    names = (["bed"] if bed_v.size else []) + (["gaps"] if gap_v.size else []) \
        + (["lit"] if air_v.size else [])
    gi = np.r_[np.zeros(bed_v.size, int), np.full(gap_v.size, 1),
               np.full(air_v.size, len(names) - 1)]

    def solve(gi, n_g, cols, off, use, scales):
        """Weighted linear least squares of log(value - offset) = log coef_g + poly,
        with the first ``cols`` monomials (by increasing degree)."""
        design = np.concatenate([np.eye(n_g)[gi], terms[:, :cols]], axis=1)
        wt = 1.0 / scales[gi[use]]
        y = np.log(np.maximum(y_raw - off, 1e-12))
        coef, *_ = np.linalg.lstsq(design[use] * wt[:, None], y[use] * wt, rcond=None)
        return coef, y - design @ coef

    def robust_fit(gi, n_g, off, use, scales, degrees):
        """Fit and keep the inliers, for each degree in turn, until the kept set is stable.

        Outliers are found first against a plane, which cannot bend around them; at
        the first degree the first ``N_TRIM_STEPS`` rounds keep the better half of
        each group's blocks (concentration steps of least trimmed squares, which a
        third of outliers, e.g. the intruder covering the lit region, cannot
        mislead); later rounds keep blocks within OUTLIER_Z robust deviations.
        """
        coef = None
        for k, d in enumerate(degrees):
            cols = (d + 1) * (d + 2) // 2 - 1
            n_half = N_TRIM_STEPS if k == 0 and len(degrees) > 1 else 0
            for it in range(n_half + 10):
                coef, resid = solve(gi, n_g, cols, off, use, scales)
                new_use = np.zeros_like(use)
                for g in range(n_g):
                    in_g = gi == g
                    r_g = resid[in_g & use]
                    if r_g.size > 2:
                        scales[g] = max(1.4826 * float(_median1d(np.abs(r_g - _median1d(r_g)))),
                                        MIN_RELATIVE_SCATTER)
                    a_g = np.abs(resid)
                    limit = _median1d(a_g[in_g]) if it < n_half else OUTLIER_Z * scales[g]
                    new_use |= in_g & (a_g <= limit)
                if new_use.sum() < n_g + cols + 2 or (it >= n_half
                                                      and np.array_equal(new_use, use)):
                    break
                use = new_use
        full = np.zeros(n_g + n_terms)
        full[:coef.size] = coef
        return full, use, scales

    def cost(off, gi, n_g, use, scales):
        """Profile likelihood of the black level.

        The scatter of a block statistic is additive in counts at unit illumination
        (it does not shrink when the black level grows), so each group's scatter
        is measured as ``coef_g * rms(log residual)``; a cost in relative units
        alone would favour the smallest black level.
        """
        coef, resid = solve(gi, n_g, n_terms, off, use, scales)
        total = 0.0
        for g in range(n_g):
            r_g = resid[use & (gi == g)]
            total += r_g.size * (coef[g] + 0.5 * math.log(float(np.mean(r_g ** 2)) + 1e-24))
        return total

    off = 0.0 if black_level is None else float(black_level)
    if off >= y_raw.min():
        raise ValueError(f"black level {off:g} is not below the darkest block "
                         f"level {y_raw.min():g}")
    ladder = list(range(1, degree + 1))
    n_g = len(names)
    if y_raw.size < n_g + n_terms + 2:
        raise ValueError(f"frame too small for the illumination fit: {y_raw.size} blocks for "
                         f"{n_g + n_terms + 1} parameters (lower smooth_px or degree)")
    coef, use, scales = robust_fit(gi, n_g, off, np.ones(y_raw.size, bool),
                                   np.full(n_g, 0.05), ladder)
    # uniform blocks above the bed that are not lit background (the intruder, dark
    # or bright, hanging above the bed) are a third material under the same light
    obj = is_air & uniform & ~use
    if "lit" in names and obj.sum() >= MIN_OBJECT_BLOCKS:
        names.append("intruder")
        n_g += 1
        gi = np.where(obj, n_g - 1, gi)
        coef, use, scales = robust_fit(gi, n_g, off, np.ones(y_raw.size, bool),
                                       np.full(n_g, 0.05), ladder)
        if (use & (gi == n_g - 1)).sum() < MIN_OBJECT_BLOCKS // 2:
            names.pop()
            n_g -= 1
            gi = np.where(obj, names.index("lit"), gi)
            coef, use, scales = robust_fit(gi, n_g, off, np.ones(y_raw.size, bool),
                                           np.full(n_g, 0.05), ladder)
    # two materials seen under one smoothly varying light identify the black level;
    # with one material only it stays as given
    fit_offset = black_level is None and n_g >= 2
    black_se = None
    if fit_offset:
        from scipy.optimize import minimize_scalar
        level = float(np.median(y_raw[use & (gi == 0)]))
        lo = 0.0
        for _ in range(4):
            hi = 0.99 * float(np.min(y_raw[use]))
            new_off = float(minimize_scalar(cost, bounds=(lo, hi),
                                            args=(gi, n_g, use, scales), method="bounded",
                                            options={"xatol": 1e-4 * level}).x)
            coef, use, scales = robust_fit(gi, n_g, new_off, use, scales, [degree])
            done = abs(new_off - off) < 1e-3 * level
            off = new_off
            if done:
                break
        # standard error from the curvature of the profile likelihood; a black level
        # the image does not determine is not used
        step = BLACK_LEVEL_STEP_FRACTION * level
        c = [cost(min(max(off + k * step, lo), hi), gi, n_g, use, scales) for k in (-1, 0, 1)]
        curvature = (c[0] - 2.0 * c[1] + c[2]) / step ** 2
        black_se = 1.0 / math.sqrt(curvature) if curvature > 0 else math.inf
        if not black_se <= BLACK_LEVEL_MAX_SE_FRACTION * level:
            warnings.warn(f"background: the black level is not determined by the image "
                          f"({off:.4g} +- {black_se:.3g} counts); 0 assumed (give "
                          "black_level to set it)", stacklevel=3)
            fit_offset, off = False, 0.0
            coef, use, scales = robust_fit(gi, n_g, off, use, scales, [degree])
    a = coef[n_g:]
    yg = _norm_coords(h, np.arange(h, dtype=np.float64))
    xg = _norm_coords(w, np.arange(w, dtype=np.float64))
    log_l = np.zeros((h, w))
    exps = [(d, i) for d in range(1, degree + 1) for i in range(d + 1)]
    for c, (d, i) in zip(a, exps):
        log_l += c * np.outer(yg ** (d - i), xg ** i)
    # where no block constrains the polynomial (e.g. behind the intruder) it may not
    # run away: the field stays within the range it takes on the fitted blocks
    fitted = terms[use] @ a
    log_l = np.clip(log_l, fitted.min() - ILLUMINATION_CLIP_LOG,
                    fitted.max() + ILLUMINATION_CLIP_LOG)
    # the unit: the contrast between unloaded grains and gaps when both are seen (it
    # does not depend on the black level, so stacks of one set-up share the unit
    # even where the black level is found with different errors), else the grain
    # level above black (group 0: the bed when there is one)
    unit = math.exp(coef[0])
    if "gaps" in names:
        unit -= math.exp(coef[names.index("gaps")])
    illumination = unit * np.exp(log_l)
    how = (f"fitted, +-{black_se:.2g}" if fit_offset
           else "given" if black_level is not None
           else "assumed: not determined by the image" if black_se is not None else "assumed")
    unit_name = "grain-gap contrast" if "gaps" in names else "grain level above black"
    note = (f"illumination: degree-{degree} log-polynomial fitted to {int(use.sum())} blocks "
            f"({'+'.join(names)}), black level {off:.4g} ({how}), unit {unit_name}")
    return illumination.astype(np.float32), off, note


def estimate_background(frames_pre, *, smooth_px: int | None = None,
                        grain_px: float | None = None,
                        degree: int = DEFAULT_ILLUMINATION_DEGREE,
                        surface_row: float | None = None, black_level: float | None = None,
                        all_frames=None, appearance: str = "dark",
                        min_pre_frames: int = MIN_PRE_IMPACT_FRAMES,
                        fallback_quantile: float = FALLBACK_QUANTILE) -> Background:
    """Estimate the static scene and the illumination field of a recording.

    Parameters
    ----------
    frames_pre : array_like, shape (n, H, W)
        Frames before impact, any dtype (a :class:`~photoimpact.frames.FrameStack`
        slice or the stack itself works); at most ``MAX_BACKGROUND_FRAMES``
        evenly spaced ones are used.
    smooth_px : int, optional
        Side of the lit-background blocks of the illumination fit [px]; bed
        blocks are ``BED_BLOCK_FACTOR`` times larger (module docstring).
        Default: ``BLOCK_GRAIN_DIAMETERS * grain_px`` when ``grain_px`` is
        given, else ``DEFAULT_BLOCK_PX``.
    grain_px : float, optional
        Mean grain diameter [px] (``bed.grain_diameter_m / camera.m_per_px``).
    degree : int
        Degree of the polynomial of log illumination.
    surface_row : float, optional
        Bed surface row (``scene.bed.surface_row``); found from the texture
        (:func:`detect_surface_row`) when not given.
    black_level : float, optional
        Camera black level [counts] (e.g. from a dark frame); fitted when not
        given.
    all_frames : array_like, optional
        The whole stack, used only when ``frames_pre`` has fewer than
        ``min_pre_frames`` frames (per-pixel quantile fallback, with a warning).
    appearance : {"dark", "bright"}
        The intruder's contrast; chooses the fallback quantile's side.
    min_pre_frames : int
        Fewest pre-impact frames for the median.
    fallback_quantile : float
        Quantile of the fallback for a dark intruder (``1 - q`` for a bright one).

    Returns
    -------
    Background

    Raises
    ------
    ValueError
        Frames with NaN or infinite values, no frame, or a frame too small for
        the illumination fit.
    """
    if smooth_px is None:
        smooth_px = (max(MIN_BLOCK_PX, int(round(BLOCK_GRAIN_DIAMETERS * grain_px)))
                     if grain_px else DEFAULT_BLOCK_PX)
    if appearance not in ("dark", "bright"):
        raise ValueError(f"appearance must be 'dark' or 'bright', got {appearance!r}")
    if frames_pre is not None and np.ndim(frames_pre) == 2:
        frames_pre = np.asarray(frames_pre)[None]
    static, method = _static_scene(frames_pre, all_frames, appearance, min_pre_frames,
                                   fallback_quantile)
    if not np.all(np.isfinite(static)):
        raise ValueError(f"frames hold NaN or infinite values "
                         f"({int(np.sum(~np.isfinite(static)))} pixels of the static scene)")
    if surface_row is None:
        surface_row = detect_surface_row(static, min_run_px=smooth_px)
    illumination, offset, note = _fit_illumination(static, float(surface_row), smooth_px,
                                                   degree, black_level)
    return Background(static=static, illumination=illumination, black_level=offset,
                      surface_row=float(surface_row), method=f"{method}; {note}")


# ---------------------------------------------------------------------------------------------
# per-frame work
#
# The loops below are compiled with numba: one pass over the window, reading each
# pixel once in its own dtype, where numpy needs a cast, a subtraction and a
# multiplication with float32 temporaries. They take the whole C-contiguous frames
# and background with the window's offsets and work on row slices, which the
# compiler knows to be contiguous and vectorises (about five times faster than a
# loop over a strided window view). ``nogil`` lets a driver run chunks in threads.


@njit(cache=True, nogil=True)
def _flatten_c(frames, fr0, fc0, static, inv, sr0, sc0, out):  # pragma: no cover
    n, h, w = out.shape
    for k in range(n):
        for i in range(h):
            f = frames[k, fr0 + i, fc0:fc0 + w]
            s = static[sr0 + i, sc0:sc0 + w]
            v = inv[sr0 + i, sc0:sc0 + w]
            o = out[k, i]
            for j in range(w):
                o[j] = (np.float32(f[j]) - s[j]) * v[j]


@njit(cache=True, nogil=True)
def _bright_c(frames, fr0, fc0, static, illum, sr0, sc0, thr, out):  # pragma: no cover
    n, h, w = out.shape
    for k in range(n):
        for i in range(h):
            f = frames[k, fr0 + i, fc0:fc0 + w]
            s = static[sr0 + i, sc0:sc0 + w]
            v = illum[sr0 + i, sc0:sc0 + w]
            o = out[k, i]
            for j in range(w):
                o[j] = np.float32(f[j]) > s[j] + thr * v[j]


def _window_bounds(rows, cols, shape):
    if not isinstance(rows, slice) or not isinstance(cols, slice):
        raise TypeError("rows and cols must be slices")
    r0, r1, rs = rows.indices(shape[0])
    c0, c1, cs = cols.indices(shape[1])
    if rs != 1 or cs != 1:
        raise ValueError("window slices must have step 1")
    return r0, max(r0, r1), c0, max(c0, c1)


def _prepare(frames, background: Background, rows, cols, out, out_dtype):
    """Frames as C-contiguous (n, H', W') blocks, the offsets of the window in the
    frames and in the background, and the output array."""
    frames = np.asarray(frames)
    if frames.ndim not in (2, 3):
        raise ValueError(f"frames must be (H, W) or (n, H, W), got shape {frames.shape}")
    if frames.dtype.kind not in "uif" or frames.dtype.itemsize > 8:
        raise TypeError(f"frames of dtype {frames.dtype} cannot be flattened")
    full = background.static.shape
    r0, r1, c0, c1 = _window_bounds(rows, cols, full)
    win = (r1 - r0, c1 - c0)
    if frames.shape[-2:] == full:
        f_off = (r0, c0)
    elif frames.shape[-2:] == win:
        f_off = (0, 0)                    # frames already cut to the window
    else:
        raise ValueError(f"frames of shape {frames.shape[-2:]} match neither the background "
                         f"{full} nor the window {win}")
    lead = frames.shape[:-2]
    shape = lead + win
    if out is None:
        out = np.empty(shape, out_dtype)
    elif out.shape != shape or out.dtype != out_dtype or not out.flags.c_contiguous:
        raise ValueError(f"out must be a C-contiguous {np.dtype(out_dtype).name} array of "
                         f"shape {shape}, got {out.dtype.name} {out.shape}")
    f3 = frames.reshape((-1,) + frames.shape[-2:])
    o3 = out.reshape((-1,) + win)
    return f3, f_off, (r0, c0), o3, out


def _read_only(a, dtype=None) -> np.ndarray:
    """A C-contiguous read-only plain view (a copy if the layout or dtype differ).

    The compiled kernels (here, in :mod:`.g2`, :mod:`.pose` and :mod:`.clusters`) are
    specialised on each argument's dtype, layout and writability; their callers pass
    the frames and the large float32 maps this way so that a fresh install compiles
    each kernel once per frame dtype (a writable array and a read-only memory map
    would each compile them anew).
    """
    v = np.ascontiguousarray(a, dtype).view(np.ndarray)
    v.flags.writeable = False
    return v


def _blocks(f3):
    """C-contiguous read-only pieces of an (n, H, W) array: itself, its frames, or copies."""
    if f3.flags.c_contiguous:
        yield slice(None), _read_only(f3)
        return
    for k in range(f3.shape[0]):
        frame = f3[k]
        if frame.flags.c_contiguous:
            yield slice(k, k + 1), _read_only(frame[None])
        else:                             # a strided window: copy its rows
            yield slice(k, k + 1), _read_only(np.ascontiguousarray(frame)[None])


def flatten(frames, background: Background, rows=slice(None), cols=slice(None), *,
            out: np.ndarray | None = None) -> np.ndarray:
    """Photoelastic signal: ``(frame - static) / illumination`` on a window.

    Parameters
    ----------
    frames : ndarray, shape (H, W) or (n, H, W)
        Whole frames in any dtype (uint8, uint16, float32, ...), or frames
        already cut to the window ``[rows, cols]``; memory-mapped frames are
        read only where the window lies.
    background : Background
    rows, cols : slice
        The window (step 1; only its pixels are computed).
    out : ndarray of float32, optional
        C-contiguous output of the window's shape, reused to avoid an allocation.

    Returns
    -------
    ndarray of float32
        Same leading shape as ``frames``, window-sized: 0 + noise on unloaded
        grains, the brightening in units of the local grain-gap contrast
        elsewhere. Computed in float32: integer frames never wrap around.
    """
    f3, (fr0, fc0), (sr0, sc0), o3, res = _prepare(frames, background, rows, cols, out,
                                                   np.float32)
    if o3.size:
        for part, block in _blocks(f3):
            _flatten_c(block, fr0, fc0, np.ascontiguousarray(background.static, np.float32),
                       np.ascontiguousarray(background.inv_illumination, np.float32),
                       sr0, sc0, o3[part])
    return res


def bright_mask(frames, background: Background, threshold: float, rows=slice(None),
                cols=slice(None), *, out: np.ndarray | None = None) -> np.ndarray:
    """Pixels brighter than their unloaded value by ``threshold`` of the local background.

    ``frame > static + threshold * illumination``, i.e.
    ``flatten(frames, background, rows, cols) > threshold`` (module docstring,
    step 4) without the float32 intermediate.

    Parameters
    ----------
    frames : ndarray, shape (H, W) or (n, H, W)
        Whole frames or frames already cut to the window.
    background : Background
    threshold : float
        Fraction of the local background brightness, as measured by the
        illumination field (``photoelastic.bright_threshold``).
    rows, cols : slice
        The window (step 1).
    out : ndarray of bool, optional
        C-contiguous output of the window's shape.

    Returns
    -------
    ndarray of bool
        Window-sized.
    """
    f3, (fr0, fc0), (sr0, sc0), o3, res = _prepare(frames, background, rows, cols, out,
                                                   np.bool_)
    if o3.size:
        for part, block in _blocks(f3):
            _bright_c(block, fr0, fc0, np.ascontiguousarray(background.static, np.float32),
                      np.ascontiguousarray(background.illumination, np.float32), sr0, sc0,
                      np.float32(threshold), o3[part])
    return res
