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
   with at least* ``MIN_PRE_IMPACT_FRAMES`` *frames before impact.* Above the
   bed the median removes the falling intruder only where it covers a pixel in
   fewer than half of those frames (at 40 kHz the intruder moves a fraction of
   a pixel per frame, so above the bed ``static`` usually still shows it; the
   force and cluster stages only use the bed). With fewer pre-impact frames the
   static scene is the per-pixel ``FALLBACK_QUANTILE`` quantile over frames
   spread through the whole stack (the upper quantile for a dark intruder, the
   lower one for a bright intruder, so that the intruder, which covers any bed
   pixel during less than a quarter of a typical recording, is removed); this
   is reported in ``Background.method`` and by a warning, because bright
   chains and grains that move after impact then bias ``static``.
2. **Illumination.** The camera sees ``offset + L(x) * t(x)``: a black level,
   the smooth illumination ``L`` and the scene's transmission ``t`` (grains
   with dark gaps in the bed, a uniform lit background above it). On blocks of
   ``smooth_px`` x ``smooth_px`` pixels of ``static`` the model
   ``mean = offset + mu L`` and ``std = sigma L`` (bed blocks: the grain
   texture is statistically the same everywhere, so its mean and its contrast
   both scale with ``L``) and ``mean = offset + alpha L`` (blocks of the lit
   region above the bed) is fitted by robust least squares, with
   ``log L`` a 2-D polynomial of degree ``degree`` in the pixel coordinates.
   The texture contrast does not contain the black level, so the fit separates
   ``offset`` from ``L`` whenever the illumination is uneven, and the lit
   region pins ``L`` down where there are no grains. Blocks within
   ``smooth_px`` of the surface row are left out (grains stick out of the
   surface), and blocks that disagree with the fit by more than
   ``OUTLIER_Z`` robust standard deviations (the intruder in the lit region,
   a resting intruder in the bed) are rejected and the fit repeated.
   ``illumination = mu * L``: the mean brightness of unloaded bed above black,
   in counts, a smooth positive field defined over the whole frame.
3. **Flattening.** ``flattened = (frame - static) / illumination`` in float32
   for any input dtype (no integer arithmetic, so no overflow). Unloaded grains
   give 0 plus noise; a grain lit by its load gives its brightening as a
   fraction of the local unloaded bed brightness, the same number under the
   dim and the bright part of the light. Only the window asked for is computed.
