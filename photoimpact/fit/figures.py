"""The paper's figures from a :class:`~.compare.FitResult` (PNG, matplotlib Agg backend).

====================  ==========================================================
file                  content (Clark, Petersen & Behringer figure)
====================  ==========================================================
trajectories.png      depth, downward and horizontal speed, deceleration, tilt
                      against time (Fig. 6)
stop.png              stop depth and stop time against impact energy (Fig. 7)
forcelaw.png          f(z) and h(z) per intruder, h0 marked (Fig. 8)
h0_vs_s.png           h0 of triangles against s: trajectories, photoelastic total,
                      sides and tip, with the model lines (Fig. 9a)
h0_vs_I.png           drag against the shape factor I with the B0 line (Fig. 9b)
gamma_lambda.png      Gamma(s) of the model with and without tip, and lambda+
                      against s: measured points with error bars, model with and
                      without tip (Fig. 12)
ln_theta.png          ln|theta| against z with the two-mode fits and their growing
                      mode, and the error estimate lambda'+/lambda+ - 1 against
                      z / z_stop (Figs. 10, 11a)
====================  ==========================================================
"""

from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..geometry import IntruderGeometry  # noqa: E402
from ..model import ModelParameters, lambda_roots, predict  # noqa: E402
from ..scene import Intruder  # noqa: E402
from ..outputs import AtomicWriter  # noqa: E402

#: Points of the model curves against s.
MODEL_CURVE_POINTS = 25
#: Figure resolution [dots per inch].
FIGURE_DPI = 110

MARKERS = ("^", "o", "<", "s", ">", "v", "x", "D", "P", "*", "h", "d")


def _style(i: int) -> dict:
    return {"color": f"C{i % 10}", "marker": MARKERS[i % len(MARKERS)]}


