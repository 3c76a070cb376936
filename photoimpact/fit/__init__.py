"""The ``fit`` stage: from many processed trajectories to the measured physics and the model.

Public API
----------
:func:`run_fit`
    Read run directories, fit, write ``forcelaw.csv``, ``rotation.csv``,
    ``summary.csv``, ``model_fit.json``, ``fit_log.txt`` and the figures (SPEC.md,
    "Outputs of fit"), atomically.
:func:`fit_runs`, :class:`FitParams`, :class:`FitResult`
    The analysis alone, on :class:`Run` objects (:func:`load_runs`).
:func:`fit_force_law`, :func:`fit_rotation`, :func:`photo_drag_run`, :func:`fit_b0`,
:func:`fit_tip_law`
    The stages, numpy in, numpy out.

Examples
--------
>>> from photoimpact.fit import run_fit
>>> report = run_fit(["runs/s1_v3", "runs/s1_v4", "runs/s1_v5"], "fit_out")   # doctest: +SKIP
>>> report.result.b0.value                                                    # doctest: +SKIP
7.58
"""

from __future__ import annotations

import csv
import io as _io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from .compare import (FORCELAW_COLUMNS, ROTATION_COLUMNS, SUMMARY_COLUMNS, B0Fit, FitParams,
                      FitResult, GroupResult, TipFit, fit_b0, fit_h0_decomposition, fit_runs,
                      fit_tip_law, forcelaw_rows, model_fit_json, rotation_rows, summary_rows)
from .forcelaw import ForceLaw, TrajectorySamples, fit_force_law, linear_fit
from ..outputs import AtomicWriter
from .io import Group, Run, group_runs, load_runs, read_run
from .photodrag import PhotoDragRun, photo_drag_group, photo_drag_run
from .rotation import RotationFit, RotationParams, fit_rotation, lambda_error

__all__ = ["run_fit", "FitReport", "fit_runs", "FitParams", "FitResult", "GroupResult",
           "B0Fit", "TipFit", "fit_b0", "fit_tip_law", "fit_h0_decomposition",
           "kinematic_text", "ForceLaw", "TrajectorySamples",
           "fit_force_law", "linear_fit", "Run", "Group", "read_run", "load_runs", "group_runs",
           "PhotoDragRun", "photo_drag_run", "photo_drag_group", "RotationFit",
           "RotationParams", "fit_rotation", "lambda_error", "csv_text", "summary_text"]

#: Significant digits of numbers in the CSV outputs (float64 holds ~16; 10 is far
#: below any measurement's precision and keeps the files readable).
CSV_DIGITS = 10


@dataclass
class FitReport:
    """What :func:`run_fit` did.

    Attributes
    ----------
    result : FitResult
    problems : list of str
        One line per run directory left out.
    files : list of Path
        Files written.
    """

    result: FitResult
    problems: list = field(default_factory=list)
    files: list = field(default_factory=list)


def _cell(x) -> str:
    if x is None:
        return ""
    if isinstance(x, str):
        return x
    if isinstance(x, (bool, np.bool_)):
        return "true" if x else "false"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    fx = float(x)
    return format(fx, f".{CSV_DIGITS}g") if math.isfinite(fx) else ""


def csv_text(rows: list[dict], columns: tuple) -> str:
    """CSV text with the header ``columns`` (in that order); None/NaN are empty cells."""
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for row in rows:
        w.writerow([_cell(row.get(c)) for c in columns])
    return buf.getvalue()


def _fmt(x, spec=".3g", unit="") -> str:
    if x is None or not math.isfinite(float(x)):
        return "-"
    return f"{format(float(x), spec)}{unit}"


def summary_text(result: FitResult, problems: list[str] = ()) -> str:
    """A short human summary of the fit."""
    lines = []
    n_runs = sum(len(r.group.runs) for r in result.groups)
    lines.append(f"fit: {n_runs} run(s) in {len(result.groups)} group(s)"
                 + (f", {len(problems)} left out" if problems else ""))
    header = (f"{'group':<24} {'runs':>4} {'h0 [kg/m]':>15} {'model':>7} {'side':>7} "
              f"{'tip':>7} {'lambda+ [1/m]':>15} {'model':>7}")
    lines.append(header)
    for r in result.groups:
        law = r.force_law
        h0 = (f"{_fmt(law.h0_kg_m)}±{_fmt(law.h0_err_kg_m, '.1g')}"
              if math.isfinite(law.h0_kg_m) else "-")
        lam = (f"{_fmt(r.lambda_plus_per_m)}±{_fmt(r.lambda_plus_err_per_m, '.1g')}"
               if r.n_lambda else "-")
        tip = _fmt(r.photo.h_tip_kg_m) if r.group.intruder.has_tip else "-"
        lines.append(f"{r.name:<24.24} {len(r.group.runs):>4} {h0:>15} "
                     f"{_fmt(r.model.get('h0_model_kg_m')):>7} {_fmt(r.photo.h_side_kg_m):>7} "
                     f"{tip:>7} {lam:>15} {_fmt(r.lambda_model_per_m):>7}")
    b0 = result.b0
    lines.append(f"B0 = {_fmt(b0.value, '.4g')} ± {_fmt(b0.stderr, '.2g')} kg/m^2 from "
                 f"{b0.n_groups} group(s)")
    if result.tip is not None:
        t = result.tip
        lines.append(f"tip law h_tip = {_fmt(t.a, '.3g')}(±{_fmt(t.a_stderr, '.1g')}) "
                     f"(1 - exp(-{_fmt(t.b, '.3g')}"
                     + ("" if t.b_fixed else f"(±{_fmt(t.b_stderr, '.1g')})")
                     + f" s)) kg/m from {t.n_groups} group(s)"
                     + (" (b fixed)" if t.b_fixed else ""))
    else:
        lines.append("tip law: none (no group has a measured tip)")
    if result.kinematic is not None:
        lines.append("cross-check from h0 alone (h0 = B0 I + tip law): "
                     + kinematic_text(*result.kinematic))
    return "\n".join(lines)


