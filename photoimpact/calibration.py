"""Calibration of G^2 against force from frames of grains under known loads.

Input: a stack whose first frame(s) show the bed unloaded (force 0) and whose
other frames each show the same ``n`` grains all carrying one load ``F``: isolated
grains under a diametral load, or short force chains of grains in contact in the
bed, each grain loaded along its chain (the lab calibrates in situ); the loads
(``force_N = n F`` per frame) are given in a CSV (SPEC.md, ``photoimpact
calibrate``).

Method
------
1. **Flattening**, as in ``process``: ``(frame - unloaded) / illumination``, with
   the unloaded scene the mean of the unloaded frames and the illumination
   fitted to them (:func:`photoimpact.stages.flatten.estimate_background`), so
   G^2 has the same units here and in the impact frames.
2. **Grains.** The loaded grains are in the blobs of the per-pixel maximum over
   the loaded frames of the smoothed flattened signal (the unloaded bed gives zero
   plus noise there). A blob holds one grain, or a chain of grains in contact:
   its grains are found in the unloaded frame (dim disks on darker gaps), as the
   maxima of the distance to the gaps (:func:`grain_centres`), and each grain
   takes the blob's pixels of least power distance to its centre (cut at the
   contacts: one grain per patch, as the force band's patches). A blob is kept when its area
   per grain is that of a grain (the scene's ``grain_diameter_m``) within a factor
   :data:`GRAIN_AREA_RANGE`; ``n`` is the number of grains, and each gets a patch
   of its radius plus :data:`PATCH_HALO_PX` (the optics' blur and the stencil),
   shared with its chain neighbours at the nearer centre.
3. **Noise floor.** A Poisson-Gaussian noise model (variance linear in the
   counts, :func:`photoimpact.stages.g2.fit_noise_model`) fitted to the
   frame-to-frame differences away from the grains gives the G^2 floor map of the
   flattened frames (:func:`photoimpact.stages.g2.g2_floor_map`); each patch's
   floor is subtracted (the mean floor of a patch differs from the frame's: grains
   are noisier than the gaps between them).
4. **Curve.** At each load the mean per-grain summed G^2 ``g(F)``, with its
   grain-to-grain scatter. G^2 saturates and even falls at high load, once the
   fringes are finer than a pixel; the curve keeps the loads up to the largest
   ``g`` and is made strictly increasing (pooled adjacent violators); end steps where
   G^2 hardly grows (``d ln g / d ln F`` below :data:`MIN_CURVE_LOG_SLOPE`: the
   saturated top, the noise-level bottom) are left out. This gives ``curve_g2``,
   ``curve_force_N`` and the calibrated range ``g2_range``.
5. **Linear factor.** ``newton_per_g2``: least squares through the origin of ``F``
   on ``g`` over the calibrated range, with its standard error, the R^2 of that
   line and the ratio of the curve's local slopes ``dG2/dF`` at the high and low
   ends (1 for a linear response).
"""

from __future__ import annotations

import csv
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from .errors import InputError
from .outputs import write_atomic
from .scene import Photoelastic, dumps_tables, load_calibration, load_scene
from .stages.g2 import CLIP_NEGATIVE, fit_noise_model, g2_floor_map, g2_image

