"""Collisional drag measured from the photoelastic forces (Clark et al. Sec. III C, Fig. 5).

Per trajectory, the strongly fluctuating force time series is low-passed and
fitted against ``v^2`` through the origin for the fast part of the impact
(``v > 2.5 m/s``, where collisional drag dominates), after the nose is
submerged, and within the calibrated G^2 range. A grain's G^2 saturates, so a
chain above the range reads low; it is the fast, early part of a blunt nose's
impact that goes. The window is cut by speed, never by picking frames on their
force, which would bias the slope: the group's runs are pooled in speed bins, and
the window ends below the slowest bin in which more than a tenth of the time had a
grain patch above the range (``run.json``'s ``force_out_of_range_frames``;
:func:`range_speed_limit`). A cut taken from one run's own flags (after its last
flagged moment) keeps only the stretch that happened to stay in range, the
run's low fluctuations: fitted that way, the true chain forces of the paper-scale
study's three bluntest noses read 8-11 points lower than without any cut. A window
shorter than two periods of the low-pass holds about one independent value of the
force and is not fitted (:data:`DEFAULT_PHOTO_MIN_WINDOW_PERIODS`).
The slopes are the drag coefficients of the whole nose
(``F_z``), of its sides (their vertical part) and of its tip (``F_tip``);
they are averaged over a group's trajectories.

The sides' vertical part is ``F_z - F_tip`` when the run has ``F_z_N`` (SPEC:
the upward component of the total photoelastic force on the nose, the tip's
vertical force included). A run with only ``F_left_N``/``F_right_N`` gets it
from the normal forces and the model's ratio of vertical to normal force of
each half at the measured tilt (:func:`photoimpact.model.collisional_load`),
which for a triangle is the up-component of the side's inward normal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from ..geometry import IntruderGeometry
from ..model import SubmergedLoad, collisional_load

#: Only samples faster than this enter the photoelastic drag fit [m/s] (Clark et al.
#: Sec. III C: "for large velocities (v > 2.5 m/s) where collisional drag dominates").
PAPER_PHOTO_MIN_SPEED_M_S = 2.5
#: Low-pass cut-off for the force time series [Hz]: 500 Hz keeps the slow variation
#: with v^2 (a trajectory lasts 30-100 ms) and removes the grain-scale fluctuations
#: (collision times d / v ~ 1-2 ms and faster); a zero-phase filter has no lag.
DEFAULT_FORCE_LOWPASS_HZ = 500.0
#: Lowest cut-off accepted [Hz]: below it a trajectory of 30-100 ms holds less than a
#: tenth of a period (no fit window of two periods fits in it), and at 1e-6 Hz the
#: filter's design is singular.
MIN_FORCE_LOWPASS_HZ = 1.0
#: Butterworth order of the low-pass filter.
FORCE_LOWPASS_ORDER = 4
#: Fewest samples in a trajectory's fit window.
DEFAULT_PHOTO_MIN_POINTS = 10
#: Shortest fit window, in periods of the force low-pass (``1 / lowpass_hz``): the
#: low-passed series holds about ``2 f_c T`` independent values over a window ``T``,
#: so two periods give about four. A window shorter than that is a single value of
#: the strongly fluctuating force divided by one v^2: on the paper-scale study's
#: s = 0.5 nose the two runs whose windows were 0.9 ms (of 2 ms periods) read 1.03
#: and 1.36 of their truth and 1.0-2.6 times the other runs' drag, whose windows of
#: 3-11 ms read 0.99-1.04.
DEFAULT_PHOTO_MIN_WINDOW_PERIODS = 2.0
#: The fit window ends below the slowest speed bin in which more than this fraction of
#: the group's time had a grain patch above the calibrated G^2 range. The flag catches
#: only part of the saturated chains (a grain far above the range gives a G^2 back
#: inside it, the saturated grain's), so the threshold is low. Measured on the default
#: study's flat nose at 6 m/s (0.75 mm/px, 20 kHz), per speed band: 0 % of the frames
#: flagged at 2.5-3 m/s (F_z reads 1.00 of the truth), 19 % at 3-3.5 m/s (1.04),
#: 26-47 % at 3.5-6 m/s (0.94 falling to 0.31).
DEFAULT_MAX_OUT_OF_RANGE_FRACTION = 0.1
#: Width of the speed bins in which the flagged fraction is taken [m/s]. A blunt nose
#: decelerates by 100-300 m/s^2 at 2.5-4 m/s, so a bin spans 1-2.5 ms of each run,
#: one or two chain lifetimes (a chain lives about one grain diameter of travel).
#: On the paper-scale study, B0 from 0.25 m/s bins: 7.58 kg/m^2 (world 7.6).
DEFAULT_RANGE_SPEED_BIN_M_S = 0.25
#: A speed bin counts only when the group spent at least this long in it [s] (1 ms,
#: about a chain lifetime at 3-5 m/s): fewer frames give no fraction to speak of.
RANGE_BIN_MIN_DURATION_S = 1.0e-3
#: Tilt grid [rad] on which the model's vertical-to-normal ratio of each half is tabulated
#: (used only for runs without F_z_N); tilts beyond it use its end values.
RATIO_GRID_HALF_RAD = math.radians(60.0)
RATIO_GRID_POINTS = 61
#: Immersion step of the sides' submerged-drag table [m] (0.5 mm, a pixel of the paper's
#: camera; the drag of a side grows by one segment's share per step at most).
IMMERSION_GRID_STEP_M = 5.0e-4


@dataclass
class PhotoDragRun:
    """Photoelastic drag coefficients of one trajectory [kg/m] (NaN when not measured).

    Attributes
    ----------
    h_total_kg_m, h_side_kg_m, h_tip_kg_m : float
        Slopes through the origin of low-passed F_z, sides' vertical part and F_tip
        against v^2.
    h_side_err_kg_m, h_tip_err_kg_m, h_total_err_kg_m : float
        Their standard errors (from the residuals).
    n_points : int
        Samples in the sides' fit window (the tip's when there are no sides).
    n_out_of_range_cut : int
        Samples that were fast enough but left out of that window because the
        sides' forces were above the calibrated range then.
    max_speed_m_s : float
        Fastest speed in that window [m/s].
    tip_n_points, tip_n_out_of_range_cut : int
        The same for the tip's window (0 without a tip).
    tip_max_speed_m_s : float
        Fastest speed in the tip's window [m/s].
    reason : str
        Why nothing was measured (empty when measured).
    pool : dict or None
        For a window too short for a fit of its own but of at least ``min_points``
        samples: its regressors and forces (``side``, ``tip``, ``total``: ``(x, y)``
        arrays or None) and the window length one fit needs (``need``), for
        :func:`photo_drag_group` to pool with the group's other short windows.
    """

    h_total_kg_m: float = math.nan
    h_side_kg_m: float = math.nan
    h_tip_kg_m: float = math.nan
    h_total_err_kg_m: float = math.nan
    h_side_err_kg_m: float = math.nan
    h_tip_err_kg_m: float = math.nan
    n_points: int = 0
    n_out_of_range_cut: int = 0
    max_speed_m_s: float = math.nan
    tip_n_points: int = 0
    tip_n_out_of_range_cut: int = 0
    tip_max_speed_m_s: float = math.nan
    reason: str = ""
    pool: dict | None = None


@dataclass
class PhotoDragGroup:
    """Group means of the photoelastic drag coefficients [kg/m].

    Attributes
    ----------
    h_total_kg_m, h_side_kg_m, h_tip_kg_m : float
        Means over the trajectories that were measured (NaN if none).
    h_total_err_kg_m, h_side_err_kg_m, h_tip_err_kg_m : float
        Standard errors of the means (spread / sqrt(n); the fit's own error for one run).
    n_runs : int
        Trajectories measured.
    n_pooled : int
        Trajectories whose windows were too short for a fit of their own and were
        fitted together, as one more member of the means (0: none).
    """

    h_total_kg_m: float = math.nan
    h_side_kg_m: float = math.nan
    h_tip_kg_m: float = math.nan
    h_total_err_kg_m: float = math.nan
    h_side_err_kg_m: float = math.nan
    h_tip_err_kg_m: float = math.nan
    n_runs: int = 0
    n_pooled: int = 0


def lowpass(t_s: np.ndarray, y: np.ndarray, cutoff_hz: float,
            order: int = FORCE_LOWPASS_ORDER) -> np.ndarray:
    """Zero-phase Butterworth low-pass of a uniformly sampled series.

    Parameters
    ----------
    t_s : ndarray
        Sample times [s] (uniform spacing assumed; the median step is used).
    y : ndarray
        Series; NaNs are filled by linear interpolation first.
    cutoff_hz : float
        Cut-off [Hz]; at or above 0.9 Nyquist, or for series too short for the
        filter, ``y`` is returned unfiltered (interpolated).
    order : int

    Returns
    -------
    ndarray
    """
    y = np.asarray(y, float).copy()
    t_s = np.asarray(t_s, float)
    ok = np.isfinite(y)
    if ok.sum() == 0:
        return y
    if not ok.all():
        idx = np.arange(len(y))
        y = np.interp(idx, idx[ok], y[ok])
    if len(y) < 3:
        return y
    dt = float(np.median(np.diff(t_s)))
    if not (dt > 0):
        return y
    nyquist = 0.5 / dt
    if cutoff_hz >= 0.9 * nyquist:
        return y
    sos = signal.butter(order, cutoff_hz / nyquist, output="sos")
    # sosfiltfilt's default odd-extension padding needs more than 3 * (2 * sections) samples
    if len(y) <= 3 * (2 * len(sos) + 1):
        return y
    return signal.sosfiltfilt(sos, y)


def slope_through_origin(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares slope of ``y = k x`` and its standard error."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    sxx = float(np.dot(x, x))
    if len(x) == 0 or sxx <= 0:
        return math.nan, math.nan
    k = float(np.dot(x, y)) / sxx
    if len(x) < 2:
        return k, math.nan
    resid = y - k * x
    return k, math.sqrt(float(np.dot(resid, resid)) / (len(x) - 1) / sxx)


class SideModel:
    """The collisional model's forces on the two nose halves against tilt, per unit B0 v^2.

    Tabulated once per intruder from :func:`photoimpact.model.collisional_load`
    (none of the ratios depends on B0):

    * the ratio of vertical to normal force of each half, to get the sides'
      vertical force from ``F_left_N``/``F_right_N``;
    * the sides' vertical force at tilt theta relative to theta = 0,
      ``I_sides(theta) / I_sides(0)``: the paper's correction of the vertical force
      for rotation, "recalculating I based on C(x, theta)" (Clark et al. Sec. II C);
    * the same for the part of the sides inside the bed while the nose enters, over
      tilt and immersion: the model core's :class:`photoimpact.model.SubmergedLoad`
      (the table the synthetic world's dynamics read), ``submerged``.
    """

    def __init__(self, geom: IntruderGeometry):
        # the sides' upward force over tilt and the lowest point's immersion (the whole
        # nose from the top of the grid): the entering nose's drag, and the tilt's
        self.submerged = SubmergedLoad.build(
            geom, 1.0, None, tilt_max_rad=RATIO_GRID_HALF_RAD,
            tilt_step_rad=2 * RATIO_GRID_HALF_RAD / (RATIO_GRID_POINTS - 1),
            immersion_step_m=IMMERSION_GRID_STEP_M)
        self.theta = self.submerged.theta_grid
        left, right = [], []
        for th in self.theta:
            load = collisional_load(geom, float(th), b0_kg_m2=1.0, tip=None)
            left.append(load.fz_left_kg_m / load.fn_left_kg_m if load.fn_left_kg_m > 0 else 0.0)
            right.append(load.fz_right_kg_m / load.fn_right_kg_m
                         if load.fn_right_kg_m > 0 else 0.0)
        self.left, self.right = np.array(left), np.array(right)
        vert = self.submerged.fz_left[:, -1] + self.submerged.fz_right[:, -1]   # submerged
        zero = float(np.interp(0.0, self.theta, vert))
        self.relative = vert / zero if zero > 0 else np.ones_like(vert)
        self._zero = zero

    def vertical(self, theta_rad, f_left_N, f_right_N) -> np.ndarray:
        """Upward force of the two halves [N] from their normal forces at tilt ``theta_rad``."""
        th = np.nan_to_num(np.asarray(theta_rad, float))
        return (np.interp(th, self.theta, self.left) * f_left_N
                + np.interp(th, self.theta, self.right) * f_right_N)

    def relative_side_drag(self, theta_rad, immersion_m=None) -> np.ndarray:
        """``I_sides(theta) / I_sides(0)`` of the model (1 at zero tilt).

        With ``immersion_m`` (depth of the lowest point below the bed surface [m],
        one per tilt), only the part of the sides inside the bed counts
        (:meth:`photoimpact.model.SubmergedLoad.side_drag`): the drag of the entering
        nose relative to the whole upright one, 0 at impact, the tilt's ratio once
        the nose is in.
        """
        th = np.nan_to_num(np.asarray(theta_rad, float))
        if immersion_m is None:
            return np.interp(th, self.theta, self.relative)
        if not self._zero > 0:
            return np.ones(np.broadcast(th, np.asarray(immersion_m)).shape)
        return self.submerged.side_drag(th, np.nan_to_num(np.asarray(immersion_m, float))) \
            / self._zero

    def immersion_m(self, z_m, theta_rad) -> np.ndarray:
        """Depth of the lowest point below the bed surface [m] along a trajectory.

        ``z_m`` is the COM's depth below its position at impact (SPEC), when the
        lowest point touched the surface; a tilt moves the lowest point relative to
        the COM (:meth:`photoimpact.geometry.IntruderGeometry.lowest_depth_m`).
        The first sample is taken as the impact's tilt.
        """
        th = np.nan_to_num(np.asarray(theta_rad, float))
        if len(th) == 0:
            return np.zeros(0)
        low = self.submerged.lowest_depth_m(th)
        return np.asarray(z_m, float) + low - low[0]


def photo_drag_run(t_s, z_m, vz_m_s, *, f_z_N=None, f_tip_N=None, f_left_N=None,
                   f_right_N=None, theta_rad=None, side_model: SideModel | None = None,
                   has_tip: bool, z_min_m: float = 0.0, tilt_correction: bool = True,
                   min_speed_m_s: float = PAPER_PHOTO_MIN_SPEED_M_S,
                   lowpass_hz: float = DEFAULT_FORCE_LOWPASS_HZ,
                   min_points: int = DEFAULT_PHOTO_MIN_POINTS,
                   min_window_periods: float = DEFAULT_PHOTO_MIN_WINDOW_PERIODS,
                   side_max_speed_m_s: float = math.inf,
                   tip_max_speed_m_s: float = math.inf,
                   immersion_m=None) -> PhotoDragRun:
    """Photoelastic drag coefficients of one trajectory.

    Parameters
    ----------
    t_s, z_m, vz_m_s : ndarray
        Time [s], depth [m] and downward speed [m/s] of the samples between impact
        and stop.
    f_z_N, f_tip_N, f_left_N, f_right_N : ndarray or None
        Photoelastic forces [N] (SPEC columns); ``None`` when absent.
    theta_rad : ndarray or None
        Tilt [rad], for the sides' vertical force from ``f_left_N``/``f_right_N`` when
        ``f_z_N`` is absent, and for the tilt correction.
    side_model : SideModel or None
        The intruder's model ratios (needed for both).
    has_tip : bool
        The intruder has a tip; otherwise F_tip is taken as 0.
    tilt_correction : bool
        Fit the sides' vertical force against ``v^2 I_sides(theta) / I_sides(0)``
        instead of ``v^2``, so that the slope is the drag of the upright nose, as
        the model's ``B0 I`` (tilts of a few degrees change the vertical force of
        a pointed nose by tens of per cent).
    z_min_m : float
        Only samples deeper than this enter the fit (the window's start: the nose's entry or
        its submersion depth, :func:`photoimpact.fit.compare.photo_from_entry`).
    min_speed_m_s : float
        Only samples faster than this enter the fit.
    lowpass_hz : float
        Cut-off of the zero-phase low-pass applied to the forces before the fit.
    min_points : int
        Fewest samples in the fit window.
    min_window_periods : float
        Shortest fit window, in periods of ``lowpass_hz``
        (:data:`DEFAULT_PHOTO_MIN_WINDOW_PERIODS`); its samples' count is the duration,
        the window being a stretch of the impact (speed, depth and calibrated range
        each cut it at one end).
    side_max_speed_m_s, tip_max_speed_m_s : float
        Only samples slower than this enter the sides' (the tip's) fit: the speed
        above which the group's forces left the calibrated G^2 range
        (:func:`range_speed_limit`; infinite: no limit). The sides' vertical force
        ``F_z - F_tip`` does not depend on the tip's range.
    immersion_m : ndarray or None
        Depth of the lowest point below the bed surface [m] per sample
        (:meth:`SideModel.immersion_m`): the sides' regressor then counts only their
        part inside the bed, ``v^2 I_sides(theta, immersion) / I_sides(0)``, so that
        a window that starts while the nose enters still measures the drag of the
        whole upright nose. None: the nose is taken as submerged.

    Returns
    -------
    PhotoDragRun
    """
    t_s = np.asarray(t_s, float)
    tip = None
    if has_tip and f_tip_N is not None:
        tip = lowpass(t_s, f_tip_N, lowpass_hz)
    elif not has_tip:
        tip = np.zeros_like(t_s)
    total = lowpass(t_s, f_z_N, lowpass_hz) if f_z_N is not None else None
    if total is not None and tip is not None:
        side = total - tip
    elif f_left_N is not None and f_right_N is not None and theta_rad is not None \
            and side_model is not None:
        side = side_model.vertical(theta_rad, lowpass(t_s, f_left_N, lowpass_hz),
                                   lowpass(t_s, f_right_N, lowpass_hz))
        if total is None and tip is not None:
            total = side + tip
    else:
        side = None
    if total is None and side is None and tip is None:
        return PhotoDragRun(reason="no photoelastic force columns")
    window = (np.isfinite(vz_m_s) & (vz_m_s > min_speed_m_s) & np.isfinite(z_m)
              & (z_m >= z_min_m))
    n_fast = int(window.sum())
    vz = np.asarray(vz_m_s, float)

    def in_range(limit_m_s):
        """The window less the speeds at which the forces were above the calibrated range."""
        if not math.isfinite(limit_m_s) or not n_fast:
            return window, 0
        keep = window & (vz < limit_m_s)
        return keep, n_fast - int(keep.sum())

    w_side, cut_side = in_range(side_max_speed_m_s)
    tip_measured = tip is not None and has_tip
    w_tip, cut_tip = in_range(tip_max_speed_m_s) if tip_measured else (window, 0)
    main_w, main_cut = (w_side, cut_side) if side is not None else (w_tip, cut_tip)
    n = int(main_w.sum())
    dt = float(np.median(np.diff(t_s))) if len(t_s) > 1 else math.nan
    # (the duration in samples, rounded up; 1e-9 keeps a whole number of samples whole)
    need = max(int(min_points), int(math.ceil(min_window_periods / (lowpass_hz * dt) - 1e-9))
               if dt > 0 and lowpass_hz > 0 else 0)
    parts = {"side": None, "tip": None, "total": None}
    if side is not None and int(w_side.sum()):
        v2 = vz[w_side] ** 2
        rel = np.ones_like(v2)
        if side_model is not None and (immersion_m is not None or (
                tilt_correction and theta_rad is not None)):
            th = (np.asarray(theta_rad, float)[w_side] if tilt_correction and theta_rad
                  is not None else np.zeros(len(v2)))
            rel = side_model.relative_side_drag(
                th, None if immersion_m is None else np.asarray(immersion_m, float)[w_side])
        parts["side"] = (v2 * rel, side[w_side])
    if tip_measured and int(w_tip.sum()):
        parts["tip"] = (vz[w_tip] ** 2, tip[w_tip])
    if not (side is not None and tip is not None) and total is not None and n:
        parts["total"] = (vz[main_w] ** 2, total[main_w])
    if n < need:
        because = (f"; {main_cut} of the {n_fast} fast samples left out, their forces above "
                   "the calibrated G2 range" if main_cut else "")
        pool = dict(parts, need=need) if n >= int(min_points) else None
        return PhotoDragRun(n_points=n, n_out_of_range_cut=main_cut, pool=pool, reason=(
            f"only {n} samples faster than {min_speed_m_s:g} m/s deep enough "
            f"(z > {z_min_m:.3g} m), need {need} ({min_window_periods:g} periods of the "
            f"{lowpass_hz:g} Hz low-pass, at least {min_points}){because}"))
    out = PhotoDragRun(n_points=n, n_out_of_range_cut=main_cut,
                       max_speed_m_s=float(vz[main_w].max()))
    if parts["side"] is not None:
        out.h_side_kg_m, out.h_side_err_kg_m = slope_through_origin(*parts["side"])
    if tip is not None:
        if not has_tip:
            out.h_tip_kg_m, out.h_tip_err_kg_m = 0.0, 0.0
        else:
            out.tip_n_points, out.tip_n_out_of_range_cut = int(w_tip.sum()), cut_tip
            if out.tip_n_points >= need:
                out.tip_max_speed_m_s = float(vz[w_tip].max())
                out.h_tip_kg_m, out.h_tip_err_kg_m = slope_through_origin(*parts["tip"])
    if side is not None and tip is not None:
        # the whole nose of the upright intruder: the two parts' sum
        out.h_total_kg_m = out.h_side_kg_m + out.h_tip_kg_m
        out.h_total_err_kg_m = math.hypot(out.h_side_err_kg_m, out.h_tip_err_kg_m)
    elif parts["total"] is not None:
        out.h_total_kg_m, out.h_total_err_kg_m = slope_through_origin(*parts["total"])
    return out


def range_speed_limit(speeds_m_s, out_of_range, durations_s, *,
                      min_speed_m_s: float = PAPER_PHOTO_MIN_SPEED_M_S,
                      bin_m_s: float = DEFAULT_RANGE_SPEED_BIN_M_S,
                      max_fraction: float = DEFAULT_MAX_OUT_OF_RANGE_FRACTION,
                      min_duration_s: float = RANGE_BIN_MIN_DURATION_S) -> float:
    """The speed above which a group's forces left the calibrated G^2 range.

    The samples of all the group's runs (fast enough, nose submerged) are pooled in
    speed bins of ``bin_m_s`` from ``min_speed_m_s`` up; the limit is the lower edge
    of the slowest bin in which more than ``max_fraction`` of the time was flagged.
    The flags rise with the expected force, ``h v^2``; a limit on speed drawn from
    many runs hardly depends on any one run's fluctuations, so the window it cuts
    keeps each run's forces as they came.

    Parameters
    ----------
    speeds_m_s : ndarray
        Downward speed of each pooled sample [m/s].
    out_of_range : ndarray of bool
        The sample had a grain patch above the calibrated range.
    durations_s : ndarray
        Time each sample stands for (its run's frame interval) [s].
    min_speed_m_s, bin_m_s, max_fraction : float
        Start and width of the bins [m/s], and the largest tolerated flagged fraction.
    min_duration_s : float
        Bins with less time than this are skipped.

    Returns
    -------
    float
        The limit [m/s]; infinite when no bin exceeds the fraction.
    """
    v = np.asarray(speeds_m_s, float)
    flags = np.asarray(out_of_range, bool)
    dt = np.broadcast_to(np.asarray(durations_s, float), v.shape)
    ok = np.isfinite(v) & (v > min_speed_m_s) & np.isfinite(dt)
    if not (ok & flags).any() or not bin_m_s > 0:
        return math.inf
    k = np.floor((v[ok] - min_speed_m_s) / bin_m_s).astype(np.int64)
    time = np.bincount(k, weights=dt[ok])
    flagged = np.bincount(k, weights=dt[ok] * flags[ok], minlength=len(time))
    with np.errstate(invalid="ignore", divide="ignore"):
        over = (time >= min_duration_s) & (flagged > max_fraction * time)
    if not over.any():
        return math.inf
    return float(min_speed_m_s + bin_m_s * np.flatnonzero(over)[0])


def _mean_err(values: list[float], errors: list[float]) -> tuple[float, float]:
    v = np.array([x for x in values if math.isfinite(x)])
    e = np.array([y for x, y in zip(values, errors) if math.isfinite(x)])
    if len(v) == 0:
        return math.nan, math.nan
    if len(v) == 1:
        return float(v[0]), float(e[0])
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(len(v)))


def _short_windows(runs: list[PhotoDragRun]) -> list[PhotoDragRun]:
    """The runs left out for a window too short of their own that can be pooled."""
    return [r for r in runs if r.reason and r.pool]


def pooled_run(runs: list[PhotoDragRun]) -> PhotoDragRun | None:
    """One fit through the origin of the short windows of several trajectories together.

    A window shorter than :data:`DEFAULT_PHOTO_MIN_WINDOW_PERIODS` holds too few
    independent values of the fluctuating force for a slope of its own, but windows of
    different impacts are independent: together, as long as one fit needs, they are one
    more member of the group's mean. On the paper-scale study's flat nose the group's
    window (2.5-2.75 m/s, where its forces stay in the calibrated range, below the h0
    plateau's start) leaves 96-149 samples to each run against the 160 one fit needs, and
    its sides' drag came from one or three runs as that start moved by one bin.

    Returns
    -------
    PhotoDragRun or None
        None unless at least two trajectories pooled reach the window one fit needs.
    """
    short = _short_windows(runs)
    if len(short) < 2:
        return None
    need = max(r.pool["need"] for r in short)

    def fit(part):
        xs = [r.pool[part] for r in short if r.pool.get(part) is not None]
        if len(xs) < 2 or sum(len(x) for x, _ in xs) < need:
            return math.nan, math.nan
        return slope_through_origin(np.concatenate([x for x, _ in xs]),
                                    np.concatenate([y for _, y in xs]))

    out = PhotoDragRun(n_points=sum(r.n_points for r in short))
    out.h_side_kg_m, out.h_side_err_kg_m = fit("side")
    out.h_tip_kg_m, out.h_tip_err_kg_m = fit("tip")
    if math.isfinite(out.h_side_kg_m) and math.isfinite(out.h_tip_kg_m):
        out.h_total_kg_m = out.h_side_kg_m + out.h_tip_kg_m
        out.h_total_err_kg_m = math.hypot(out.h_side_err_kg_m, out.h_tip_err_kg_m)
    else:
        out.h_total_kg_m, out.h_total_err_kg_m = fit("total")
    if not any(math.isfinite(v) for v in (out.h_side_kg_m, out.h_tip_kg_m, out.h_total_kg_m)):
        return None
    return out


def photo_drag_group(runs: list[PhotoDragRun]) -> PhotoDragGroup:
    """Average the per-trajectory coefficients of a group (plain mean, as the paper does),
    the short windows' pooled fit (:func:`pooled_run`) counting as one more member."""
    measured = [r for r in runs if not r.reason]
    pooled = pooled_run(runs)
    members = measured + ([pooled] if pooled is not None else [])
    g = PhotoDragGroup(n_runs=len(measured),
                       n_pooled=len(_short_windows(runs)) if pooled is not None else 0)
    g.h_total_kg_m, g.h_total_err_kg_m = _mean_err([r.h_total_kg_m for r in members],
                                                   [r.h_total_err_kg_m for r in members])
    g.h_side_kg_m, g.h_side_err_kg_m = _mean_err([r.h_side_kg_m for r in members],
                                                 [r.h_side_err_kg_m for r in members])
    g.h_tip_kg_m, g.h_tip_err_kg_m = _mean_err([r.h_tip_kg_m for r in members],
                                               [r.h_tip_err_kg_m for r in members])
    return g