4. **Bright pixels.** A pixel is *bright* when it exceeds its unloaded value by
   more than ``threshold`` times the local background brightness, i.e. when
   ``flattened > threshold`` (the paper's "10 % greater than the background
   intensity", Sec. II A). The local background is the smooth bed brightness
   rather than the pixel's own static value, which in the dark gaps between
   grains is close to the black level, where 10 % of it is within the noise.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np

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
#: Side of the blocks whose statistics enter the illumination fit [px]: about two
#: grain diameters at the paper's ~10 px per grain, so a block's texture mean and
#: contrast are stable while the field is sampled finely.
DEFAULT_BLOCK_PX = 16
#: Bed blocks are this many times ``smooth_px`` on a side: a block then holds about
#: ten grains, whose levels spread by ~10 % from grain to grain.
BED_BLOCK_FACTOR = 2
#: Largest excursion [log units] of the illumination field beyond the range it
#: takes on the fitted blocks (guards the polynomial where no block constrains it).
ILLUMINATION_CLIP_LOG = 0.1
#: Degree of the 2-D polynomial of log L: a cubic follows vignetting and an
#: off-centre light (cos^4 fall-off) across the frame without following grains.
DEFAULT_ILLUMINATION_DEGREE = 3
#: Quantile of a bed block's pixels taken as its grain level: the unloaded grains'
#: brightness, insensitive to how much of the block the dark gaps fill.
BED_LEVEL_QUANTILE = 0.9
#: Blocks whose residual exceeds this many robust standard deviations are rejected.
OUTLIER_Z = 4.0
#: The fitted black level may go this fraction of the bed's grain level below zero
#: (a camera that subtracts its dark level leaves a small negative residual).
BLACK_LEVEL_MIN_FRACTION = 0.1
#: Concentration steps (fits to the better half of the blocks) before outlier rejection.
N_TRIM_STEPS = 4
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
        Smooth illumination field > 0 [counts]: the mean unloaded bed
        brightness above black at each pixel.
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


def _static_scene(frames_pre, all_frames, appearance, min_pre_frames, fallback_quantile):
    n_pre = 0 if frames_pre is None else len(frames_pre)
    if n_pre >= min_pre_frames:
        sub = np.asarray(frames_pre[_evenly_spaced(n_pre, MAX_BACKGROUND_FRAMES)])
        return (np.median(sub, axis=0).astype(np.float32),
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
    """A statistic of the ``b`` x ``b`` blocks that fit within rows [row_lo, row_hi).

    Returns (values, row centres, column centres), 1-D over blocks.
    """
    h, w = static.shape
    lo, hi = max(0, int(math.ceil(row_lo))), min(h, int(math.floor(row_hi)))
    nr, nc = (hi - lo) // b, w // b
    if nr <= 0 or nc <= 0:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    r0, c0 = lo + (hi - lo - nr * b) // 2, (w - nc * b) // 2
    blocks = static[r0:r0 + nr * b, c0:c0 + nc * b].astype(np.float64)
    blocks = blocks.reshape(nr, b, nc, b).transpose(0, 2, 1, 3).reshape(nr, nc, b * b)
    rr, cc = np.meshgrid(r0 + b * np.arange(nr) + (b - 1) / 2.0,
                         c0 + b * np.arange(nc) + (b - 1) / 2.0, indexing="ij")
    return stat(blocks).ravel(), rr.ravel(), cc.ravel()


def _brighter_half_mean(blocks: np.ndarray) -> np.ndarray:
    """Mean of the brighter half of each block's pixels: the unloaded grains' level."""
    n = blocks.shape[-1]
    return np.partition(blocks, n // 2, axis=-1)[..., n // 2:].mean(axis=-1)


def _fit_illumination(static, surface_row, block_px, degree, black_level):
    """Robust fit of block statistics to ``offset + coef_g * L`` (module docstring).

    Returns (illumination = coef_bed * L on the full grid, offset, note).
    """
    h, w = static.shape
    b = int(max(2, min(block_px, h, w)))
    groups = []
    # the bed: grain level on blocks of BED_BLOCK_FACTOR * b (a block then holds
    # several grains, whose level spreads from grain to grain)
    vals, rr, cc = _block_stats(static, min(BED_BLOCK_FACTOR * b, h, w), surface_row + b, h,
                                _brighter_half_mean)
    if vals.size:
        groups.append(("bed", vals, rr, cc))
    vals, rr, cc = _block_stats(static, b, 0, surface_row - b, lambda x: x.mean(axis=-1))
    if vals.size:
        groups.append(("lit", vals, rr, cc))
    if not groups:
        raise ValueError(f"frame of {h}x{w} px too small for the illumination fit")
    n_g = len(groups)
    y_raw = np.concatenate([g[1] for g in groups])
    gi = np.concatenate([np.full(g[1].size, k) for k, g in enumerate(groups)])
    rr = np.concatenate([g[2] for g in groups])
    cc = np.concatenate([g[3] for g in groups])
    terms = np.stack(_poly_terms(_norm_coords(w, cc), _norm_coords(h, rr), degree), axis=-1)
    design = np.concatenate([np.eye(n_g)[gi], terms], axis=1)
    n_par = design.shape[1]
    if y_raw.size < n_par + 2:
        raise ValueError(f"frame too small for the illumination fit: {y_raw.size} blocks for "
                         f"{n_par + 1} parameters (lower smooth_px or degree)")

    cols = n_par

    def solve(off, use, scales):
        """Weighted linear least squares of log(value - offset) for a given black level
        (with the first ``cols`` columns of the design: group constants, then the
        monomials by increasing degree)."""
        wt = 1.0 / scales[gi[use]]
        y = np.log(np.maximum(y_raw - off, 1e-12))
        coef = np.zeros(n_par)
        coef[:cols], *_ = np.linalg.lstsq(design[use][:, :cols] * wt[:, None], y[use] * wt,
                                          rcond=None)
        return coef, y - design @ coef

    def trim(off, use, scales, n_half=0):
        """Fit and keep the inliers, until the kept set is stable.

        The first ``n_half`` rounds keep the better half of each group's blocks
        (concentration steps of least trimmed squares, which a third of outliers,
        e.g. the intruder covering the lit region, cannot mislead); later rounds
        keep blocks within OUTLIER_Z robust standard deviations.
        """
        coef = None
        for it in range(n_half + 10):
            coef, resid = solve(off, use, scales)
            new_use = np.zeros_like(use)
            for g in range(n_g):
                in_g = gi == g
                r_g = resid[in_g & use]
                scales[g] = max(1.4826 * float(np.median(np.abs(r_g - np.median(r_g)))),
                                MIN_RELATIVE_SCATTER)
                a_g = np.abs(resid)
                limit = np.median(a_g[in_g]) if it < n_half else OUTLIER_Z * scales[g]
                new_use |= in_g & (a_g <= limit)
            if new_use.sum() < n_par + 2 or (it >= n_half and np.array_equal(new_use, use)):
                break
            use = new_use
        return coef, use, scales

    def cost(off, use, scales):
        """Profile likelihood of the black level.

        The grain-to-grain scatter of a block statistic is additive in counts at
        unit illumination (it does not shrink when the black level grows), so each
        group's scatter is measured as ``coef_g * rms(log residual)``; a cost in
        relative units alone would favour the smallest black level.
        """
        coef, resid = solve(off, use, scales)
        total = 0.0
        for g in range(n_g):
            r_g = resid[use & (gi == g)]
            total += r_g.size * (coef[g] + 0.5 * math.log(float(np.mean(r_g ** 2)) + 1e-24))
        return total

    # the black level is identified by two materials (lit background, grains) seen
    # under one smoothly varying light; with one material only it stays as given
    fit_offset = black_level is None and n_g == 2
    off = 0.0 if black_level is None else float(black_level)
    if off >= y_raw.min():
        raise ValueError(f"black level {off:g} is not below the darkest block "
                         f"level {y_raw.min():g}")
    level = float(np.median(groups[0][1]))
    use = np.ones(y_raw.size, bool)
    scales = np.full(n_g, 0.05)
    # outliers first against a plane, which cannot bend around them, then against
    # the polynomial of each higher degree in turn
    for d in range(1, degree + 1):
        cols = n_g + (d + 1) * (d + 2) // 2 - 1
        coef, use, scales = trim(off, use, scales, n_half=N_TRIM_STEPS if d == 1 else 0)
    if fit_offset:
        from scipy.optimize import minimize_scalar
        lo = -BLACK_LEVEL_MIN_FRACTION * level
        for _ in range(4):
            hi = 0.99 * float(np.min(y_raw[use]))
            new_off = float(minimize_scalar(cost, bounds=(lo, hi), args=(use, scales),
                                            method="bounded",
                                            options={"xatol": 1e-4 * level}).x)
            coef, use, scales = trim(new_off, use, scales)
            done = abs(new_off - off) < 1e-3 * level
            off = new_off
            if done:
                break
        coef, _ = solve(off, use, scales)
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
    log_l = np.clip(log_l, fitted.min() - ILLUMINATION_CLIP_LOG, fitted.max()
                    + ILLUMINATION_CLIP_LOG)
    illumination = np.exp(coef[0] + log_l)        # group 0: the bed when there is one
    names = "+".join(g[0] for g in groups)
    how = "fitted" if fit_offset else ("given" if black_level is not None else "assumed")
    note = (f"illumination: degree-{degree} log-polynomial fitted to {int(use.sum())} blocks "
            f"({names}), black level {off:.4g} ({how})")
    return illumination.astype(np.float32), off, note


def estimate_background(frames_pre, *, smooth_px: int = DEFAULT_BLOCK_PX,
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
    smooth_px : int
        Side of the blocks whose statistics enter the illumination fit [px]
        (the finest scale the illumination estimate averages over).
    degree : int
        Degree of the polynomial of log illumination.
    surface_row : float, optional
        Bed surface row (``scene.bed.surface_row``); found from the texture
        (:func:`detect_surface_row`) when not given.
    black_level : float, optional
        Camera black level [counts]; fitted when not given.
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
    """
    if appearance not in ("dark", "bright"):
        raise ValueError(f"appearance must be 'dark' or 'bright', got {appearance!r}")
    if frames_pre is not None and np.ndim(frames_pre) == 2:
        frames_pre = np.asarray(frames_pre)[None]
    static, method = _static_scene(frames_pre, all_frames, appearance, min_pre_frames,
                                   fallback_quantile)
    if surface_row is None:
        surface_row = detect_surface_row(static, min_run_px=smooth_px)
    illumination, offset, note = _fit_illumination(static, float(surface_row), smooth_px,
                                                   degree, black_level)
    return Background(static=static, illumination=illumination, black_level=offset,
                      surface_row=float(surface_row), method=f"{method}; {note}")


# ---------------------------------------------------------------------------------------------
# per-frame work


def _window(frames, background: Background, rows, cols):
    frames = np.asarray(frames)
    if frames.ndim not in (2, 3):
        raise ValueError(f"frames must be (H, W) or (n, H, W), got shape {frames.shape}")
    static = background.static[rows, cols]
    if frames.shape[-2:] == background.static.shape:
        win = frames[..., rows, cols]
    elif frames.shape[-2:] == static.shape:
        win = frames                      # frames already cut to the window
    else:
        raise ValueError(f"frames of shape {frames.shape[-2:]} match neither the background "
                         f"{background.static.shape} nor the window {static.shape}")
    return win, static


def flatten(frames, background: Background, rows=slice(None), cols=slice(None), *,
            out: np.ndarray | None = None) -> np.ndarray:
    """Photoelastic signal: ``(frame - static) / illumination`` on a window.

    Parameters
    ----------
    frames : ndarray, shape (H, W) or (n, H, W)
        Whole frames in any dtype (uint8, uint16, float32, ...), or frames
        already cut to the window ``[rows, cols]``.
    background : Background
    rows, cols : slice
        The window (basic slices; only its pixels are computed).
    out : ndarray of float32, optional
        Output array of the window's shape, reused to avoid an allocation.

    Returns
    -------
    ndarray of float32
        Same leading shape as ``frames``, window-sized: 0 + noise on unloaded
        grains, the brightening as a fraction of the local unloaded bed
        brightness elsewhere.
    """
    win, static = _window(frames, background, rows, cols)
    # the subtraction is done in float32: integer frames never wrap around
    res = np.subtract(win, static, dtype=np.float32, out=out, casting="unsafe")
    res *= background.inv_illumination[rows, cols]
    return res


def bright_mask(frames, background: Background, threshold: float, rows=slice(None),
                cols=slice(None)) -> np.ndarray:
    """Pixels brighter than their unloaded value by ``threshold`` of the local background.

    Equivalent to ``flatten(frames, background, rows, cols) > threshold``
    (module docstring, step 4) without the float32 intermediate.

    Parameters
    ----------
    frames : ndarray, shape (H, W) or (n, H, W)
        Whole frames or frames already cut to the window.
    background : Background
    threshold : float
        Fraction of the local background brightness (``photoelastic.bright_threshold``).
    rows, cols : slice
        The window.

    Returns
    -------
    ndarray of bool
        Window-sized.
    """
    win, static = _window(frames, background, rows, cols)
    ref = static + np.float32(threshold) * background.illumination[rows, cols]
    return np.greater(win, ref)