#: Gaussian smoothing of the flattened frames for grain detection [grain diameters].
DETECT_SMOOTH_GRAINS = 0.15
#: Detection threshold: this many noise standard deviations of the smoothed signal ...
DETECT_NOISE_SIGMAS = 6.0
#: ... or this fraction of the brightest blob's peak, whichever is higher.
DETECT_PEAK_FRACTION = 0.15
#: A blob is a grain when its area is within this factor of a mean grain's.
GRAIN_AREA_RANGE = (0.25, 2.5)
#: Grain centres are found on the unloaded frame upsampled (bicubic) by the smallest
#: integer factor that gives at least this many pixels per grain diameter: at 5-7 px
#: per grain the necks between grains in contact are a pixel or less and the distance
#: map merges them (synthetic calibration chains of 3 grains: 82 of 87 grains found at
#: 1 mm/px and 99 of 99 at 0.75 mm/px, against 75 and 96 without).
STATIC_UPSAMPLE_GRAIN_PX = 16.0
#: Grain centres: the distance to the gaps in the unloaded frame is smoothed by a
#: Gaussian of this sigma [px] (it breaks ties between pixels at the same distance) ...
STATIC_SMOOTH_PX = 1.0
#: ... and its maxima are the highest points within this many grain diameters ...
STATIC_PEAK_RADIUS_GRAINS = 0.35
#: ... and maxima closer than this many grain diameters are one grain's (the higher is
#: kept): the centres of two small grains in contact are 0.79 of a mean diameter apart
#: (4.3 mm grains in a bed of mean 5.2 mm, 5 % overlap at most, photoimpact.synth.bed).
STATIC_MIN_SEPARATION_GRAINS = 0.6
#: A connected part of a chain's blob larger than this fraction of a grain's area that
#: lies farther than :data:`UNCOVERED_RIM_PX` beyond the rim of every grain found in it
#: is a grain whose centre was not found (two grains in contact with one maximum), and
#: is counted as one (with it: 86 of 87 at 1 mm/px, none counted twice) ...
UNCOVERED_MAX_GRAINS = 0.3
#: ... the blob's reach beyond a grain's rim [px]: the detection's smoothing and the
#: optics' blur ...
UNCOVERED_RIM_PX = 1.5
#: ... a grain's rim for this test at least this many mean diameters from its centre
#: (the distance map of a grain whose rim blurs into a neighbour's can fall short of
#: its radius; the small grains are 0.83 of the mean diameter) ...
MIN_RADIUS_GRAINS = 0.4
#: ... and at most this many grains added per blob.
MAX_ADDED_GRAINS = 4
#: Patch radius beyond the grain's radius [px]: the optics' blur (~0.6 px sigma,
#: 3 sigma) and the stencil's one-pixel reach.
PATCH_HALO_PX = 2.5
#: Background pixels for the noise floor are at least this many patch radii from
#: every grain.
FLOOR_CLEARANCE_PATCHES = 1.5
#: The curve keeps only the loads where G2 still tells them apart: a step between
#: calibrated loads whose log-log slope d ln G2 / d ln F is below this ends it (at 0.5 a
#: 10 % error of a patch's G2 is a 20 % error of its force).
MIN_CURVE_LOG_SLOPE = 0.5
#: Fewest loaded frames for a curve.
MIN_LOADS = 3
#: Loads within this fraction of the curve's low and high ends set the local slopes
#: of the linearity report.
SLOPE_END_FRACTION = 0.25


@dataclass
class CalibrationReport:
    """What :func:`fit_calibration` measured.

    Attributes
    ----------
    n_grains : int
        Loaded grains found.
    grain_radius_px : ndarray
        Radius of each grain [px] (from its blob area).
    force_per_grain_N : ndarray
        Load on each grain, per loaded frame [N].
    g2_mean, g2_std : ndarray
        Mean and standard deviation over grains of the per-grain summed G^2 (floor
        subtracted), per loaded frame.
    g2_small, g2_large : ndarray
        Mean per-grain G^2 of the grains smaller / larger than the median radius.
    floor_per_px : ndarray
        Measured mean G^2 per pixel of each loaded frame away from the grains.
    model_floor_per_px : float
        The noise model's floor over the same pixels (should agree with
        ``floor_per_px``).
    noise : NoiseModel
        Camera noise fitted to the frame-to-frame differences.
    curve_g2, curve_force_N : ndarray
        The monotone curve kept.
    saturation_force_N : float or None
        Load of the largest per-grain G^2 when larger loads give less (the curve
        stops there), else None.
    newton_per_g2, newton_per_g2_stderr : float
        Linear factor [N per unit G^2] and its standard error.
    linear_r2 : float
        R^2 of the line through the origin over the calibrated range.
    linear_rms_rel : float
        RMS relative error of that line on the calibrated loads.
    slope_ratio : float
        ``(dG2/dF at the high end) / (dG2/dF at the low end)`` of the curve.
    power_law_exponent : float
        Log-log slope of g(F) over the lower half of the calibrated loads.
    scatter_rel : float
        Median over loads of the grain-to-grain relative scatter of G^2.
    """

    n_grains: int
    grain_radius_px: np.ndarray
    force_per_grain_N: np.ndarray
    g2_mean: np.ndarray
    g2_std: np.ndarray
    g2_small: np.ndarray
    g2_large: np.ndarray
    floor_per_px: np.ndarray
    model_floor_per_px: float
    noise: object
    curve_g2: np.ndarray
    curve_force_N: np.ndarray
    saturation_force_N: float | None
    newton_per_g2: float
    newton_per_g2_stderr: float
    linear_r2: float
    linear_rms_rel: float
    slope_ratio: float
    power_law_exponent: float
    scatter_rel: float
    notes: list = field(default_factory=list)

    def summary(self) -> str:
        """A few lines for the terminal."""
        lo, hi = self.curve_force_N[0], self.curve_force_N[-1]
        sat = (f"; G2 saturates at {self.saturation_force_N:.3g} N per grain"
               if self.saturation_force_N is not None else "")
        return "\n".join([
            f"calibration: {self.n_grains} grains (radius {self.grain_radius_px.min():.1f}-"
            f"{self.grain_radius_px.max():.1f} px), {len(self.force_per_grain_N)} loads "
            f"{self.force_per_grain_N.min():.3g}-{self.force_per_grain_N.max():.3g} N per grain",
            f"  curve: {len(self.curve_g2)} points, calibrated {lo:.3g}-{hi:.3g} N per grain, "
            f"G2 per grain {self.curve_g2[0]:.3g}-{self.curve_g2[-1]:.3g}{sat}",
            f"  grain-to-grain scatter of G2: {100 * self.scatter_rel:.0f} % (median over loads)",
            f"  linear fit: newton_per_g2 = {self.newton_per_g2:.4g} +- "
            f"{self.newton_per_g2_stderr:.2g} N, R^2 = {self.linear_r2:.3f}, "
            f"rms error {100 * self.linear_rms_rel:.0f} %",
            f"  linearity: dG2/dF high/low = {self.slope_ratio:.3g}, G2 ~ F^"
            f"{self.power_law_exponent:.2f} at low load (linear would be 1 and 1)",
        ] + [f"  note: {n}" for n in self.notes])


