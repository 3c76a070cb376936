"""Calibration of G^2 against force from frames of grains under known loads.

Input: a stack whose first frame(s) show the bed unloaded (force 0) and whose
other frames each show the same ``n`` isolated grains all under one diametral
load ``F``; the loads (``force_N = n F`` per frame) are given in a CSV
(SPEC.md, ``photoimpact calibrate``).

Method
------
1. **Flattening**, as in ``process``: ``(frame - unloaded) / illumination``, with
   the unloaded scene the mean of the unloaded frames and the illumination
   fitted to them (:func:`photoimpact.stages.flatten.estimate_background`), so
   G^2 has the same units here and in the impact frames.
2. **Grains.** The loaded grains are the blobs of the per-pixel maximum over the
   loaded frames of the smoothed flattened signal (the unloaded bed gives zero
   plus noise there), kept when their area is that of a grain (the scene's
   ``grain_diameter_m``) within a factor :data:`GRAIN_AREA_RANGE`; ``n`` is their
   number, and each gets a disk patch of its radius plus :data:`PATCH_HALO_PX`
   (the optics' blur and the stencil).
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
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from .errors import InputError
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


def find_loaded_grains(flat_loaded: np.ndarray, grain_px: float, noise_sigma: float,
                       surface_row: float | None = None):
    """Blobs of loaded grains in flattened calibration frames.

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

    Returns
    -------
    centres : ndarray (n, 2)
        (u, r) of each grain [px].
    radii : ndarray (n,)
        Radius from the blob's area [px].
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
    idx = np.arange(1, n + 1)
    area = ndimage.sum(np.ones_like(peak), lab, idx)
    com = np.array(ndimage.center_of_mass(np.clip(peak, 0, None), lab, idx))  # (row, col)
    grain_area = math.pi * (grain_px / 2.0) ** 2
    ok = (area >= GRAIN_AREA_RANGE[0] * grain_area) & (area <= GRAIN_AREA_RANGE[1] * grain_area)
    h, w = peak.shape
    r_eq = np.sqrt(area / math.pi)
    ok &= (com[:, 0] - r_eq > 2) & (com[:, 0] + r_eq < h - 3) & (com[:, 1] - r_eq > 2) \
        & (com[:, 1] + r_eq < w - 3)
    if surface_row is not None:
        ok &= com[:, 0] > surface_row
    return com[ok][:, ::-1].copy(), r_eq[ok]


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
        bg = estimate_background(unloaded, surface_row=surface_row, min_pre_frames=1)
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
    centres, radii = find_loaded_grains(flats, grain_px, noise, surface_row)
    if len(radii) == 0:
        raise InputError(f"{source}: no loaded grain found in the calibration frames")
    h, w = static.shape
    rr, cc = np.mgrid[0:h, 0:w]
    patch_r = radii + PATCH_HALO_PX
    # one label image: each pixel to its grain's patch (patches of isolated grains
    # do not overlap; where they would, the nearer centre wins)
    dist = np.full((h, w), np.inf)
    label = np.full((h, w), -1, np.int64)
    for i, ((u, r), pr) in enumerate(zip(centres, patch_r)):
        r0, r1 = max(int(r - pr) - 1, 0), min(int(r + pr) + 2, h)
        c0, c1 = max(int(u - pr) - 1, 0), min(int(u + pr) + 2, w)
        dd = np.hypot(rr[r0:r1, c0:c1] - r, cc[r0:r1, c0:c1] - u)
        sub_d, sub_l = dist[r0:r1, c0:c1], label[r0:r1, c0:c1]
        take = (dd <= pr) & (dd < sub_d)
        sub_d[take] = dd[take]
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

    # the curve: up to the largest G2, then strictly increasing
    notes = []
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
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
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
    folder = out.parent if str(out.parent) else Path(".")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise InputError(f"{out}: cannot write ({exc.strerror or exc})") from None
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        load_calibration(tmp, scene)           # reads back as process will
        os.replace(tmp, out)
    except OSError as exc:
        raise InputError(f"{out}: cannot write ({exc.strerror or exc})") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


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