def _legend(ax, **kwargs) -> None:
    """A legend, only when something is labelled."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kwargs)


def _save(fig, writer: AtomicWriter, name: str) -> str:
    fig.tight_layout()
    fig.savefig(writer.path_for(name), format="png", dpi=FIGURE_DPI)
    plt.close(fig)
    return name


def fig_trajectories(result, writer):
    """One trajectory per intruder, each the one nearest the common median v0 (Fig. 6)."""
    fig, axes = plt.subplots(5, 1, figsize=(7, 11), sharex=True)
    labels = ("depth z [m]", "downward speed v_z [m/s]", "horizontal speed v_x [m/s]",
              "acceleration a_z [m/s²]", "tilt θ [deg]")
    v_common = float(np.median([r.v0_m_s for g in result.groups for r in g.group.runs]))
    for i, res in enumerate(result.groups):
        run = min(res.group.runs, key=lambda r: (abs(r.v0_m_s - v_common), r.name))
        c = run.columns
        m = np.isfinite(c["t_s"]) & (c["t_s"] >= 0)
        t_ms = 1e3 * c["t_s"][m]
        series = (c["z_m"], c["vz_m_s"], c.get("vx_m_s"), c["az_m_s2"],
                  np.degrees(c["theta_rad"]))
        for ax, y in zip(axes, series):
            if y is not None:
                ax.plot(t_ms, y[m], color=f"C{i % 10}", lw=1.0,
                        label=f"{res.name}, v0 = {run.v0_m_s:.2f} m/s" if ax is axes[0] else None)
    for ax, lab in zip(axes, labels):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axes[0].invert_yaxis()
    axes[-1].set_xlabel("time since impact t [ms]")
    _legend(axes[0], fontsize=7, loc="best")
    axes[0].set_title("one trajectory per intruder, impact speeds near the median")
    return _save(fig, writer, "trajectories.png")


def fig_stop(result, writer):
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(6, 7), sharex=True)
    for i, res in enumerate(result.groups):
        e = [r.impact_energy_J for r in res.group.runs]
        st = _style(i)
        a1.plot(e, [r.z_stop_m for r in res.group.runs], ls="none", mfc="none",
                label=res.name, **st)
        a2.plot(e, [1e3 * r.t_stop_s for r in res.group.runs], ls="none", mfc="none", **st)
    a1.set_ylabel("stop depth z_stop [m]")
    a2.set_ylabel("stop time t_stop [ms]")
    a2.set_xlabel("impact energy m v0²/2 [J]")
    for a in (a1, a2):
        a.grid(alpha=0.3)
    _legend(a1, fontsize=7)
    return _save(fig, writer, "stop.png")


def fig_forcelaw(result, writer):
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(6.5, 7.5), sharex=True)
    for i, res in enumerate(result.groups):
        law = res.force_law
        if len(law.z_m) == 0:
            continue
        st = _style(i)
        a1.errorbar(law.z_m, law.f_N, yerr=np.nan_to_num(law.f_err_N), ls="none", mfc="none",
                    ms=4, capsize=0, label=res.name, **st)
        a2.errorbar(law.z_m, law.h_kg_m, yerr=np.nan_to_num(law.h_err_kg_m), ls="none",
                    mfc="none", ms=4, capsize=0, **st)
        if math.isfinite(law.h0_kg_m):
            a2.hlines(law.h0_kg_m, law.z_plateau_m, law.z_m.max(), colors=st["color"],
                      linestyles="--", lw=1)
    a1.set_ylabel("static term f(z) [N]")
    a2.set_ylabel("drag coefficient h(z) [kg/m]")
    a2.set_xlabel("depth z [m]")
    for a in (a1, a2):
        a.grid(alpha=0.3)
    _legend(a1, fontsize=7)
    a2.set_title("dashed: h0, the plateau after the nose is submerged", fontsize=9)
    return _save(fig, writer, "forcelaw.png")


def _triangle_family(result):
    """Triangle groups and a template intruder for model curves against s."""
    tri = [r for r in result.groups if r.group.intruder.shape == "triangle"]
    return tri, (tri[0].group.intruder if tri else None)


def _model_curves(template: Intruder, s_max: float, b0: float, tip_law):
    """Model h0 parts, Gamma and lambda+ with and without tip on a grid of s."""
    out = {k: [] for k in ("s", "side", "tip", "gamma", "gamma_no_tip", "lam", "lam_no_tip")}
    for s in np.linspace(0.0, s_max, MODEL_CURVE_POINTS):
        it = Intruder(shape="triangle", width_m=template.width_m, area_m2=template.area_m2,
                      mass_kg=template.mass_kg, appearance=template.appearance,
                      slope=float(s), tip_radius_m=template.tip_radius_m)
        try:
            geom = IntruderGeometry(it)
        except ValueError:       # the tail vanishes or the tip does not fit: end of the family
            break
        row = predict(geom, ModelParameters(b0_kg_m2=b0, tip=tip_law))
        side = b0 * row["I_m"]
        h_tip = tip_law.h_tip_kg_m(s) if (tip_law is not None and it.has_tip) else 0.0
        out["s"].append(s)
        out["side"].append(side)
        out["tip"].append(h_tip)
        out["gamma"].append(row["gamma_per_m2"])
        out["gamma_no_tip"].append(row["gamma_no_tip_per_m2"])
        out["lam"].append(lambda_roots(side + h_tip, it.mass_kg, row["gamma_per_m2"])[0])
        out["lam_no_tip"].append(lambda_roots(side, it.mass_kg, row["gamma_no_tip_per_m2"])[0])
    return {k: np.array(v) for k, v in out.items()}


def fig_h0_vs_s(result, writer, curves):
    tri, _ = _triangle_family(result)
    fig, ax = plt.subplots(figsize=(6.5, 4.8))
    s = np.array([r.group.slope for r in tri])

    def col(fn):
        return np.array([fn(r) for r in tri], float)

    ax.errorbar(s, col(lambda r: r.force_law.h0_kg_m),
                yerr=np.nan_to_num(col(lambda r: r.force_law.h0_err_kg_m)), fmt="o", mfc="none",
                color="C3", label="h0 from trajectories")
    ax.errorbar(s, col(lambda r: r.photo.h_total_kg_m),
                yerr=np.nan_to_num(col(lambda r: r.photo.h_total_err_kg_m)), fmt="o",
                color="C3", ms=4, label="photoelastic, whole nose")
    ax.errorbar(s, col(lambda r: r.photo.h_side_kg_m),
                yerr=np.nan_to_num(col(lambda r: r.photo.h_side_err_kg_m)), fmt="s", mfc="none",
                color="k", label="photoelastic, sides")
    ax.errorbar(s, col(lambda r: r.photo.h_tip_kg_m if r.group.intruder.has_tip else np.nan),
                yerr=np.nan_to_num(col(lambda r: r.photo.h_tip_err_kg_m)), fmt="x", color="C0",
                label="photoelastic, tip")
    if curves is not None and len(curves["s"]):
        ax.plot(curves["s"], curves["side"], "k-", lw=1.2, label="model sides B0 W/(1+s²)")
        if result.tip is not None:
            ax.plot(curves["s"], curves["tip"], "C0--", lw=1.2,
                    label=f"tip law {result.tip.a:.3g}(1-exp(-{result.tip.b:.3g}s))")
            ax.plot(curves["s"], curves["side"] + curves["tip"], "C3-", lw=0.8,
                    label="model sides + tip")
    ax.set_xlabel("nose slope s")
    ax.set_ylabel("drag coefficient [kg/m]")
    ax.grid(alpha=0.3)
    _legend(ax, fontsize=7)
    return _save(fig, writer, "h0_vs_s.png")


def fig_h0_vs_I(result, writer):
    """Drag against the shape factor I with the B0 line (Fig. 9b).

    Open markers: what the B0 fit uses (the sides' photoelastic drag of triangles
    with a tip, h0 of noses without one). Filled markers: h0 from the trajectories with the measured
    tip law taken off (triangles only), the same collapse from the kinematics alone.
    """
    fig, ax = plt.subplots(figsize=(6.5, 5.2))
    use = [r for r in result.groups if r.b0_input_source]
    for i, r in enumerate(result.groups):
        st = _style(i)
        if r.b0_input_source:
            ax.errorbar([r.I_m], [r.b0_input_kg_m], yerr=[np.nan_to_num(r.b0_input_err_kg_m)],
                        ls="none", mfc="none", ms=7, capsize=2,
                        label=f"{r.name} ({r.b0_input_source.replace('_', ' ')})", **st)
        law = r.force_law
        if r.group.intruder.shape == "triangle" and math.isfinite(law.h0_kg_m):
            h_tip = (result.tip.law.h_tip_kg_m(r.group.slope)
                     if (r.group.intruder.has_tip and result.tip is not None) else 0.0)
            ax.errorbar([r.I_m], [law.h0_kg_m - h_tip], yerr=[np.nan_to_num(law.h0_err_kg_m)],
                        ls="none", ms=4, color=st["color"], marker=st["marker"])
    if any(r.group.intruder.shape == "triangle" for r in result.groups):
        ax.plot([], [], "k^", ms=4, ls="none",
                label="filled: h0 from trajectories − tip law (triangles)")
    if result.tip is not None:
        ax.axhline(result.tip.a, color="k", ls=":", lw=1,
                   label=f"tip drag asymptote a = {result.tip.a:.3g} kg/m")
    b0 = result.b0
    if use and math.isfinite(b0.value):
        x = np.linspace(0.0, 1.1 * max(r.I_m for r in use), 50)
        ax.plot(x, b0.value * x, "k-",
                label=f"h0 = B0 I, B0 = {b0.value:.3g} ± {b0.stderr:.2g} kg/m² "
                      f"({b0.n_groups} groups)")
    ax.set_xlim(left=0)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("shape factor I [m]")
    ax.set_ylabel("collisional drag (sides for triangles) [kg/m]")
    ax.set_title("collapse of the collisional drag on h0 = B0 I", fontsize=9)
    ax.grid(alpha=0.3)
    _legend(ax, fontsize=7, loc="upper left")
    return _save(fig, writer, "h0_vs_I.png")


#: Horizontal spread of the per-trajectory lambda+ points around their s [-] (so that
#: points of one intruder do not hide each other).
TRAJECTORY_JITTER_S = 0.06


def fig_gamma_lambda(result, writer, curves):
    """Gamma(s) of the model, and lambda+ against s: measured and model (Fig. 12)."""
    tri, _ = _triangle_family(result)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(6.5, 8.0), sharex=True,
                                 gridspec_kw={"height_ratios": [1, 1.4]})
    if curves is not None and len(curves["s"]):
        a1.plot(curves["s"], curves["gamma"], "C3-", label="model with tip")
        a1.plot(curves["s"], curves["gamma_no_tip"], "C0--", label="model without tip")
        # lambda+ is a growth rate only where Gamma > 0 (unstable); elsewhere the tilt
        # does not grow and the curve is left out
        lam = np.where(curves["gamma"] > 0, curves["lam"], np.nan)
        lam_nt = np.where(curves["gamma_no_tip"] > 0, curves["lam_no_tip"], np.nan)
        a2.plot(curves["s"], lam, "k-", lw=1.4, label="model with tip (where Γ > 0)")
        a2.plot(curves["s"], lam_nt, "k--", lw=1.2, label="model without tip (where Γ > 0)")
    for r in tri:
        if r.model:
            a1.plot([r.group.slope], [r.model["gamma_per_m2"]], "C3o", ms=4)
    a1.axhline(0.0, color="0.5", lw=0.8)
    first = True
    for r in tri:
        fits = [f for f in r.rotation.values() if f.measured]
        if fits:
            s0 = r.group.slope
            dx = TRAJECTORY_JITTER_S * (np.arange(len(fits)) - 0.5 * (len(fits) - 1))
            a2.errorbar(s0 - 0.12 + dx, [f.lambda_plus_per_m for f in fits],
                        yerr=np.nan_to_num([f.lambda_err_per_m for f in fits]), fmt="o",
                        mfc="none", color="C2", ms=4, capsize=2, lw=0.8,
                        label="measured, per trajectory (fit error)" if first else None)
            a2.errorbar([s0], [r.lambda_plus_per_m],
                        yerr=[np.nan_to_num(r.lambda_plus_err_per_m)], fmt="D", color="C1",
                        ms=6, capsize=3, label="measured, group mean (± standard error)"
                        if first else None)
            if math.isfinite(r.lambda_model_per_m):
                a2.plot([s0 + 0.1], [r.lambda_model_per_m], "k_", ms=10, mew=2,
                        label="model with tip at the measured h0" if first else None)
            first = False
    if first:
        a2.text(0.5, 0.5, "no trajectory rotated enough to measure λ+", ha="center",
                transform=a2.transAxes)
    a1.set_ylabel("Γ [1/m²]")
    a1.set_title("rotational instability Γ = B0 J1 / I_mom (measured B0 and tip law)",
                 fontsize=9)
    a2.set_ylabel("growth rate λ+ [1/m]")
    a2.set_xlabel("nose slope s")
    a2.set_title("λ+ from ln|θ| against z, and λ+ = h0/2m + √((h0/2m)² + Γ)", fontsize=9)
    a2.set_ylim(bottom=0)
    for a in (a1, a2):
        a.grid(alpha=0.3)
        _legend(a, fontsize=7, loc="lower right" if a is a2 else "best")
    return _save(fig, writer, "gamma_lambda.png")


def fig_ln_theta(result, writer):
    """ln|theta| against z with the fits, and the error estimate (Figs. 10, 11a)."""
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(6.5, 8.0))
    k = 0
    for r in result.groups:
        fits = [(run, r.rotation.get(run.name)) for run in r.group.runs]
        fits = [(run, f) for run, f in fits if f is not None and f.measured]
        if not fits:
            continue
        color = f"C{k % 10}"
        k += 1
        for j, (run, fit) in enumerate(fits):
            label = r.name if j == 0 else None
            a1.plot(fit.z_m, fit.ln_theta, color=color, lw=1.2, alpha=0.7, label=label)
            zw = fit.z_m[fit.window]
            a1.plot(zw, fit.curve(zw), color="k", lw=0.9, ls="--",
                    label="fit over the window" if (k == 1 and j == 0) else None)
            if fit.method == "two_mode":
                a1.plot(zw, fit.intercept + fit.lambda_plus_per_m * (zw - fit.z_ref_m),
                        color=color, lw=0.8, ls=":",
                        label="its growing mode, slope λ+" if (k == 1 and j == 0) else None)
            if len(fit.error) and math.isfinite(run.z_stop_m) and run.z_stop_m > 0:
                e = np.where(np.isfinite(fit.error), fit.error, np.nan)
                a2.plot(fit.error_z_m / run.z_stop_m, e, color=color, lw=0.8, label=label)
                a2.plot(zw[-1] / run.z_stop_m, fit.error[fit.window][-1], "|", color=color,
                        ms=8)
    if k == 0:
        a1.text(0.5, 0.5, "no trajectory rotated enough to measure λ+", ha="center",
                transform=a1.transAxes)
    a1.set_xlabel("depth z [m]")
    a1.set_ylabel("ln |θ / 1 rad|")
    a1.set_title("θ = θ0+ exp(λ+ z) + θ0− exp(λ− z), λ+ + λ− = h0/m, fitted to ln|θ|",
                 fontsize=9)
    cut = result.params.rotation.max_lambda_error
    a2.axhline(cut, color="0.4", ls=":", lw=1, label=f"window ends at |error| = {cut:g}")
    a2.axhline(-cut, color="0.4", ls=":", lw=1)
    a2.set_ylim(-0.5, 1.0)
    a2.set_xlabel("normalised depth z / z_stop")
    a2.set_ylabel("error estimate λ'+/λ+ − 1")
    for a in (a1, a2):
        a.grid(alpha=0.3)
        if k:
            _legend(a, fontsize=7, loc="upper left")
    return _save(fig, writer, "ln_theta.png")


def make_figures(result, writer: AtomicWriter) -> list[str]:
    """Draw every figure into ``writer`` (temporary files, renamed on commit).

    Parameters
    ----------
    result : FitResult
    writer : AtomicWriter

    Returns
    -------
    list of str
        File names of the figures.
    """
    names = [fig_trajectories(result, writer), fig_stop(result, writer),
             fig_forcelaw(result, writer), fig_h0_vs_I(result, writer)]
    tri, template = _triangle_family(result)
    curves = None
    if tri and math.isfinite(result.b0.value) and result.b0.value > 0:
        s_max = max(r.group.slope for r in tri)
        tip_law = result.tip.law if result.tip is not None else None
        curves = _model_curves(template, max(s_max * 1.05, 0.5), result.b0.value, tip_law)
    if tri:
        names.append(fig_h0_vs_s(result, writer, curves))
        names.append(fig_gamma_lambda(result, writer, curves))
    names.append(fig_ln_theta(result, writer))
    return names