def _pav_increasing(y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted isotonic (non-decreasing) regression by pooled adjacent violators.

    Written out because it is ten lines; scikit-learn is not a dependency.
    """
    vals, wts, sizes = [], [], []
    for yi, wi in zip(y, w):
        vals.append(float(yi)); wts.append(float(wi)); sizes.append(1)
        while len(vals) > 1 and vals[-2] >= vals[-1]:
            v = (vals[-2] * wts[-2] + vals[-1] * wts[-1]) / (wts[-2] + wts[-1])
            wts[-2] += wts[-1]; sizes[-2] += sizes[-1]; vals[-2] = v
            vals.pop(); wts.pop(); sizes.pop()
    return np.repeat(vals, sizes)


def _trim_flat_ends(curve_g: np.ndarray, curve_f: np.ndarray):
    """Drop the curve's end steps whose log-log slope d ln G2 / d ln F is below
    :data:`MIN_CURVE_LOG_SLOPE` (at least two points are kept).

    Returns
    -------
    curve_g, curve_f : ndarray
    n_top, n_bottom : int
        Points dropped at each end.
    """
    def log_slope(i):
        return math.log(curve_g[i + 1] / curve_g[i]) / math.log(curve_f[i + 1] / curve_f[i])

    lo, hi = 0, len(curve_g) - 1
    while hi - lo > 1 and log_slope(hi - 1) < MIN_CURVE_LOG_SLOPE:
        hi -= 1
    while hi - lo > 1 and log_slope(lo) < MIN_CURVE_LOG_SLOPE:
        lo += 1
    return curve_g[lo:hi + 1], curve_f[lo:hi + 1], len(curve_g) - 1 - hi, lo


def grain_centres(static_flat: np.ndarray, mask: np.ndarray, grain_px: float,
                  surface_row: float | None = None):
    """Centres of the bed's grains inside a mask, from the unloaded frame.

    Unloaded grains are dim disks on darker gaps. The grains are the pixels above
    Otsu's threshold between the two levels (over the bed below the surface), and
    each grain's centre is a maximum of their distance to the nearest gap: it does
    not depend on the grain's own level (grains leak different amounts of light),
    and grains in contact touch over a neck much narrower than a grain. The
    distance map is smoothed by :data:`STATIC_SMOOTH_PX` (ties between pixels at
    the same distance) and its maxima are the points that are the highest within
    :data:`STATIC_PEAK_RADIUS_GRAINS` diameters (and :data:`STATIC_MIN_SEPARATION_GRAINS`
    from a higher maximum). Frames with fewer than
    :data:`STATIC_UPSAMPLE_GRAIN_PX` pixels per grain are upsampled first.

    Parameters
    ----------
    static_flat : ndarray, shape (H, W)
        Unloaded frame above the black level, divided by the illumination.
    mask : ndarray of bool, shape (H, W)
        Where to look.
    grain_px : float
        Mean grain diameter [px].
    surface_row : float, optional
        Bed surface row: the threshold is found below it.

    Returns
    -------
    centres : ndarray (n, 2)
        (u, r) of each centre [px].
    radii : ndarray (n,)
        Distance from each centre to the nearest gap [px], about the grain's radius
        (the threshold halfway between the levels puts the blurred rim where it is).
    """
    import cv2

    f = max(1, int(math.ceil(STATIC_UPSAMPLE_GRAIN_PX / grain_px - 1e-9)))
    if f > 1:
        # the same on the frame upsampled f times (bicubic), back to frame pixels
        # (pixel centres at integers: x = (x_up + 1/2) / f - 1/2)
        h, w = static_flat.shape
        up = cv2.resize(np.asarray(static_flat, np.float32), (w * f, h * f),
                        interpolation=cv2.INTER_CUBIC)
        m_up = cv2.resize(np.asarray(mask, np.uint8), (w * f, h * f),
                          interpolation=cv2.INTER_NEAREST) > 0
        c, r = _grain_centres(up, m_up, grain_px * f,
                              None if surface_row is None else (surface_row + 0.5) * f - 0.5)
        return (c + 0.5) / f - 0.5, r / f
    return _grain_centres(static_flat, mask, grain_px, surface_row)


def _grain_centres(static_flat, mask, grain_px, surface_row):
    """:func:`grain_centres` at the frame's own resolution."""
    from skimage.filters import threshold_otsu

    bed = static_flat[int(math.ceil(surface_row)) + 1:] if surface_row is not None \
        else static_flat
    grains = static_flat > threshold_otsu(bed[np.isfinite(bed)])
    edt = ndimage.distance_transform_edt(grains)
    dist = ndimage.gaussian_filter(edt, STATIC_SMOOTH_PX)
    rad = max(STATIC_PEAK_RADIUS_GRAINS * grain_px, 1.0)
    k = int(math.floor(rad))
    yy, xx = np.mgrid[-k:k + 1, -k:k + 1]
    peak = (dist == ndimage.maximum_filter(dist, footprint=(yy * yy + xx * xx <= rad * rad)))
    lab, n = ndimage.label(peak & mask & grains)
    if n == 0:
        return np.zeros((0, 2)), np.zeros(0)
    idx = np.arange(1, n + 1)
    uv = np.array(ndimage.center_of_mass(np.ones_like(dist), lab, idx)).reshape(-1, 2)[:, ::-1]
    top = np.asarray(ndimage.maximum(dist, lab, idx), float)
    # two maxima closer than two grains in contact can be are one grain: the higher stays
    sep = STATIC_MIN_SEPARATION_GRAINS * grain_px
    kept: list[int] = []
    for i in np.argsort(-top, kind="stable"):
        if not kept or np.min(np.hypot(*(uv[kept] - uv[i]).T)) >= sep:
            kept.append(int(i))
    kept = np.sort(np.array(kept, np.int64))
    return uv[kept].copy(), np.asarray(ndimage.maximum(edt, lab, idx[kept]), float)


def find_loaded_grains(flat_loaded: np.ndarray, grain_px: float, noise_sigma: float,
                       surface_row: float | None = None,
                       static_flat: np.ndarray | None = None):
    """Loaded grains (isolated, or in short chains) in flattened calibration frames.

    Parameters
    ----------
    flat_loaded : ndarray, shape (n, H, W)
        Flattened loaded frames.
    grain_px : float
        Mean grain diameter [px].
    noise_sigma : float
        Noise standard deviation of one flattened frame.
    surface_row : float, optional
        Blobs above the bed surface are ignored.
    static_flat : ndarray, shape (H, W), optional
        Unloaded frame divided by the illumination: the grains of a blob are its
        maxima (:func:`grain_centres`). Without it every blob is one grain.

    Returns
    -------
    centres : ndarray (n, 2)
        (u, r) of each grain [px].
    radii : ndarray (n,)
        Radius from the grain's share of its blob's area [px].
    """
    sig = max(DETECT_SMOOTH_GRAINS * grain_px, 0.5)
    peak = np.max([ndimage.gaussian_filter(f.astype(np.float64), sig) for f in flat_loaded],
                  axis=0)
    # noise of the smoothed image: white noise averaged over ~4 pi sig^2 pixels
    smooth_sigma = noise_sigma / (2.0 * math.sqrt(math.pi) * sig)
    thr = max(DETECT_NOISE_SIGMAS * smooth_sigma, DETECT_PEAK_FRACTION * float(peak.max()))
    lab, n = ndimage.label(peak > thr)
    if n == 0:
        return np.zeros((0, 2)), np.zeros(0)
    grain_area = math.pi * (grain_px / 2.0) ** 2
    h, w = peak.shape
    tops, top_r = (grain_centres(static_flat, lab > 0, grain_px, surface_row)
                   if static_flat is not None else (np.zeros((0, 2)), np.zeros(0)))
    top_lab = (lab[np.round(tops[:, 1]).astype(int), np.round(tops[:, 0]).astype(int)]
               if len(tops) else np.zeros(0, np.int64))
    centres, radii = [], []
    for k, sl in enumerate(ndimage.find_objects(lab), start=1):
        blob = lab[sl] == k
        area = float(blob.sum())
        rr, cc = np.nonzero(blob)
        rr = rr + sl[0].start
        cc = cc + sl[1].start
        mine = tops[top_lab == k]
        if len(mine) == 0:      # one grain: the blob's light-weighted centre
            wts = np.clip(peak[rr, cc], 0, None)
            mine = np.array([[np.sum(wts * cc) / wts.sum(), np.sum(wts * rr) / wts.sum()]])
            r_eq = np.array([math.sqrt(area / math.pi)])
        else:
            r_top = top_r[top_lab == k]
            # blob pixels beyond the rim of every grain found (plus the blob's own
            # blur) belong to a grain whose centre was not found (at a few px per
            # grain, two grains in contact can show one maximum): each such patch of
            # more than UNCOVERED_MAX_GRAINS of a grain adds a grain at its centroid
            for _ in range(MAX_ADDED_GRAINS):
                dist = np.hypot(cc[:, None] - mine[None, :, 0], rr[:, None] - mine[None, :, 1])
                rim = np.maximum(r_top, MIN_RADIUS_GRAINS * grain_px) + UNCOVERED_RIM_PX
                far = np.all(dist > rim[None, :], axis=1)
                if far.sum() <= UNCOVERED_MAX_GRAINS * grain_area:
                    break
                img = np.zeros(blob.shape, bool)
                img[rr[far] - sl[0].start, cc[far] - sl[1].start] = True
                flab, _ = ndimage.label(img)
                sizes = np.bincount(flab.ravel())[1:]
                big = int(np.argmax(sizes)) + 1
                if sizes[big - 1] <= UNCOVERED_MAX_GRAINS * grain_area:
                    break
                fr_, fc_ = np.nonzero(flab == big)
                mine = np.vstack([mine, [[fc_.mean() + sl[1].start, fr_.mean() + sl[0].start]]])
                r_top = np.append(r_top, 0.5 * grain_px)
            # each grain's share of the blob: the pixels of least power distance
            # d^2 - r^2 (r from the unloaded frame), cut at the contacts
            d2 = ((cc[:, None] - mine[None, :, 0]) ** 2 + (rr[:, None] - mine[None, :, 1]) ** 2
                  - r_top[None, :] ** 2)
            near = np.argmin(d2, axis=1)
            share = np.bincount(near, minlength=len(mine)).astype(float)
            if np.any(share == 0):
                continue
            r_eq = np.sqrt(share / math.pi)
        per = area / len(mine)
        if not (GRAIN_AREA_RANGE[0] * grain_area <= per <= GRAIN_AREA_RANGE[1] * grain_area):
            continue
        u, r = mine[:, 0], mine[:, 1]
        inside = np.all((r - r_eq > 2) & (r + r_eq < h - 3) & (u - r_eq > 2)
                        & (u + r_eq < w - 3))
        if surface_row is not None:
            inside &= bool(np.all(r > surface_row))
        if not inside:
            continue
        centres.append(mine)
        radii.append(r_eq)
    if not centres:
        return np.zeros((0, 2)), np.zeros(0)
    return np.concatenate(centres), np.concatenate(radii)


def fit_calibration(frames, forces_N, *, grain_diameter_m: float, m_per_px: float,
                    surface_row: float | None = None, bright_threshold: float | None = None,
                    clip_negative: bool = CLIP_NEGATIVE, source: str = "calibration"):
    """Fit the G^2 -> force calibration (module docstring).

    Parameters
    ----------
    frames : array_like, shape (n, H, W)
        The calibration stack (any dtype).
    forces_N : array_like, shape (n,)
        Total load of each frame [N]: 0 for the unloaded frames, ``n_grains F``
        for the others.
    grain_diameter_m, m_per_px : float
        The scene's mean grain diameter [m] and scale [m/px].
    surface_row : float, optional
        Bed surface row (helps the illumination fit; blobs above it are ignored).
    bright_threshold : float, optional
        Carried into the returned :class:`~photoimpact.scene.Photoelastic`.
    clip_negative : bool
        G^2 of ``max(flat, 0)`` (:data:`photoimpact.stages.g2.CLIP_NEGATIVE`; must
        match ``process``).
    source : str
        Name for error messages.

    Returns
    -------
    Photoelastic, CalibrationReport

    Raises
    ------
    InputError
        No unloaded frame, loads not increasing, too few loads, no grain found.
    """
    from .stages.flatten import estimate_background

    forces = np.asarray(forces_N, dtype=np.float64)
    n = len(forces)
    if frames.shape[0] != n:
        raise InputError(f"{source}: {frames.shape[0]} frames but {n} loads")
    if not np.all(np.isfinite(forces)) or np.any(forces < 0):
        raise InputError(f"{source}: loads must be finite and >= 0")
    zero = forces == 0
    if not zero.any():
        raise InputError(f"{source}: no unloaded frame (force_N = 0) to flatten against")
    loaded = np.flatnonzero(~zero)
    if len(loaded) < MIN_LOADS:
        raise InputError(f"{source}: {len(loaded)} loaded frames, need at least {MIN_LOADS}")
    if np.any(np.diff(forces[loaded]) <= 0):
        raise InputError(f"{source}: the loads of the loaded frames must increase from frame "
                         "to frame")
    grain_px = grain_diameter_m / m_per_px
    unloaded = np.asarray(frames[np.flatnonzero(zero)], dtype=np.float64)
    try:
        # the same blocks as ``process`` (grain-sized): the illumination's unit, the
        # grain-gap contrast of the blocks, depends on their size, and G^2 on its
        # square (default blocks here put the calibration's unit 2-12 % off the
        # impact frames' on the default study's s = 0.5 stack, 0.98-1.03 with these)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            bg = estimate_background(unloaded, surface_row=surface_row, min_pre_frames=1,
                                     grain_px=grain_px)
    except ValueError as exc:
        raise InputError(f"{source}: cannot fit the illumination of the unloaded frames "
                         f"({exc})") from None
    static = unloaded.mean(axis=0)
    inv = 1.0 / bg.illumination.astype(np.float64)
    flats = np.stack([(np.asarray(frames[k], np.float64) - static) * inv for k in loaded])
    if clip_negative:
        flats = np.maximum(flats, 0.0)
    # noise of a flattened frame, from the median absolute difference of neighbours
    # (the loaded grains are a small fraction of the pixels)
    d = np.diff(flats[0], axis=1)
    noise = float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2.0))
    centres, radii = find_loaded_grains(flats, grain_px, noise, surface_row,
                                        static_flat=(static - bg.black_level) * inv)
    if len(radii) == 0:
        raise InputError(f"{source}: no loaded grain found in the calibration frames")
    h, w = static.shape
    rr, cc = np.mgrid[0:h, 0:w]
    patch_r = radii + PATCH_HALO_PX
    # one label image: each pixel to its grain's patch (patches of isolated grains
    # do not overlap; those of grains in contact along a chain do, and the pixel goes
    # to the patch of least power distance d^2 - radius^2: the patches are cut at the
    # contacts also between a small and a large grain)
    dist = np.full((h, w), np.inf)
    label = np.full((h, w), -1, np.int64)
    for i, ((u, r), pr) in enumerate(zip(centres, patch_r)):
        r0, r1 = max(int(r - pr) - 1, 0), min(int(r + pr) + 2, h)
        c0, c1 = max(int(u - pr) - 1, 0), min(int(u + pr) + 2, w)
        dd = np.hypot(rr[r0:r1, c0:c1] - r, cc[r0:r1, c0:c1] - u)
        power = dd * dd - pr * pr
        sub_d, sub_l = dist[r0:r1, c0:c1], label[r0:r1, c0:c1]
        take = (dd <= pr) & (power < sub_d)
        sub_d[take] = power[take]
        sub_l[take] = i
    clear = np.ones((h, w), bool)
    for (u, r), pr in zip(centres, patch_r):
        rad = FLOOR_CLEARANCE_PATCHES * pr
        r0, r1 = max(int(r - rad) - 1, 0), min(int(r + rad) + 2, h)
        c0, c1 = max(int(u - rad) - 1, 0), min(int(u + rad) + 2, w)
        clear[r0:r1, c0:c1] &= np.hypot(rr[r0:r1, c0:c1] - r, cc[r0:r1, c0:c1] - u) > rad
    if surface_row is not None:
        clear[:int(math.ceil(surface_row + grain_px)), :] = False
    clear[[0, -1], :] = False
    clear[:, [0, -1]] = False
    n_g = len(radii)
    # noise floor: a Poisson-Gaussian model fitted to frame-to-frame differences away
    # from the loaded grains, turned into a G2 floor map of the flattened frames
    model = fit_noise_model(np.asarray(frames, np.float64), mask=clear)
    floor_map = g2_floor_map(static, bg.illumination, model,
                             static_variance_factor=1.0 / zero.sum(),
                             clip_negative=clip_negative)[1:-1, 1:-1].ravel()
    lab_in = label[1:-1, 1:-1].ravel()
    in_patch = lab_in >= 0
    floor_grain = np.bincount(lab_in[in_patch], weights=floor_map[in_patch], minlength=n_g)
    clear_in = clear[1:-1, 1:-1].ravel()
    g2_grain = np.zeros((len(loaded), n_g))
    floors = np.zeros(len(loaded))
    for k, flat in enumerate(flats):
        g2 = g2_image(flat).ravel()
        floors[k] = float(g2[clear_in].mean()) if clear_in.any() else float("nan")
        g2_grain[k] = np.bincount(lab_in[in_patch], weights=g2[in_patch],
                                  minlength=n_g) - floor_grain
    model_floor = float(floor_map[clear_in].mean()) if clear_in.any() else float("nan")
    f_grain = forces[loaded] / n_g
    g_mean = g2_grain.mean(axis=1)
    g_std = g2_grain.std(axis=1, ddof=1) if n_g > 1 else np.zeros(len(loaded))
    small = radii < np.median(radii)
    g_small = g2_grain[:, small].mean(axis=1) if small.any() else g_mean
    g_large = g2_grain[:, ~small].mean(axis=1) if (~small).any() else g_mean

    # the background's warnings (e.g. a black level the unloaded frames leave open) go
    # into the report's notes, with the rest of what the fit did
    notes = [str(w.message).removeprefix("background: ") for w in caught]
    # the curve: up to the largest G2, then strictly increasing
    k_top = int(np.argmax(g_mean))
    saturation = float(f_grain[k_top]) if k_top < len(loaded) - 1 else None
    sem = g_std / math.sqrt(max(n_g, 1))
    use = np.arange(k_top + 1)
    use = use[g_mean[use] > 2.0 * np.maximum(sem[use], 1e-300)]   # resolved above the noise
    if len(use) < 2:
        raise InputError(f"{source}: G2 of the loaded grains does not rise above the noise")
    gi = _pav_increasing(g_mean[use], 1.0 / np.maximum(sem[use], 1e-12 * g_mean.max()) ** 2)
    fi = f_grain[use]
    keep = np.concatenate([[True], np.diff(gi) > 0])
    # merged (pooled) loads: keep the first load of each pooled level
    curve_g, curve_f = gi[keep], fi[keep]
    if len(curve_g) < len(use):
        notes.append(f"{len(use) - len(curve_g)} loads pooled to keep the curve increasing")
    if len(use) < k_top + 1:
        notes.append(f"{k_top + 1 - len(use)} lowest loads left out: G2 not above the noise")
    # the ends where G2 hardly changes with the load carry no force information: near the
    # top the grain saturates (a step from 7.5 to 19 N per grain that adds 1.4 % of G2
    # made the inverse read 1 N per unit of G2 above it), near the bottom G2 is the
    # noise's residual
    curve_g, curve_f, n_top, n_bottom = _trim_flat_ends(curve_g, curve_f)
    if n_top:
        notes.append(f"{n_top} highest loads left out: G2 rises as F^"
                     f"<{MIN_CURVE_LOG_SLOPE:g} there (saturated)")
        saturation = float(curve_f[-1])
    if n_bottom:
        notes.append(f"{n_bottom} lowest loads left out: G2 rises as F^<{MIN_CURVE_LOG_SLOPE:g} "
                     "there (the noise's residual)")
    use = use[(f_grain[use] >= curve_f[0]) & (f_grain[use] <= curve_f[-1])]

    # linear factor through the origin, over the calibrated range
    g_c, f_c = g_mean[use], f_grain[use]
    k_lin = float((f_c * g_c).sum() / (g_c * g_c).sum())
    resid = f_c - k_lin * g_c
    dof = max(len(g_c) - 1, 1)
    k_err = float(math.sqrt((resid ** 2).sum() / dof / (g_c * g_c).sum()))
    r2 = float(1.0 - (resid ** 2).sum() / ((f_c - f_c.mean()) ** 2).sum())
    rms_rel = float(np.sqrt(np.mean((resid / f_c) ** 2)))
    slopes = np.diff(curve_g) / np.diff(curve_f)
    m = max(1, int(round(SLOPE_END_FRACTION * len(slopes))))
    slope_ratio = float(np.mean(slopes[-m:]) / np.mean(slopes[:m])) if len(slopes) else 1.0
    half = max(2, len(curve_f) // 2)
    expo = float(np.polyfit(np.log(curve_f[:half]), np.log(curve_g[:half]), 1)[0])
    scatter = float(np.median(g_std[use] / g_mean[use]))

    photo = Photoelastic(
        newton_per_g2=k_lin,
        bright_threshold=(bright_threshold if bright_threshold is not None
                          else Photoelastic().bright_threshold),
        curve_g2=tuple(float(v) for v in curve_g),
        curve_force_N=tuple(float(v) for v in curve_f),
        g2_range=(float(curve_g[0]), float(curve_g[-1])),
        patch_px=float(grain_px),
    )
    report = CalibrationReport(
        n_grains=n_g, grain_radius_px=radii, force_per_grain_N=f_grain, g2_mean=g_mean,
        g2_std=g_std, g2_small=g_small, g2_large=g_large, floor_per_px=floors,
        model_floor_per_px=model_floor, noise=model,
        curve_g2=curve_g, curve_force_N=curve_f, saturation_force_N=saturation,
        newton_per_g2=k_lin, newton_per_g2_stderr=k_err, linear_r2=r2,
        linear_rms_rel=rms_rel, slope_ratio=slope_ratio, power_law_exponent=expo,
        scatter_rel=scatter, notes=notes)
    return photo, report


# ------------------------------------------------------------------------ files

def read_forces_csv(path: str | Path, n_frames: int) -> np.ndarray:
    """Loads per frame from ``frame,force_N`` rows, checked against the stack.

    Parameters
    ----------
    path : str or Path
    n_frames : int
        Frames in the calibration stack.

    Returns
    -------
    ndarray (n_frames,)
        ``force_N`` of frame 0, 1, ...

    Raises
    ------
    InputError
        Missing or unreadable file, missing columns, values that are not numbers,
        frames missing, repeated or beyond the stack.
    """
    path = Path(path)
    try:
        # utf-8-sig: a spreadsheet's "CSV UTF-8" starts with a byte-order mark, which would
        # otherwise be part of the first column's name; spaces after the commas are allowed
        with open(path, newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.DictReader(fh, skipinitialspace=True))
            rows = [{(k or "").strip(): v for k, v in row.items()} for row in rows]
            fields = rows[0].keys() if rows else []
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, expected a CSV file") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path}: cannot read ({exc})") from None
    if not rows:
        raise InputError(f"{path}: no rows (expected a header frame,force_N and one row "
                         "per frame)")
    for col in ("frame", "force_N"):
        if col not in fields:
            raise InputError(f"{path}: missing column {col!r} (header must be frame,force_N)")
    forces = np.full(n_frames, np.nan)
    for line, row in enumerate(rows, start=2):
        try:
            frame_f = float(row["frame"])
            force = float(row["force_N"])
        except (TypeError, ValueError):
            raise InputError(f"{path}: line {line}: frame and force_N must be numbers, got "
                             f"{row['frame']!r}, {row['force_N']!r}") from None
        if not frame_f.is_integer():
            raise InputError(f"{path}: line {line}: frame {row['frame']!r} is not an integer")
        frame = int(frame_f)
        if not 0 <= frame < n_frames:
            raise InputError(f"{path}: line {line}: frame {frame} is not in the stack "
                             f"(frames 0 to {n_frames - 1})")
        if not math.isfinite(force) or force < 0:
            raise InputError(f"{path}: line {line}: force_N must be finite and >= 0, got "
                             f"{row['force_N']!r}")
        if not np.isnan(forces[frame]):
            raise InputError(f"{path}: line {line}: frame {frame} appears twice")
        forces[frame] = force
    missing = np.flatnonzero(np.isnan(forces))
    if len(missing):
        raise InputError(f"{path}: {len(rows)} rows for {n_frames} frames; no load for frame "
                         f"{int(missing[0])}" + (f" and {len(missing) - 1} more"
                                                 if len(missing) > 1 else ""))
    return forces