def kinematic_text(b0: B0Fit, tip: TipFit | None) -> str:
    """B0 and the tip law from the groups' h0 alone (:func:`fit_h0_decomposition`), as
    ``B0 = ... ± ... kg/m², a = ... ± ... kg/m, b = ...`` (the tip law left out without a
    tipped group)."""
    text = f"B0 = {_fmt(b0.value, '.3f')} ± {_fmt(b0.stderr, '.3f')} kg/m²"
    if tip is not None:
        text += (f", a = {_fmt(tip.a, '.3f')} ± {_fmt(tip.a_stderr, '.3f')} kg/m, "
                 f"b = {_fmt(tip.b, '.2f')}" + (" (fixed)" if tip.b_fixed else ""))
    return text


def log_text(result: FitResult, problems: list[str]) -> str:
    """Every note of the fit: runs left out, bins left out, why lambda+ is missing."""
    lines = [f"left out: {p}" for p in problems]
    lines += list(result.messages)
    for r in result.groups:
        for m in r.messages:
            lines.append(f"{r.name}: {m}")
        for run in r.group.runs:
            fit = r.rotation.get(run.name)
            if fit is not None and not fit.measured:
                lines.append(f"{r.name}: {run.name}: no lambda+: {fit.reason}")
            elif fit is not None:
                zw = fit.z_m[fit.window]
                text = (f"{r.name}: {run.name}: lambda+ = {fit.lambda_plus_per_m:.4g} ± "
                        f"{fit.lambda_err_per_m:.2g} 1/m over z = {zw.min():.3g}-{zw.max():.3g} m "
                        f"({fit.n_points} points, {fit.method.replace('_', '-')} fit")
                if fit.method == "two_mode":
                    text += (f", theta_0-/theta_0+ = {fit.mode_ratio:+.2f} at "
                             f"z = {fit.z_ref_m:.3g} m; straight line over the window "
                             f"{fit.line_lambda_per_m:.4g} 1/m")
                text += ")"
                if len(fit.error):
                    inside = fit.error[fit.window]
                    text += f", error estimate lambda'/lambda - 1 from {inside.min():+.2f} to " \
                            f"{inside.max():+.2f}"
                    cut = result.params.rotation.max_lambda_error
                    beyond = np.flatnonzero(np.abs(fit.error) > cut)
                    late = beyond[beyond >= fit.window.stop]
                    if len(late) and math.isfinite(run.z_stop_m) and run.z_stop_m > 0:
                        text += (f", exceeds {cut:g} from "
                                 f"z/z_stop = {fit.z_m[late[0]] / run.z_stop_m:.2f}")
                lines.append(text)
            photo = r.photo_runs.get(run.name)
            if photo is not None and photo.reason:
                lines.append(f"{r.name}: {run.name}: no photoelastic drag: {photo.reason}")
            elif photo is not None:
                for part, n, cut, v in (("sides", photo.n_points, photo.n_out_of_range_cut,
                                         photo.max_speed_m_s),
                                        ("tip", photo.tip_n_points, photo.tip_n_out_of_range_cut,
                                         photo.tip_max_speed_m_s)):
                    if cut:
                        lines.append(f"{r.name}: {run.name}: photoelastic drag of the {part}: "
                                     f"{cut} fast samples left out (forces above the calibrated "
                                     f"G2 range), fit on {n} samples up to {v:.2f} m/s")
    return "\n".join(lines) + ("\n" if lines else "")


def run_fit(run_dirs, out_dir, params: FitParams = FitParams(), *, figures: bool = True
            ) -> FitReport:
    """Fit many processed runs and write the reports of ``photoimpact fit``.

    Parameters
    ----------
    run_dirs : iterable of str or Path
        Run directories (``trajectory.csv`` + ``run.json``); a folder of run
        folders is expanded.
    out_dir : str or Path
        Output folder (created).
    params : FitParams
    figures : bool
        Also draw the PNG figures.

    Returns
    -------
    FitReport

    Raises
    ------
    InputError
        When no run directory can be used.
    """
    run_dirs = list(run_dirs)
    runs, problems = load_runs(run_dirs)
    if not runs:
        first = f": {problems[0]}" if problems else ""
        raise InputError(f"no usable run among {len(run_dirs)} run director"
                         f"{'y' if len(run_dirs) == 1 else 'ies'}{first}")
    result = fit_runs(runs, params)
    writer = AtomicWriter(out_dir)
    try:
        writer.write_text("forcelaw.csv", csv_text(forcelaw_rows(result), FORCELAW_COLUMNS))
        writer.write_text("rotation.csv", csv_text(rotation_rows(result), ROTATION_COLUMNS))
        writer.write_text("summary.csv", csv_text(summary_rows(result), SUMMARY_COLUMNS))
        writer.write_text("model_fit.json", json.dumps(model_fit_json(result), indent=2) + "\n")
        writer.write_text("fit_log.txt", log_text(result, problems))
        if figures:
            from .figures import make_figures
            make_figures(result, writer)
        files = writer.commit()
    except BaseException:
        writer.abort()
        raise
    return FitReport(result=result, problems=problems, files=[Path(f) for f in files])
