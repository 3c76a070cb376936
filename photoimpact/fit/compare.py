"""From many processed trajectories to the measured constants and the model comparison.

:func:`fit_runs` does the whole analysis of ``photoimpact fit``:

1. group the runs by intruder;
2. per group, the force law f(z), h(z), h0 (:mod:`.forcelaw`) and the
   photoelastic drag of the nose, its sides and its tip (:mod:`.photodrag`);
3. across groups, the model constants *measured*: B0 from h0 against the shape
   factor I through the origin (the sides' photoelastic drag for triangles with a
   tip, the whole h0 for noses without one, as Clark et al. Fig. 9b takes the
   smooth noses: :func:`b0_input`), and the tip law
   ``h_tip = a (1 - exp(-b s))`` fitted to the tip drag;
4. per group, the model with those constants (:func:`photoimpact.model.predict`):
   h0, Gamma, and lambda+ from the *measured* h0 and the model's Gamma — no free
   parameter;
5. per trajectory, lambda+ from ln|theta| against z (:mod:`.rotation`: the paper's
   two-mode solution with lambda- = h0/m - lambda+, from a grain past impact to
   where the paper's error estimate, computed from the measured h0, f(z) and the
   model's Gamma, passes its cut); :func:`fit_run_rotation` is that fit for any
   tilt series with the group's inputs (the study applies it to the truth).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import OptimizeWarning, curve_fit

from ..model import (PAPER_TIP_B, ModelParameters, TipLaw, lambda_roots, predict,
                     shape_factor_exact)
from .forcelaw import (DEFAULT_BIN_WIDTH_M, DEFAULT_H0_MARGIN_GRAINS, DEFAULT_MIN_BIN_COVERAGE,
                       DEFAULT_MIN_TRAJECTORIES, DEFAULT_MIN_V2_RANGE_M2_S2, ForceLaw,
                       TrajectorySamples, entry_overshoot, fit_force_law)
from .io import Group, Run, group_runs
from .photodrag import (DEFAULT_FORCE_LOWPASS_HZ, DEFAULT_MAX_OUT_OF_RANGE_FRACTION,
                        DEFAULT_PHOTO_MIN_POINTS, DEFAULT_PHOTO_MIN_WINDOW_PERIODS,
                        DEFAULT_RANGE_SPEED_BIN_M_S, PAPER_PHOTO_MIN_SPEED_M_S, PhotoDragGroup,
                        PhotoDragRun, SideModel, photo_drag_group, photo_drag_run,
                        range_speed_limit)
from .rotation import RotationFit, RotationParams, fit_rotation, group_lambda

#: Fewest tip groups for fitting both a and b of the tip law; with fewer, b is fixed to
#: the paper's value (two parameters from two points leave no error estimate).
MIN_TIP_GROUPS_FREE_B = 3
#: The rotation fit starts this many grain diameters below impact: the paper's fits
#: of ln|theta| against z (Fig. 10) run from the entry, and the two-mode fit
#: (:mod:`.rotation`) carries the decaying mode, so the window does not wait for the
#: nose to be submerged; one grain leaves out the first contact, where the tilt is
#: still its value at impact.
DEFAULT_ROTATION_START_GRAINS = 1.0
#: The photoelastic fits of a nose whose h(z) rises onto its plateau start this many
#: grain diameters below impact: the first layer of grains has been met, and the
#: sides' part inside the bed is counted from there (FitParams.photo_from_entry).
DEFAULT_PHOTO_ENTRY_GRAINS = 1.0


@dataclass(frozen=True)
class FitParams:
    """Parameters of the fit (defaults documented in the modules that use them).

    Attributes
    ----------
    bin_width_m, min_trajectories, min_v2_range_m2_s2, min_coverage : see
        :func:`.forcelaw.fit_force_law`.
    h0_margin_grains : float
        h0 plateau (and the photoelastic fits of a nose whose h(z) overshoots it)
        start at the nose's submersion depth plus this many grain diameters.
    photo_from_entry : bool
        Fit the photoelastic drag of a nose whose h(z) rises onto its plateau from
        ``photo_entry_grains`` below impact on, the sides' regressor counting their
        part inside the bed (:func:`photo_from_entry`); False: from the plateau.
    photo_entry_grains : float
        Depth below impact [grain diameters] where those fits start.
    photo_min_speed_m_s, lowpass_hz, photo_min_points, photo_min_window_periods,
    tilt_correction : see :func:`.photodrag.photo_drag_run`.
    photo_max_out_of_range, photo_range_speed_bin_m_s : see
        :func:`.photodrag.range_speed_limit`.
    rotation : RotationParams
    rotation_start_grains : float
        The rotation fit window starts this many grain diameters below impact.
    """

    bin_width_m: float = DEFAULT_BIN_WIDTH_M
    min_trajectories: int = DEFAULT_MIN_TRAJECTORIES
    min_v2_range_m2_s2: float = DEFAULT_MIN_V2_RANGE_M2_S2
    min_coverage: float = DEFAULT_MIN_BIN_COVERAGE
    h0_margin_grains: float = DEFAULT_H0_MARGIN_GRAINS
    photo_min_speed_m_s: float = PAPER_PHOTO_MIN_SPEED_M_S
    lowpass_hz: float = DEFAULT_FORCE_LOWPASS_HZ
    photo_min_points: int = DEFAULT_PHOTO_MIN_POINTS
    photo_min_window_periods: float = DEFAULT_PHOTO_MIN_WINDOW_PERIODS
    photo_max_out_of_range: float = DEFAULT_MAX_OUT_OF_RANGE_FRACTION
    photo_range_speed_bin_m_s: float = DEFAULT_RANGE_SPEED_BIN_M_S
    tilt_correction: bool = True
    photo_from_entry: bool = True
    photo_entry_grains: float = DEFAULT_PHOTO_ENTRY_GRAINS
    rotation: RotationParams = RotationParams()
    rotation_start_grains: float = DEFAULT_ROTATION_START_GRAINS


@dataclass
class B0Fit:
    """B0 from h0 against I through the origin.

    Attributes
    ----------
    value, stderr : float
        B0 [kg/m^2] and its standard error (NaN when no group qualifies).
    n_groups : int
    groups : list of str
        Names of the groups used.
    """

    value: float = math.nan
    stderr: float = math.nan
    n_groups: int = 0
    groups: list = field(default_factory=list)


@dataclass
class TipFit:
    """The tip law ``h_tip = a (1 - exp(-b s))`` fitted to the groups' tip drag.

    Attributes
    ----------
    a, b : float
        [kg/m] and [-].
    a_stderr, b_stderr : float
        Standard errors (``b_stderr`` NaN when ``b`` was fixed).
    b_fixed : bool
        True when ``b`` was fixed to the paper's 2.
    n_groups : int
    """

    a: float
    b: float
    a_stderr: float
    b_stderr: float
    b_fixed: bool
    n_groups: int

    @property
    def law(self) -> TipLaw:
        return TipLaw(a_kg_m=self.a, b=self.b)


@dataclass
class GroupResult:
    """Everything measured and predicted for one intruder.

    Attributes
    ----------
    group : Group
    I_m : float
        Shape factor (closed form) [m].
    z_submerged_m : float
        Depth at which the nose is submerged [m] (tip-to-junction height).
    force_law : ForceLaw
    photo_runs : dict of str to PhotoDragRun
    photo : PhotoDragGroup
    b0_input_kg_m, b0_input_err_kg_m : float
        The drag used for B0 (sides' photoelastic drag for triangles, h0 for smooth
        noses) and its error; NaN when the group cannot enter the B0 fit.
    b0_input_source : str
    model : dict
        :func:`photoimpact.model.predict` with the measured constants (empty when B0
        was not measured).
    lambda_model_per_m, lambda_model_no_tip_per_m : float
        lambda+ from the measured h0 (the model's h0 if not measured) and the model's
        Gamma; and without the tip's collisions, from that h0 less the model's tip drag
        (the measured tip law's) and the model's Gamma without tip (for a nose without a
        tip the two are the same).
    gamma_for_rotation : float or None
        Gamma [1/m^2] of the rotation fits' error estimate (the model's with the
        measured constants; None: implied by each trajectory's first fit).
    rotation : dict of str to RotationFit
    lambda_plus_per_m, lambda_plus_err_per_m, lambda_plus_spread_per_m : float
    n_lambda : int
    cluster_size_mean : float
    messages : list of str
    """

    group: Group
    I_m: float
    z_submerged_m: float
    force_law: ForceLaw
    photo_runs: dict
    photo: PhotoDragGroup
    b0_input_kg_m: float = math.nan
    b0_input_err_kg_m: float = math.nan
    b0_input_source: str = ""
    model: dict = field(default_factory=dict)
    lambda_model_per_m: float = math.nan
    lambda_model_no_tip_per_m: float = math.nan
    gamma_for_rotation: float | None = None
    rotation: dict = field(default_factory=dict)
    lambda_plus_per_m: float = math.nan
    lambda_plus_err_per_m: float = math.nan
    lambda_plus_spread_per_m: float = math.nan
    n_lambda: int = 0
    cluster_size_mean: float = math.nan
    messages: list = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.group.name


@dataclass
class FitResult:
    """The result of :func:`fit_runs`.

    Attributes
    ----------
    groups : list of GroupResult
    b0 : B0Fit
    tip : TipFit or None
        ``None`` when no group has a tip (or no tip drag was measured).
    params : FitParams
    messages : list of str
        Study-wide notes (what was fixed, what could not be measured).
    kinematic : tuple of (B0Fit, TipFit or None) or None
        Cross-check from the trajectories alone: B0 and the tip law fitted jointly to
        the groups' h0 = B0 I + a (1 - exp(-b s)) (:func:`fit_h0_decomposition`),
        independent of the photoelastic calibration; ``None`` with too few groups.
    """

    groups: list
    b0: B0Fit
    tip: TipFit | None
    params: FitParams
    messages: list = field(default_factory=list)
    kinematic: tuple | None = None


# ---------------------------------------------------------------------------
# pieces

def submerged_depth_m(group: Group) -> float:
    """COM depth at which the nose is just submerged [m]: lowest point to the junction."""
    g = group.geometry
    return float(g.tip_body[1] - g.junction_body[1])


def _moving_columns(run: Run, names) -> dict:
    m = run.moving()
    return {n: (run.columns[n][m] if n in run.columns else None) for n in names}


def group_force_law(group: Group, params: FitParams) -> ForceLaw:
    """f(z), h(z) and h0 of one group (see :func:`.forcelaw.fit_force_law`)."""
    samples = []
    for run in group.runs:
        c = _moving_columns(run, ("z_m", "vz_m_s", "az_m_s2"))
        samples.append(TrajectorySamples(c["z_m"], c["vz_m_s"], c["az_m_s2"]))
    z_plateau = submerged_depth_m(group) + params.h0_margin_grains * group.grain_diameter_m
    return fit_force_law(samples, group.mass_kg, group.gravity_m_s2,
                         bin_width_m=params.bin_width_m,
                         min_trajectories=params.min_trajectories,
                         min_v2_range_m2_s2=params.min_v2_range_m2_s2,
                         min_coverage=params.min_coverage, z_plateau_m=z_plateau)


def photo_from_entry(group: Group, params: FitParams, law: ForceLaw | None) -> bool:
    """Whether the group's photoelastic fits start while the nose enters the bed.

    They do when h(z) rises onto its plateau (:func:`.forcelaw.entry_overshoot`
    false): the sides' drag then grows with their part inside the bed, which the
    regressor counts (``immersion_m`` of :func:`.photodrag.photo_drag_run`). A nose
    whose h(z) starts above h0 (a blunt nose's impact transient, which the chains
    carry too) is fitted from the plateau on, and so is one without a force law.
    """
    z_entry = submerged_depth_m(group) + params.h0_margin_grains * group.grain_diameter_m
    return (params.photo_from_entry and law is not None and len(law.z_m) > 0
            and not entry_overshoot(law, z_entry))


def _photo_z_min(group: Group, params: FitParams, law: ForceLaw | None) -> float:
    """Where the photoelastic fit window starts: ``photo_entry_grains`` below impact
    when the fits start at the entry (:func:`photo_from_entry`), else the h0
    plateau's start (``law``), at least the nose's submersion depth plus the margin."""
    if photo_from_entry(group, params, law):
        return params.photo_entry_grains * group.grain_diameter_m
    z_min = submerged_depth_m(group) + params.h0_margin_grains * group.grain_diameter_m
    if law is not None and math.isfinite(law.z_plateau_m):
        z_min = max(z_min, law.z_plateau_m)    # the forces carry h's transient too
    return z_min


def _photo_columns(group: Group) -> dict:
    return {run.name: _moving_columns(run, ("t_s", "z_m", "vz_m_s", "theta_rad", "F_z_N",
                                            "F_tip_N", "F_left_N", "F_right_N"))
            for run in group.runs}


def photo_speed_limits(group: Group, params: FitParams, law: ForceLaw | None = None,
                       cols: dict | None = None) -> dict:
    """The speeds [m/s] below which the group's sides' and tip's forces stayed within the
    calibrated G2 range (``run.json``'s ``force_out_of_range_frames`` of all the runs
    that measured forces, pooled by speed: :func:`.photodrag.range_speed_limit`).

    Returns
    -------
    dict
        ``{"side": limit, "tip": limit}``; infinite where nothing was out of range.
    """
    z_min = _photo_z_min(group, params, law)
    cols = _photo_columns(group) if cols is None else cols
    pooled = []                    # per run that measured forces: (run, submerged, v, dt)
    for run in group.runs:
        if not (run.has("F_z_N") or run.has("F_left_N", "F_right_N") or run.has("F_tip_N")):
            continue                    # no forces measured: no flags to pool
        c = cols[run.name]
        deep = np.isfinite(c["z_m"]) & (c["z_m"] >= z_min)
        step = np.diff(c["t_s"])
        dt = float(np.median(step)) if len(step) else np.nan
        pooled.append((run, deep, c["vz_m_s"][deep], np.full(int(deep.sum()), dt)))
    v = np.concatenate([np.zeros(0)] + [p[2] for p in pooled])
    dt = np.concatenate([np.zeros(0)] + [p[3] for p in pooled])
    limits = {}
    for part, sections in (("side", ("left", "right")), ("tip", ("tip",))):
        flags = np.concatenate([np.zeros(0, bool)] + [
            run.out_of_range(sections)[run.moving()][deep] for run, deep, _, _ in pooled])
        limits[part] = range_speed_limit(
            v, flags, dt, min_speed_m_s=params.photo_min_speed_m_s,
            bin_m_s=params.photo_range_speed_bin_m_s, max_fraction=params.photo_max_out_of_range)
    return limits


def group_photo_drag(group: Group, params: FitParams, law: ForceLaw | None = None,
                     limits: dict | None = None) -> dict:
    """Per-run photoelastic drag of one group (runs without force columns are noted).

    The fit window starts one grain below impact, the sides' submerged part counted,
    where h(z) rises onto its plateau, else where the force law's h0 plateau starts
    (``law``), at least at the nose's submersion depth plus the margin
    (:func:`photo_from_entry`), and keeps below the speed
    at which the group's forces left the calibrated G2 range, for the sides and the
    tip each (``limits``, default :func:`photo_speed_limits`).
    """
    out = {}
    z_min = _photo_z_min(group, params, law)
    side_model = SideModel(group.geometry)
    cols = _photo_columns(group)
    if limits is None:
        limits = photo_speed_limits(group, params, law, cols)
    for run in group.runs:
        c = cols[run.name]
        present = {k: (v if (v is not None and np.isfinite(v).any()) else None)
                   for k, v in c.items()}
        immersion = (side_model.immersion_m(c["z_m"], c["theta_rad"])
                     if c["z_m"] is not None and c["theta_rad"] is not None else None)
        out[run.name] = photo_drag_run(
            c["t_s"], c["z_m"], c["vz_m_s"], f_z_N=present["F_z_N"],
            f_tip_N=present["F_tip_N"], f_left_N=present["F_left_N"],
            f_right_N=present["F_right_N"], theta_rad=c["theta_rad"], side_model=side_model,
            has_tip=group.intruder.has_tip, z_min_m=z_min, tilt_correction=params.tilt_correction,
            min_speed_m_s=params.photo_min_speed_m_s, lowpass_hz=params.lowpass_hz,
            min_points=params.photo_min_points,
            min_window_periods=params.photo_min_window_periods,
            side_max_speed_m_s=limits["side"], tip_max_speed_m_s=limits["tip"],
            immersion_m=immersion)
    return out


def fit_run_rotation(res: GroupResult, params: FitParams, t_s, z_m, theta_rad, vz_m_s, *,
                     v0_m_s: float, gravity_m_s2: float) -> RotationFit:
    """lambda+ of one trajectory with its group's measured inputs (h0, f(z), Gamma).

    The same call on the true tilt of a synthetic run gives the growth rate the
    trajectory realised, measured the same way (the study's check).

    Parameters
    ----------
    res : GroupResult
        The group, after its force law and model (``gamma_for_rotation``) are set.
    params : FitParams
    t_s, z_m, theta_rad, vz_m_s : ndarray
        Samples from impact to stop.
    v0_m_s, gravity_m_s2 : float

    Returns
    -------
    RotationFit
    """
    g = res.group
    law = res.force_law
    f_n = law.f_of_z(z_m) if len(law.z_m) else None
    return fit_rotation(t_s, z_m, theta_rad, vz_m_s, v0_m_s=v0_m_s, params=params.rotation,
                        h0_kg_m=law.h0_kg_m, mass_kg=g.mass_kg, gravity_m_s2=gravity_m_s2,
                        gamma_per_m2=res.gamma_for_rotation, f_N=f_n,
                        z_min_m=params.rotation_start_grains * g.grain_diameter_m)


def b0_input(res: GroupResult) -> tuple[float, float, str]:
    """The drag that enters the B0 fit for a group, its error and where it comes from.

    A nose without a tip (the smooth noses, as in Clark et al. Fig. 9b, and the
    flat-bottomed triangle s = 0): h0 from the trajectories, all of which is
    collisional drag on smooth surfaces, ``B0 I``. A triangle with a tip: the
    sides' photoelastic drag, the tip excluded (its drag is not ``B0 I``); a
    flat-bottomed triangle without an h0 falls back to its photoelastic sides.
    h0 is the better measurement of the two where both mean ``B0 I``: its stated
    errors are 0.1-0.7 %, where the photoelastic drag of one run, a few
    milliseconds of fluctuating collisions, scatters by 10-30 %. On the
    paper-scale study's flat nose the photoelastic route gave 0.671 kg/m (three
    runs), h0 0.736, the world 0.733.
    """
    it = res.group.intruder
    h0_ok = math.isfinite(res.force_law.h0_kg_m)
    if not it.has_tip and h0_ok:
        return res.force_law.h0_kg_m, res.force_law.h0_err_kg_m, "h0"
    if it.shape == "triangle" and math.isfinite(res.photo.h_side_kg_m):
        return res.photo.h_side_kg_m, res.photo.h_side_err_kg_m, "h_side_photo"
    return math.nan, math.nan, ""


def fit_b0(I_m, h_kg_m, h_err_kg_m) -> tuple[float, float]:
    """B0 from ``h = B0 I`` through the origin (ordinary least squares, as the paper).

    Parameters
    ----------
    I_m, h_kg_m, h_err_kg_m : array_like
        Shape factors [m], drag coefficients [kg/m] and their errors (NaN if unknown).

    Returns
    -------
    b0, stderr : float
        The error is the larger of the residual scatter's and the one propagated
        from the groups' own errors (the only one for a single group).
    """
    x = np.asarray(I_m, float)
    y = np.asarray(h_kg_m, float)
    e = np.asarray(h_err_kg_m, float)
    sxx = float(np.dot(x, x))
    b0 = float(np.dot(x, y)) / sxx
    propagated = math.sqrt(float(np.dot(x * x, e * e))) / sxx if np.all(np.isfinite(e)) \
        else math.nan
    if len(x) > 1:
        resid = y - b0 * x
        scatter = math.sqrt(float(np.dot(resid, resid)) / (len(x) - 1) / sxx)
        err = scatter if not math.isfinite(propagated) else max(scatter, propagated)
    else:
        err = propagated
    return b0, err


def _curve_fit(model, x, y, p0, sigma, bounds=(-np.inf, np.inf)):
    """``scipy.optimize.curve_fit`` with errors that are not smaller than the data's.

    With known ``sigma`` the standard errors are the larger of the ones from the
    given errors (``absolute_sigma=True``) and the ones scaled by the residual
    scatter (Birge ratio); few points (one degree of freedom) can fit by chance
    far better than their errors allow, which must not shrink the parameters'
    errors. Without ``sigma``, the residual scatter alone.
    """
    p, cov = curve_fit(model, x, y, p0=p0, sigma=sigma, absolute_sigma=sigma is not None,
                       bounds=bounds)
    err = np.sqrt(np.diag(cov))
    if sigma is not None:
        dof = len(y) - len(p)
        if dof > 0:
            chi2 = float(np.sum(((y - model(x, *p)) / sigma) ** 2))
            err = err * max(1.0, math.sqrt(chi2 / dof))
    return p, err


def _tip_model(s, a, b):
    return a * -np.expm1(-b * s)


#: Relative error assumed for each group's tip drag when none is known (only used to
#: judge whether the tip law's rate b is determined by the data).
TIP_RELATIVE_ERROR_WITHOUT_SIGMA = 0.05


def _b_identified(s, a, b, sigma) -> bool:
    """True when the data determine the tip law's rate ``b`` to better than itself.

    The fit's sensitivity to ``b`` is ``d h_tip / d b = a s exp(-b s)``; when the
    groups' slopes all lie where the law has saturated (``b s >> 1``) a change of
    ``b`` by its own size moves no point by more than its error, and curve_fit's
    covariance (a linearisation at that flat spot) cannot be trusted.
    """
    scale = (sigma if sigma is not None else
             np.full(len(s), max(abs(a), 1e-12) * TIP_RELATIVE_ERROR_WITHOUT_SIGMA))
    jac = a * s * np.exp(-b * s)
    return bool(b * np.sqrt(np.sum((jac / scale) ** 2)) >= 1.0)


def fit_tip_law(slopes, h_tip_kg_m, h_tip_err_kg_m) -> tuple[TipFit, str]:
    """Fit ``h_tip = a (1 - exp(-b s))`` to the tip drag of the groups with a tip.

    With fewer than :data:`MIN_TIP_GROUPS_FREE_B` groups, or when the two-parameter
    fit does not converge, ``b`` is fixed to the paper's 2 and only ``a`` is fitted.

    Parameters
    ----------
    slopes, h_tip_kg_m, h_tip_err_kg_m : array_like
        Slopes s, tip drag [kg/m] and its errors (NaN if unknown) per group.

    Returns
    -------
    TipFit, str
        The fit and a note (empty, or why b was fixed).
    """
    s = np.asarray(slopes, float)
    h = np.asarray(h_tip_kg_m, float)
    e = np.asarray(h_tip_err_kg_m, float)
    sigma = e if (np.all(np.isfinite(e)) and np.all(e > 0)) else None
    n = len(s)
    note = ""
    if n >= MIN_TIP_GROUPS_FREE_B:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error", OptimizeWarning)
                p, errs = _curve_fit(_tip_model, s, h, (max(float(h.max()), 1e-6), PAPER_TIP_B),
                                     sigma, bounds=([0.0, 0.0], [np.inf, np.inf]))
            if (np.all(np.isfinite(p)) and np.all(np.isfinite(errs))
                    and _b_identified(s, p[0], p[1], sigma)):
                return TipFit(float(p[0]), float(p[1]), float(errs[0]), float(errs[1]),
                              False, n), note
            note = ("the two-parameter tip fit is undetermined (the tips' drag does not "
                    "reach the rising part of the law)")
        except (RuntimeError, ValueError, OptimizeWarning) as exc:
            note = f"the two-parameter tip fit failed ({str(exc).splitlines()[0]})"
    else:
        note = f"only {n} group(s) with a tip"
    note += f": b fixed to the paper's {PAPER_TIP_B:g}, a fitted alone"
    b = PAPER_TIP_B
    basis = -np.expm1(-b * s)
    if n == 1:
        a = float(h[0] / basis[0])
        a_err = float(e[0] / basis[0]) if math.isfinite(e[0]) else math.nan
    else:
        p, errs = _curve_fit(lambda x, a_: _tip_model(x, a_, b), s, h, (float(h.mean()),),
                             sigma)
        a, a_err = float(p[0]), float(errs[0])
    return TipFit(a, b, a_err, math.nan, True, n), note


def fit_h0_decomposition(I_m, slopes, has_tip, h0_kg_m, h0_err_kg_m
                         ) -> tuple[B0Fit, TipFit | None] | None:
    """B0 and the tip law from the trajectories' h0 alone: ``h0 = B0 I + a (1 - e^(-b s))``.

    A cross-check of the photoelastic split that needs no force calibration: the
    groups without a tip fix B0, those with one add the tip law. ``b`` is free
    with at least :data:`MIN_TIP_GROUPS_FREE_B` tip groups and two more groups
    than parameters, otherwise fixed to the paper's 2.

    Parameters
    ----------
    I_m, slopes, h0_kg_m, h0_err_kg_m : array_like
        Per group: shape factor [m], slope (0 for smooth noses), h0 and its error.
    has_tip : array_like of bool

    Returns
    -------
    (B0Fit, TipFit or None) or None
        ``None`` when the groups cannot determine the parameters.
    """
    x = np.asarray(I_m, float)
    s = np.asarray(slopes, float)
    tipped = np.asarray(has_tip, bool)
    y = np.asarray(h0_kg_m, float)
    e = np.asarray(h0_err_kg_m, float)
    sigma = e if (np.all(np.isfinite(e)) and np.all(e > 0)) else None
    n, n_tip = len(x), int(tipped.sum())
    if n_tip == 0:
        if n < 1:
            return None
        b0, err = fit_b0(x, y, e)
        return B0Fit(b0, err, n), None
    free_b = n_tip >= MIN_TIP_GROUPS_FREE_B and n >= 5
    n_par = 3 if free_b else 2
    if n < n_par + 1:
        return None

    def model(_, b0, a, b=PAPER_TIP_B):
        return b0 * x + np.where(tipped, a * -np.expm1(-b * s), 0.0)

    p0 = [float(np.median(y / x)), 0.2] + ([PAPER_TIP_B] if free_b else [])
    bounds = ([0.0, 0.0] + ([0.0] if free_b else []), [np.inf] * n_par)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", OptimizeWarning)
            p, err = _curve_fit(model, x, y, p0, sigma, bounds=bounds)
    except (RuntimeError, ValueError, OptimizeWarning):
        return None
    if not np.all(np.isfinite(err)):
        return None
    b = float(p[2]) if free_b else PAPER_TIP_B
    b_err = float(err[2]) if free_b else math.nan
    return (B0Fit(float(p[0]), float(err[0]), n),
            TipFit(float(p[1]), b, float(err[1]), b_err, not free_b, n_tip))


# ---------------------------------------------------------------------------
# the whole analysis

def fit_runs(runs: list[Run], params: FitParams = FitParams()) -> FitResult:
    """Fit the force law, the drag coefficients and the rotation over many runs.

    Parameters
    ----------
    runs : list of Run
        Usable runs (see :func:`.io.load_runs`); they are grouped by intruder.
    params : FitParams

    Returns
    -------
    FitResult
    """
    groups = group_runs(runs)
    results: list[GroupResult] = []
    messages: list[str] = []
    for g in groups:
        law = group_force_law(g, params)
        limits = photo_speed_limits(g, params, law)
        photo_runs = group_photo_drag(g, params, law, limits)
        res = GroupResult(group=g, I_m=shape_factor_exact(g.geometry),
                          z_submerged_m=submerged_depth_m(g), force_law=law,
                          photo_runs=photo_runs, photo=photo_drag_group(list(photo_runs.values())))
        res.messages.extend(law.messages)
        if photo_from_entry(g, params, law):
            res.messages.append(
                f"photoelastic drag: fitted from z = {_photo_z_min(g, params, law):.3g} m "
                "(h(z) rises onto its plateau: the sides' regressor counts their part inside "
                "the bed)")
        for part, name in (("side", "sides"), ("tip", "tip")):
            if math.isfinite(limits[part]) and (part == "side" or g.intruder.has_tip):
                res.messages.append(
                    f"photoelastic drag of the {name}: fitted below {limits[part]:.2f} m/s; "
                    f"faster, more than {100 * params.photo_max_out_of_range:g} % of the "
                    f"group's time had a grain patch above the calibrated G2 range")
        unmeasured = {name: r.reason for name, r in photo_runs.items() if r.reason}
        if unmeasured:
            reasons = sorted(set(unmeasured.values()))
            res.messages.append(f"photoelastic drag not measured for {len(unmeasured)} of "
                                f"{len(photo_runs)} run(s): " + "; ".join(reasons))
        if res.photo.n_pooled:
            res.messages.append(
                f"photoelastic drag: the short windows of {res.photo.n_pooled} run(s) fitted "
                "together, one more member of the group's mean")
        sizes = []
        for run in g.runs:
            if "cluster_size" in run.columns:
                cs = run.columns["cluster_size"][run.moving()]
                cs = cs[np.isfinite(cs)]
                if len(cs):
                    sizes.append(float(cs.mean()))
        res.cluster_size_mean = float(np.mean(sizes)) if sizes else math.nan
        res.b0_input_kg_m, res.b0_input_err_kg_m, res.b0_input_source = b0_input(res)
        if not res.b0_input_source:
            res.messages.append("left out of the B0 fit: "
                                + ("no photoelastic side drag measured (the tip cannot be "
                                   "separated)" if g.intruder.has_tip else "h0 not measured"))
        results.append(res)

    # B0 across groups
    use = [r for r in results if r.b0_input_source]
    b0 = B0Fit()
    if use:
        b0.value, b0.stderr = fit_b0([r.I_m for r in use], [r.b0_input_kg_m for r in use],
                                     [r.b0_input_err_kg_m for r in use])
        b0.n_groups, b0.groups = len(use), [r.name for r in use]
    else:
        messages.append("B0 not measured: no group has a side drag (tipped triangles) "
                        "or h0 (noses without a tip); the model columns are left empty")

    # tip law
    tip_groups = [r for r in results if r.group.intruder.has_tip
                  and math.isfinite(r.photo.h_tip_kg_m)]
    tip: TipFit | None = None
    if tip_groups:
        tip, note = fit_tip_law([r.group.slope for r in tip_groups],
                                [r.photo.h_tip_kg_m for r in tip_groups],
                                [r.photo.h_tip_err_kg_m for r in tip_groups])
        if note:
            messages.append(f"tip law: {note}")
    elif any(r.group.intruder.has_tip for r in results):
        messages.append("tip law not measured: no tip drag (F_tip_N) in any run; the model "
                        "is evaluated without a tip")

    # model with the measured constants, then rotation
    for res in results:
        g = res.group
        gamma = None
        h0_meas = res.force_law.h0_kg_m
        if math.isfinite(b0.value) and b0.value > 0:
            tip_law = tip.law if tip is not None else None
            res.model = predict(g.geometry, ModelParameters(b0_kg_m2=b0.value, tip=tip_law))
            gamma = res.model["gamma_per_m2"]
            h_for_lambda = h0_meas if math.isfinite(h0_meas) else res.model["h0_model_kg_m"]
            res.lambda_model_per_m = lambda_roots(h_for_lambda, g.mass_kg, gamma)[0]
            # without the tip's collisions the drag loses the tip's part too (the model's
            # tip drag, h0 model - B0 I: none for a nose without a tip), as in the figures'
            # no-tip curves and `photoimpact model --no-tip`
            h_tip_model = res.model["h0_model_kg_m"] - b0.value * res.model["I_m"]
            res.lambda_model_no_tip_per_m = lambda_roots(h_for_lambda - h_tip_model, g.mass_kg,
                                                         res.model["gamma_no_tip_per_m2"])[0]
        res.gamma_for_rotation = gamma
        for run in g.runs:
            c = _moving_columns(run, ("t_s", "z_m", "theta_rad", "vz_m_s"))
            res.rotation[run.name] = fit_run_rotation(
                res, params, c["t_s"], c["z_m"], c["theta_rad"], c["vz_m_s"],
                v0_m_s=run.v0_m_s, gravity_m_s2=run.gravity_m_s2)
        (res.lambda_plus_per_m, res.lambda_plus_err_per_m, res.lambda_plus_spread_per_m,
         res.n_lambda) = group_lambda(list(res.rotation.values()))
        if res.n_lambda == 0:
            kinds: dict[str, int] = {}
            for f in res.rotation.values():
                kinds[f.kind] = kinds.get(f.kind, 0) + 1
            res.messages.append("lambda+ not measured: no trajectory rotates enough ("
                                + "; ".join(f"{n} run(s): {k}" for k, n in kinds.items())
                                + ")")
        if not math.isfinite(h0_meas):
            res.messages.append("the rotation fits ran without the error cut (h0 unknown)")
    known = [r for r in results if math.isfinite(r.force_law.h0_kg_m)]
    kinematic = fit_h0_decomposition([r.I_m for r in known], [r.group.slope for r in known],
                                     [r.group.intruder.has_tip for r in known],
                                     [r.force_law.h0_kg_m for r in known],
                                     [r.force_law.h0_err_kg_m for r in known]) if known else None
    return FitResult(groups=results, b0=b0, tip=tip, params=params, messages=messages,
                     kinematic=kinematic)


# ---------------------------------------------------------------------------
# tables (SPEC.md "Outputs of fit")

FORCELAW_COLUMNS = ("group", "z_m", "f_N", "h_kg_m", "f_err_N", "h_err_kg_m", "n")
ROTATION_COLUMNS = ("run", "group", "v0_m_s", "lambda_plus_per_m", "lambda_err_per_m",
                    "n_points")
SUMMARY_COLUMNS = ("group", "shape", "slope", "nose_length_m", "I_m", "n_runs", "h0_kg_m",
                   "h0_err_kg_m", "h0_model_kg_m", "h_side_photo_kg_m", "h_tip_photo_kg_m",
                   "lambda_plus_per_m", "lambda_plus_err_per_m", "lambda_plus_model_per_m",
                   "gamma_model_per_m2", "cluster_size_mean")


def _num(x):
    """A finite float, or None (an empty CSV cell / JSON null)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def forcelaw_rows(result: FitResult) -> list[dict]:
    rows = []
    for res in result.groups:
        law = res.force_law
        for i in range(len(law.z_m)):
            rows.append({"group": res.name, "z_m": law.z_m[i], "f_N": law.f_N[i],
                         "h_kg_m": law.h_kg_m[i], "f_err_N": law.f_err_N[i],
                         "h_err_kg_m": law.h_err_kg_m[i], "n": int(law.n[i])})
    return rows


def rotation_rows(result: FitResult) -> list[dict]:
    rows = []
    for res in result.groups:
        for run in res.group.runs:
            fit = res.rotation[run.name]
            if fit.measured:
                rows.append({"run": run.name, "group": res.name, "v0_m_s": run.v0_m_s,
                             "lambda_plus_per_m": fit.lambda_plus_per_m,
                             "lambda_err_per_m": fit.lambda_err_per_m,
                             "n_points": fit.n_points})
    return rows


def summary_rows(result: FitResult) -> list[dict]:
    rows = []
    for res in result.groups:
        it = res.group.intruder
        model = res.model
        rows.append({
            "group": res.name,
            "shape": it.shape,
            "slope": it.slope if it.shape == "triangle" else None,
            "nose_length_m": it.nose_length_m if it.shape == "ellipse" else None,
            "I_m": res.I_m,
            "n_runs": len(res.group.runs),
            "h0_kg_m": _num(res.force_law.h0_kg_m),
            "h0_err_kg_m": _num(res.force_law.h0_err_kg_m),
            "h0_model_kg_m": _num(model.get("h0_model_kg_m")),
            "h_side_photo_kg_m": _num(res.photo.h_side_kg_m),
            "h_tip_photo_kg_m": _num(res.photo.h_tip_kg_m) if it.has_tip else None,
            "lambda_plus_per_m": _num(res.lambda_plus_per_m),
            "lambda_plus_err_per_m": _num(res.lambda_plus_err_per_m),
            "lambda_plus_model_per_m": _num(res.lambda_model_per_m),
            "gamma_model_per_m2": _num(model.get("gamma_per_m2")),
            "cluster_size_mean": _num(res.cluster_size_mean),
        })
    return rows


def model_fit_json(result: FitResult) -> dict:
    """The content of ``model_fit.json`` (SPEC.md)."""
    b0 = result.b0
    out = {"B0": {"value": _num(b0.value), "stderr": _num(b0.stderr), "n_groups": b0.n_groups},
           "tip": None}
    if result.tip is not None:
        t = result.tip
        out["tip"] = {"a": _num(t.a), "b": _num(t.b), "a_stderr": _num(t.a_stderr),
                      "b_stderr": _num(t.b_stderr)}
    return out