def read_frames(path) -> np.ndarray:
    """The whole calibration stack (a few dozen frames) as one array."""
    from .frames import open_frames

    with open_frames(path) as stack:
        return np.asarray(stack[0:len(stack)])


def write_calibration(out: Path, photo, report, scene) -> None:
    """Write ``CAL.toml`` atomically and check that it reads back.

    Raises
    ------
    InputError
        When the folder cannot be written.
    """
    table = {
        "newton_per_g2": photo.newton_per_g2,
        "bright_threshold": photo.bright_threshold,
        "curve_g2": list(photo.curve_g2),
        "curve_force_N": list(photo.curve_force_N),
        "g2_range": list(photo.g2_range),
        "patch_px": photo.patch_px,
    }
    header = ["# G2 -> force calibration written by `photoimpact calibrate`",
              "# (summed G2 of one grain-sized patch of flattened frames against its load)"]
    header += ["# " + line.strip() for line in report.summary().splitlines()]
    text = "\n".join(header) + "\n\n" + dumps_tables({"photoelastic": table})
    out = Path(out)

    def write(tmp: Path) -> None:
        tmp.write_text(text)
        load_calibration(tmp, scene)           # reads back as process will

    write_atomic(out, write)


def calibrate_files(frames_path, forces_csv, scene_path, out_path, *, log=print):
    """``photoimpact calibrate``: read the frames and loads, fit, write ``CAL.toml``.

    Parameters
    ----------
    frames_path : str or Path
        Calibration frames (any stack :func:`photoimpact.frames.open_frames` reads).
    forces_csv : str or Path
        ``frame,force_N`` rows (:func:`read_forces_csv`).
    scene_path : str or Path
        Scene file (scale, grain diameter, bed surface, bright threshold).
    out_path : str or Path
        Calibration file to write (``[photoelastic]`` table, temporary file + rename).
    log : callable or None
        Receives the summary lines (default ``print``).

    Returns
    -------
    Photoelastic, CalibrationReport

    Raises
    ------
    InputError
        For every bad input (one line naming the file).
    """
    scene = load_scene(scene_path)
    frames = read_frames(frames_path)
    if frames.ndim != 3:
        raise InputError(f"{frames_path}: expected a stack of grayscale frames")
    forces = read_forces_csv(forces_csv, frames.shape[0])
    photo, report = fit_calibration(
        frames, forces, grain_diameter_m=scene.bed.grain_diameter_m,
        m_per_px=scene.camera.m_per_px, surface_row=scene.bed.surface_row,
        bright_threshold=scene.photoelastic.bright_threshold, source=str(frames_path))
    write_calibration(Path(out_path), photo, report, scene)
    if log is not None:
        log(report.summary())
        log(f"-> {out_path}")
    return photo, report
