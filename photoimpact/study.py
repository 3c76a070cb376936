"""The end-to-end study of a recipe: render what is missing, calibrate, process, fit, report.

Layout of the study folder ``OUT``::

    OUT/stacks/<trajectory>/   rendered stacks (frames.tif, scene.toml, calibration.*, truth.csv)
    OUT/runs/<trajectory>/     trajectory.csv + run.json of every processed stack
    OUT/fit/                   forcelaw.csv, rotation.csv, summary.csv, model_fit.json, figures
    OUT/report.md              the summary table and the figures

Stacks and runs that are complete are reused, so an interrupted study resumes
where it stopped. Rendering and processing run on a local pool (all cores) or on
a Dask cluster (``--scheduler``).
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from .errors import InputError
from .outputs import make_folder, write_atomic
from .parallel import JobResult, report_failures, run_jobs
from .recipe import Recipe, Trajectory, load_recipe
from .scene import dumps_scene


@dataclass(frozen=True)
class RenderJob:
    """A stack to render (picklable)."""

    trajectory: Trajectory
    out_dir: str
    synth_options: tuple

    def __str__(self) -> str:
        return self.trajectory.name


def _stack_complete(stack_dir: Path) -> bool:
    return all((stack_dir / f).is_file() for f in
               ("frames.tif", "scene.toml", "calibration.tif", "calibration.csv", "truth.csv"))


def render_job(job: RenderJob) -> str:
    """Render one trajectory's stack and calibrate it (worker function)."""
    from .synth.driver import synthesize
    out = Path(job.out_dir)
    if not _stack_complete(out):
        t = job.trajectory
        synthesize(t.scene, t.v0_m_s, t.seed, out, progress=False, **dict(job.synth_options))
    cal = out / "calibration.toml"
    if not cal.is_file():
        calibrate_stack(out, cal)
    return str(out)


def calibrate_stack(stack_dir: Path, out: Path) -> None:
    """``photoimpact calibrate`` on a rendered stack's calibration frames (summary silenced)."""
    import argparse
    import contextlib
    import io

    from .commands import calibrate
    args = argparse.Namespace(frames=str(stack_dir / "calibration.tif"),
                              forces=str(stack_dir / "calibration.csv"),
                              scene=str(stack_dir / "scene.toml"), out=str(out))
    with contextlib.redirect_stdout(io.StringIO()):
        calibrate.run(args)


@dataclass(frozen=True)
class ProcessJob:
    """A stack to process (picklable)."""

    name: str
    frames: str
    scene_path: str
    calibration: str | None
    out_dir: str
    delete_frames: bool = False

    def __str__(self) -> str:
        return self.name


def process_job(job: ProcessJob) -> dict:
    """Process one stack (worker function); returns its run.json content."""
    from .commands.process import StackJob, run_stack_job, up_to_date
    sj = StackJob(frames=job.frames, scene_path=job.scene_path, calibration=job.calibration,
                  out_dir=job.out_dir)
    if up_to_date(sj):
        return json.loads((Path(job.out_dir) / "run.json").read_text())
    run = run_stack_job(sj, progress=False)
    if job.delete_frames:
        Path(job.frames).unlink(missing_ok=True)
    return run


@dataclass(frozen=True)
class StackJob:
    """A stack to render (when missing) and then process at once (picklable).

    A study that does not keep its stacks runs each trajectory as one job, so that a
    stack is deleted as soon as it is processed and the disk holds only as many
    stacks as there are workers (a paper-scale stack is ~0.9 GB; rendering all
    before processing any would need 100 of them at once).
    """

    render: RenderJob | None
    process: ProcessJob

    def __str__(self) -> str:
        return self.process.name


def stack_job(job: StackJob) -> dict:
    """Render a stack if needed, then process it (worker function)."""
    if job.render is not None:
        try:
            render_job(job.render)
        except InputError as exc:
            raise InputError(f"render: {exc}") from None
        except Exception as exc:  # noqa: BLE001 - reported as this stack's failure
            raise RuntimeError(f"render: {type(exc).__name__}: {exc}") from None
    return process_job(job.process)


def _run_complete(run_dir: Path) -> bool:
    """A run folder with both reports and a readable run.json."""
    try:
        json.loads((run_dir / "run.json").read_text())
    except (OSError, ValueError):
        return False
    return (run_dir / "trajectory.csv").is_file()


def _say(quiet: bool):
    def say(msg: str) -> None:
        if not quiet:
            print(msg, flush=True)
    return say


def _stage_progress(say, what: str, total: int):
    done = {"n": 0}
    t0 = time.perf_counter()

    def progress(res: JobResult) -> None:
        done["n"] += 1
        state = "ok" if res.ok else f"FAILED ({res.error})"
        say(f"  [{done['n']}/{total}] {what} {res.job}: {state} "
            f"({time.perf_counter() - t0:.0f} s)")
    return progress


class StudyOutcome(NamedTuple):
    """What :func:`run_study` wrote: the report, and how many trajectories failed."""

    report: Path
    n_failed: int


def run_study(recipe_path: str | os.PathLike, out_dir: str | os.PathLike, *,
              workers: int | None = None, scheduler: str | None = None,
              quiet: bool = False) -> StudyOutcome:
    """Run a study recipe end to end and write ``OUT/report.md``.

    Parameters
    ----------
    recipe_path : path
        Study recipe (:mod:`photoimpact.recipe`).
    out_dir : path
        Study folder.
    workers : int, optional
        Local worker processes (default: the recipe's, else all cores).
    scheduler : str, optional
        Dask distributed scheduler address.
    quiet : bool
        No progress lines.

    Returns
    -------
    StudyOutcome
        The report, and the number of trajectories that failed (each reported, the
        others fitted).
    """
    say = _say(quiet)
    recipe = load_recipe(recipe_path)
    out = make_folder(out_dir, "the study folder")
    workers = workers if workers is not None else recipe.workers
    t_start = time.perf_counter()

    # 1. stacks
    render, process = [], []
    synth_opts = tuple(sorted(recipe.synth_options.items()))
    done: list[str] = []
    for t in recipe.trajectories:
        run_dir = out / "runs" / t.name
        if t.frames is None and not recipe.keep_stacks and _run_complete(run_dir):
            done.append(str(run_dir))  # processed before, its stack already deleted
            continue
        if t.frames is not None:
            process.append(ProcessJob(t.name, str(t.frames), t.scene.source,
                                      str(t.calibration) if t.calibration else None,
                                      str(out / "runs" / t.name)))
            continue
        stack = out / "stacks" / t.name
        if not (_stack_complete(stack) and (stack / "calibration.toml").is_file()):
            if not recipe.render_missing:
                raise InputError(f"{recipe.path}: stack {stack} is missing and "
                                 "study.render_missing is false")
            render.append(RenderJob(t, str(stack), synth_opts))
        process.append(ProcessJob(t.name, str(stack / "frames.tif"), str(stack / "scene.toml"),
                                  str(stack / "calibration.toml"), str(run_dir),
                                  delete_frames=not recipe.keep_stacks))
    say(f"study {recipe.name}: {len(recipe.trajectories)} trajectories, "
        f"{len(render)} stacks to render")
    if recipe.keep_stacks:
        failed_names: set[str] = set()
        if render:
            results = run_jobs(render_job, render, workers=workers, scheduler=scheduler,
                               progress=_stage_progress(say, "render", len(render)))
            report_failures(results, "render")
            failed_names |= {r.job.trajectory.name for r in results if not r.ok}
        # 2. process
        process = [p for p in process if p.name not in failed_names]
        results = run_jobs(process_job, process, workers=workers, scheduler=scheduler,
                           progress=_stage_progress(say, "process", len(process)))
        report_failures(results, "process")
        run_dirs = done + [r.job.out_dir for r in results if r.ok]
    else:
        # 1 and 2 together, stack by stack: each is deleted once processed
        renders = {r.trajectory.name: r for r in render}
        jobs = [StackJob(renders.get(p.name), p) for p in process]
        results = run_jobs(stack_job, jobs, workers=workers, scheduler=scheduler,
                           progress=_stage_progress(say, "render and process", len(jobs)))
        report_failures(results, "stack")
        run_dirs = done + [r.job.process.out_dir for r in results if r.ok]
    if not run_dirs:
        raise InputError(f"{recipe.path}: no trajectory could be processed")
    # 3. fit
    from .fit import run_fit
    fit_dir = out / "fit"
    report = run_fit(run_dirs, fit_dir)
    for p in report.problems:
        print(f"warning: fit: {p}", file=sys.stderr)
    # 4. report
    n_failed = len(recipe.trajectories) - len(run_dirs)
    path = write_report(out, recipe, fit_dir, report, time.perf_counter() - t_start,
                        n_failed=n_failed)
    say(f"wrote {path}")
    return StudyOutcome(path, n_failed)


def _read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _num(text: str, scale: float = 1.0, fmt: str = ".3g") -> str:
    try:
        v = float(text)
    except (TypeError, ValueError):
        return "—"
    return f"{v * scale:{fmt}}" if v == v else "—"


#: The figures of the paper's two main results, shown first in the report, with captions.
MAIN_FIGURES = {
    "h0_vs_I.png": "Collisional drag against the shape factor I: the sides' photoelastic drag "
                   "of the tipped triangles and h0 of the noses without a tip fall on one line "
                   "through the origin, h0 = B0 I (Clark et al. Fig. 9b); B0 is its slope.",
    "gamma_lambda.png": "Top: the model's rotational instability Γ(s), with and without the tip. "
                        "Bottom: the growth rate λ+ of the tilt with depth, measured per "
                        "trajectory (error bars: fit error) and per intruder (mean ± standard "
                        "error), against the model's λ+ with and without the tip, from the "
                        "measured B0 and tip law — no free parameter (Clark et al. Fig. 12).",
}


def kinematic_line(b0, tip) -> str:
    """The report's line on B0 and the tip law from the groups' h0 alone.

    Parameters
    ----------
    b0 : photoimpact.fit.B0Fit
        B0 of ``h0 = B0 I + a (1 - e^(-b s))`` over every group with an h0
        (:func:`photoimpact.fit.fit_h0_decomposition`).
    tip : photoimpact.fit.TipFit or None
        Its tip law (None without a tipped group).

    Returns
    -------
    str
        A Markdown list item.
    """
    from .fit import kinematic_text
    text = ("- cross-check from the trajectories alone, h0 = B0 I + a (1 − e^(−b s)) over "
            "every group with an h0 (no photoelastic input): " + kinematic_text(b0, tip))
    return text + (". The B0 above takes the tipped triangles' sides from their photoelastic "
                   "drag, as the paper does; with a few runs a nose it scatters with their "
                   "collisions.")


def write_report(out: Path, recipe: Recipe, fit_dir: Path, report, elapsed_s: float,
                 n_failed: int = 0) -> Path:
    """Write ``OUT/report.md``: what was run, the summary table, the model constants, figures."""
    rows = _read_csv(fit_dir / "summary.csv")
    model_fit = json.loads((fit_dir / "model_fit.json").read_text())
    lines = [f"# Study `{recipe.name}`", "",
             f"Recipe `{recipe.path}`; {len(recipe.trajectories)} trajectories "
             f"({n_failed} failed); {elapsed_s:.0f} s in all.", "",
             "## Drag and rotation per intruder", "",
             "| group | runs | I [mm] | h0 [kg/m] | h0 model [kg/m] | h_side photo [kg/m] | "
             "h_tip photo [kg/m] | λ+ [1/m] | λ+ model [1/m] | λ+ model, no tip [1/m] | "
             "Γ model [1/m²] | cluster size |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    no_tip = {g.name: g.lambda_model_no_tip_per_m for g in report.result.groups}
    for r in rows:
        h0 = f"{_num(r['h0_kg_m'], fmt='.4f')} ± {_num(r['h0_err_kg_m'], fmt='.4f')}"
        lam = f"{_num(r['lambda_plus_per_m'], fmt='.2f')} ± {_num(r['lambda_plus_err_per_m'], fmt='.2f')}"
        lines.append(f"| {r['group']} | {r['n_runs']} | {_num(r['I_m'], 1e3, '.2f')} | {h0} | "
                     f"{_num(r['h0_model_kg_m'], fmt='.4f')} | {_num(r['h_side_photo_kg_m'], fmt='.4f')} | "
                     f"{_num(r['h_tip_photo_kg_m'], fmt='.4f')} | {lam} | "
                     f"{_num(r['lambda_plus_model_per_m'], fmt='.2f')} | "
                     f"{_num(no_tip.get(r['group']), fmt='.2f')} | "
                     f"{_num(r['gamma_model_per_m2'], fmt='.1f')} | {_num(r['cluster_size_mean'], fmt='.2f')} |")
    b0 = model_fit.get("B0") or {}
    tip = model_fit.get("tip")
    lines += ["", "## Model constants measured", "",
              f"- B0 = {_num(b0.get('value'), fmt='.3f')} ± {_num(b0.get('stderr'), fmt='.3f')} "
              f"kg/m² from {b0.get('n_groups', 0)} groups (h0 against I through the origin; the "
              "paper finds 7.6)."]
    if tip:
        lines.append(f"- tip law h_tip = a (1 − e^(−b s)): a = {_num(tip.get('a'), fmt='.3f')} ± "
                     f"{_num(tip.get('a_stderr'), fmt='.3f')} kg/m, b = {_num(tip.get('b'), fmt='.2f')}"
                     f" ± {_num(tip.get('b_stderr'), fmt='.2f')} (paper: 0.2 and 2).")
    else:
        lines.append("- tip law: no group with a pointed tip.")
    if report.result.kinematic is not None:
        lines.append(kinematic_line(*report.result.kinematic))
    truth = _synthetic_truth(out, recipe)
    if truth:
        lines += ["", "## Synthetic ground truth (for validation; the pipeline never reads it)", "",
                  truth]
        checks = truth_checks(out, report.result)
        b0_truth = b0_of_truth(report.result, checks)
        if b0_truth == b0_truth:
            lines += ["", f"B0 by the fit's own route from the truth (the world's h0 of the "
                      f"noses without a tip, the tipped triangles' sides fitted to their true "
                      f"chain forces): {b0_truth:.3f} kg/m², what a perfect pose and force "
                      "reading would give here; the measured B0 differs from the world's by "
                      "the measurement (the difference to this) and by the route (this "
                      "against the world's)."]
        if checks:
            lines += ["", truth_table(checks)]
    figs = sorted(p.name for p in fit_dir.glob("*.png"))
    main = [f for f in MAIN_FIGURES if f in figs]
    if main:
        lines += ["", "## The paper's two main results", ""]
        for f in main:
            lines += [f"![{f}](fit/{f})", "", MAIN_FIGURES[f], ""]
    rest = [f for f in figs if f not in MAIN_FIGURES]
    if rest:
        lines += ["", "## Other figures", ""]
        for f in rest:
            lines += [f"![{f}](fit/{f})", ""]
    if report.problems:
        lines += ["", "## Runs left out", ""] + [f"- {p}" for p in report.problems]
    text = "\n".join(lines) + "\n"
    return write_atomic(out / "report.md", lambda tmp: tmp.write_text(text, encoding="utf-8"))


@dataclass
class TruthCheck:
    """One group's fit against the synthetic world it was rendered from.

    Attributes
    ----------
    group : str
    h0_kg_m, h0_world_kg_m : float
        Measured h0 and the world's (``world.json``).
    lambda_measured_per_m, lambda_realised_per_m : float
        Group means over the trajectories measured on video: the video's lambda+ and
        the same fit (same window rules, same h0, f(z) and Gamma) applied to the
        trajectory's true tilt and depth (``truth.csv``).
    lambda_model_per_m, lambda_model_world_per_m : float
        The model's lambda+ with the measured constants (h0, B0, tip law) and with
        the world's (its B0 and tip law, the model's h0).
    n_lambda : int
    runs : list of tuple
        ``(run, measured, realised)`` per measured trajectory.
    f_err_max_pct, f_err_median_pct : float
        Largest and median relative error of the measured f(z) against the world's
        static force (``truth.csv`` ``f_N`` at the bin's depth), over the bins with at
        least ``F_CHECK_MIN_TRAJECTORIES`` trajectories and a true f above
        ``F_CHECK_MIN_N``.
    f_bins : int
        Number of those bins.
    f_bins_within, f_bins_within_err : int
        Of those, the bins within ``F_CHECK_REL`` of the truth, and those within it or
        within ``F_CHECK_SIGMA`` of their standard error.
    f_bins_true_kin, f_bins_within_true_kin : int
        The same count for the force law fitted to the runs' *true* depth, speed and
        acceleration (``truth.csv``): what a perfect tracker would give. Where it
        meets the target and the video does not, the error is the acceleration's
        (the pose while the nose enters the bed), not the fit's or the world's.
    h_side_photo_kg_m, h_tip_photo_kg_m : float
        The group's photoelastic drag from the video (sides, tip).
    h_side_truth_kg_m, h_tip_truth_kg_m : float
        The same fit (same window, low-pass and averaging) applied to the true
        chain forces of ``truth.csv``: what a perfect force reading would give.
    reading_sides, reading_tip : list of (float, int)
        The photoelastic reading against the truth by true force level
        (:func:`_reading_by_level`): per bin of :data:`READING_BINS_N`, the
        measured force summed over the frames whose true section force falls in
        the bin over the true force summed, and the number of frames.
    """

    group: str
    h0_kg_m: float
    h0_world_kg_m: float
    lambda_measured_per_m: float = float("nan")
    lambda_realised_per_m: float = float("nan")
    lambda_model_per_m: float = float("nan")
    lambda_model_world_per_m: float = float("nan")
    n_lambda: int = 0
    runs: list = field(default_factory=list)
    f_err_max_pct: float = float("nan")
    f_err_median_pct: float = float("nan")
    f_bins: int = 0
    f_bins_within: int = 0
    f_bins_within_err: int = 0
    f_bins_true_kin: int = 0
    f_bins_within_true_kin: int = 0
    reading_sides: list = field(default_factory=list)
    reading_tip: list = field(default_factory=list)
    h_side_photo_kg_m: float = float("nan")
    h_tip_photo_kg_m: float = float("nan")
    h_side_truth_kg_m: float = float("nan")
    h_tip_truth_kg_m: float = float("nan")


def _truth_moving(cols: dict | None):
    """``t, z, theta, vz`` of a run's truth (:func:`_truth_columns`) from impact to rest
    (None if absent)."""
    need = ("t_s", "z_m", "theta_rad", "vz_m_s")
    if cols is None or any(c not in cols for c in need):
        return None
    m = cols["t_s"] >= 0
    if "at_rest" in cols:
        m &= cols["at_rest"] == 0
    return tuple(cols[c][m] for c in need)


#: f(z) is checked where at least this many trajectories reach the bin (issue 5's target)
F_CHECK_MIN_TRAJECTORIES = 4
#: issue 5's target for f(z): 10 % of the truth
F_CHECK_REL = 0.10
#: a bin off by more than that but within this many standard errors is noise-limited
F_CHECK_SIGMA = 2.0
#: ... and where the world's static force is above this [N] (a relative error of a force
#: still ramping in from 0 at the surface says little)
F_CHECK_MIN_N = 0.5


#: Bins of the true force of one section [N] in which the study reports the
#: photoelastic reading against the truth: the weak chains near the noise, the
#: calibrated middle, and loads where grains saturate (~7.5 N per grain).
READING_BINS_N = (0.01, 0.3, 1.0, 3.0, 8.0, math.inf)
#: The reading is taken on frames after impact and faster than this [m/s] (the
#: intruder moving, chains fresh).
READING_MIN_SPEED_M_S = 1.0


def _reading_by_level(group, truths: dict, columns) -> list:
    """Measured over true section force by true force level, pooled over a group's runs.

    Parameters
    ----------
    group : Group
    truths : dict
        Each run's ``truth.csv`` columns (:func:`_truths_of_runs`).
    columns : tuple of str
        The section columns pooled (``F_left_N``, ``F_right_N``, or ``F_tip_N``).

    Returns
    -------
    list of (float, int)
        Per bin of :data:`READING_BINS_N`: the ratio of the sums (NaN without
        frames) and the number of section-frames.
    """
    import numpy as np

    edges = np.asarray(READING_BINS_N)
    meas = np.zeros(len(edges) - 1)
    true = np.zeros(len(edges) - 1)
    count = np.zeros(len(edges) - 1, int)
    for run in group.runs:
        cols = truths.get(run.name)
        if cols is None or "vz_m_s" not in cols:
            continue
        moving = (cols["t_s"] > 0) & (cols["vz_m_s"] > READING_MIN_SPEED_M_S)
        for c in columns:
            if c not in cols or c not in run.columns:
                continue
            t, m = cols[c], run.columns[c]
            ok = moving & np.isfinite(m) & np.isfinite(t)
            j = np.searchsorted(edges, t[ok], side="right") - 1
            inside = (j >= 0) & (j < len(count))
            np.add.at(meas, j[inside], m[ok][inside])
            np.add.at(true, j[inside], t[ok][inside])
            np.add.at(count, j[inside], 1)
    return [(float(a / b) if b > 0 else float("nan"), int(n))
            for a, b, n in zip(meas, true, count)]


def _group_with_truth(group, truths: dict, keys=None):
    """The group with its runs' columns ``keys`` (all, by default) taken from their truth.

    Each run keeps its own frames, stop and other columns; runs without a truth (or
    without one of ``keys``) are left out. None when no run is left.
    """
    from dataclasses import replace

    runs = []
    for run in group.runs:
        cols = truths.get(run.name)
        if cols is None or (keys is not None and any(k not in cols for k in keys)):
            continue
        taken = cols if keys is None else {k: cols[k] for k in keys}
        runs.append(replace(run, columns={**run.columns, **taken}))
    return replace(group, runs=runs) if runs else None


def _force_law_of_truth(res, params, truths: dict):
    """The group's force law fitted to its runs' true depth, speed and acceleration."""
    from .fit.compare import group_force_law

    group = _group_with_truth(res.group, truths, ("z_m", "vz_m_s", "az_m_s2"))
    return None if group is None else group_force_law(group, params)


def _f_check(law, truths: dict) -> tuple[float, float, int, int, int]:
    """Largest and median relative error of a fitted f(z) against the truth's, the
    number of bins checked, within 10 %, and within 10 % or 2 standard errors."""
    import numpy as np

    if law is None:
        return float("nan"), float("nan"), 0, 0, 0
    keep = np.asarray(law.n) >= F_CHECK_MIN_TRAJECTORIES
    if not keep.any():
        return float("nan"), float("nan"), 0, 0, 0
    best = None
    for cols in truths.values():         # the deepest run's truth covers every bin
        if "f_N" not in cols:
            continue
        m = cols["t_s"] >= 0
        if best is None or np.nanmax(cols["z_m"][m]) > np.nanmax(best[0]):
            best = (cols["z_m"][m], cols["f_N"][m])
    if best is None:
        return float("nan"), float("nan"), 0, 0, 0
    order = np.argsort(best[0])
    f_true = np.interp(np.asarray(law.z_m)[keep], best[0][order], best[1][order])
    f_meas = np.asarray(law.f_N)[keep]
    sel = f_true > F_CHECK_MIN_N
    if not sel.any():
        return float("nan"), float("nan"), 0, 0, 0
    rel = np.abs(f_meas[sel] / f_true[sel] - 1.0)
    sigma = np.abs(f_meas[sel] - f_true[sel]) / np.asarray(law.f_err_N)[keep][sel]
    within = rel <= F_CHECK_REL
    return (float(100 * rel.max()), float(100 * np.median(rel)), int(sel.sum()),
            int(within.sum()), int((within | (sigma <= F_CHECK_SIGMA)).sum()))


def _truth_columns(path: Path, n_rows: int) -> dict | None:
    """The columns of a ``truth.csv`` as float arrays, ``None`` if unreadable or its
    rows are not the run's frames; the force columns less what no chain shows."""
    import numpy as np
    import pandas as pd
    try:
        tab = pd.read_csv(path)
    except (OSError, ValueError):
        return None
    if len(tab) != n_rows:
        return None
    cols = {c: tab[c].to_numpy(dtype=float) for c in tab.columns
            if tab[c].dtype.kind in "fiub"}
    if "F_z_N" in cols and "F_z_unseen_N" in cols:     # collisions whose chain is not drawn
        cols["F_z_N"] = cols["F_z_N"] - np.nan_to_num(cols["F_z_unseen_N"])
    return cols


def _truths_of_runs(out: Path, group) -> dict:
    """Each run's ``truth.csv`` (:func:`_truth_columns`), read once, by run name; runs
    whose truth is unreadable or not frame for frame are left out."""
    truths = {}
    for run in group.runs:
        n = len(next(iter(run.columns.values()))) if run.columns else 0
        cols = _truth_columns(out / "stacks" / Path(run.path).name / "truth.csv", n)
        if cols is not None:
            truths[run.name] = cols
    return truths


def _photo_drag_of_truth(res, params, truths: dict) -> tuple[float, float]:
    """Sides' and tip's photoelastic drag of a group fitted to its true chain forces."""
    from .fit.compare import group_photo_drag
    from .fit.photodrag import photo_drag_group

    # the run's own frames and stop, the truth's forces and motion
    group = _group_with_truth(res.group, truths)
    if group is None:
        return float("nan"), float("nan")
    photo = photo_drag_group(list(group_photo_drag(group, params, res.force_law).values()))
    return photo.h_side_kg_m, photo.h_tip_kg_m


def truth_checks(out: Path, result) -> list[TruthCheck]:
    """The fit of each group against the rendered stacks' truth (``truth.csv``, ``world.json``).

    The realised growth rate of a trajectory is the fit of :mod:`photoimpact.fit`
    applied to its *true* tilt against its true depth, with the group's measured
    inputs (:func:`photoimpact.fit.compare.fit_run_rotation`): what the video would
    give with a perfect tracker. The synthetic world's static force (110 N/m) grows
    well above m g, so the model's lambda+ (which neglects that term) is not what
    the trajectories realise; the video is checked against the realised rate.

    Parameters
    ----------
    out : Path
        Study folder (``stacks/<run>/truth.csv`` and ``world.json``).
    result : FitResult

    Returns
    -------
    list of TruthCheck
        Groups with at least one readable world; empty when none.
    """
    import numpy as np

    from .fit.compare import fit_run_rotation
    from .model import ModelParameters, TipLaw, lambda_roots, predict

    checks = []
    for res in result.groups:
        worlds = []
        for run in res.group.runs:
            w = out / "stacks" / Path(run.path).name / "world.json"
            try:
                worlds.append(json.loads(w.read_text()))
            except (OSError, ValueError):
                continue
        if not worlds:
            continue
        world = worlds[0]
        derived, par = world.get("derived", {}), world.get("parameters", {})
        check = TruthCheck(res.name, res.force_law.h0_kg_m,
                           float(derived.get("h0_kg_m", float("nan"))), runs=[])
        try:
            row = predict(res.group.geometry, ModelParameters(
                b0_kg_m2=float(par["b0_kg_m2"]),
                tip=TipLaw(float(par["tip_a_kg_m"]), float(par["tip_b"]))))
            check.lambda_model_world_per_m = lambda_roots(row["h0_model_kg_m"],
                                                          res.group.mass_kg,
                                                          row["gamma_per_m2"])[0]
        except (KeyError, TypeError, ValueError):
            pass
        check.lambda_model_per_m = res.lambda_model_per_m
        truths = _truths_of_runs(out, res.group)
        (check.f_err_max_pct, check.f_err_median_pct, check.f_bins, check.f_bins_within,
         check.f_bins_within_err) = _f_check(res.force_law, truths)
        _, _, check.f_bins_true_kin, check.f_bins_within_true_kin, _ = _f_check(
            _force_law_of_truth(res, result.params, truths), truths)
        check.h_side_photo_kg_m = res.photo.h_side_kg_m
        check.h_tip_photo_kg_m = res.photo.h_tip_kg_m
        check.h_side_truth_kg_m, check.h_tip_truth_kg_m = _photo_drag_of_truth(
            res, result.params, truths)
        check.reading_sides = _reading_by_level(res.group, truths, ("F_left_N", "F_right_N"))
        if res.group.intruder.has_tip:
            check.reading_tip = _reading_by_level(res.group, truths, ("F_tip_N",))
        for run in res.group.runs:
            fit = res.rotation.get(run.name)
            if fit is None or not fit.measured:
                continue
            cols = _truth_moving(truths.get(run.name))
            if cols is None:
                continue
            true = fit_run_rotation(res, result.params, *cols, v0_m_s=run.v0_m_s,
                                    gravity_m_s2=run.gravity_m_s2)
            check.runs.append((run.name, fit.lambda_plus_per_m, true.lambda_plus_per_m))
        pairs = [(m, r) for _, m, r in check.runs if np.isfinite(r)]
        if pairs:
            check.lambda_measured_per_m = float(np.mean([m for m, _ in pairs]))
            check.lambda_realised_per_m = float(np.mean([r for _, r in pairs]))
            check.n_lambda = len(pairs)
        checks.append(check)
    return checks


def b0_of_truth(result, checks: list[TruthCheck]) -> float:
    """B0 by the fit's route with each group's input taken from the truth.

    The groups and the fit are the measured B0's (:func:`photoimpact.fit.compare.b0_input`,
    :func:`photoimpact.fit.compare.fit_b0`); a group that entered with its h0 enters with
    the world's h0, one that entered with its photoelastic side drag with that drag fitted
    the same way to its true chain forces (:attr:`TruthCheck.h_side_truth_kg_m`). NaN
    when a group used has no such value.
    """
    from .fit.compare import fit_b0

    by_name = {c.group: c for c in checks}
    xs, ys = [], []
    for res in result.groups:
        source = res.b0_input_source
        if not source:
            continue
        c = by_name.get(res.name)
        if c is None:
            return float("nan")
        y = c.h0_world_kg_m if source == "h0" else c.h_side_truth_kg_m
        if not y == y:
            return float("nan")
        xs.append(res.I_m)
        ys.append(y)
    if not xs:
        return float("nan")
    return fit_b0(xs, ys, [float("nan")] * len(xs))[0]


def truth_table(checks: list[TruthCheck]) -> str:
    """Markdown table of :func:`truth_checks`."""
    def pct(a, b):
        return f"{100.0 * (a / b - 1.0):+.1f} %" if (a == a and b == b and b) else "—"

    def num(x, fmt):
        return format(x, fmt) if x == x else "—"

    lines = ["| group | h0 [kg/m] | h0 world [kg/m] | error | λ+ measured [1/m] | "
             "λ+ realised (truth, same fit) [1/m] | error | λ+ model, measured constants | "
             "λ+ model, world's constants |",
             "|---|---|---|---|---|---|---|---|---|"]
    for c in checks:
        lines.append(f"| {c.group} | {num(c.h0_kg_m, '.4f')} | {num(c.h0_world_kg_m, '.4f')} | "
                     f"{pct(c.h0_kg_m, c.h0_world_kg_m)} | {num(c.lambda_measured_per_m, '.2f')}"
                     f" ({c.n_lambda}) | {num(c.lambda_realised_per_m, '.2f')} | "
                     f"{pct(c.lambda_measured_per_m, c.lambda_realised_per_m)} | "
                     f"{num(c.lambda_model_per_m, '.2f')} | "
                     f"{num(c.lambda_model_world_per_m, '.2f')} |")
    lines += ["", f"| group | f(z) bins (n ≥ {F_CHECK_MIN_TRAJECTORIES}, true f > {F_CHECK_MIN_N:g} N) | "
              f"within {100 * F_CHECK_REL:g} % | within it or {F_CHECK_SIGMA:g} σ | "
              "error, median | error, largest | same fit on the true kinematics: within "
              f"{100 * F_CHECK_REL:g} % |", "|---|---|---|---|---|---|---|"]
    for c in checks:
        lines.append(f"| {c.group} | {c.f_bins} | {c.f_bins_within} | {c.f_bins_within_err} | "
                     f"{num(c.f_err_median_pct, '.1f')} % | {num(c.f_err_max_pct, '.1f')} % | "
                     f"{c.f_bins_within_true_kin} of {c.f_bins_true_kin} |")
    lines += ["", "f(z) against the world's static force at each bin's depth (`truth.csv`); "
              "σ: the bin's standard error. The last column fits the runs' true depth, speed "
              "and acceleration the same way: where it meets the target and the video does "
              "not, what is missing is the acceleration's accuracy while the nose enters the "
              "bed (a slowly varying pose error of a few hundredths of a pixel, twice "
              "differentiated), not the fit's."]
    lines += ["", "| group | h_side photo [kg/m] | h_side truth (same fit) [kg/m] | error | "
              "h_tip photo [kg/m] | h_tip truth (same fit) [kg/m] | error |",
              "|---|---|---|---|---|---|---|"]
    for c in checks:
        lines.append(f"| {c.group} | {num(c.h_side_photo_kg_m, '.4f')} | "
                     f"{num(c.h_side_truth_kg_m, '.4f')} | "
                     f"{pct(c.h_side_photo_kg_m, c.h_side_truth_kg_m)} | "
                     + (f"{num(c.h_tip_photo_kg_m, '.4f')} | {num(c.h_tip_truth_kg_m, '.4f')} | "
                        f"{pct(c.h_tip_photo_kg_m, c.h_tip_truth_kg_m)} |"
                        if c.h_tip_truth_kg_m else "— | — | — |"))
    lines += ["", "Photoelastic drag against the truth: the same fit applied to the true chain "
              "forces (`truth.csv`, less the collisions whose chain is not drawn). G² saturates "
              "above ~7.5 N per grain, so fast blunt noses read low (README, *Why a curve*)."]
    bins = list(READING_BINS_N)
    heads = [f"{a:g}–{b:g} N" if math.isfinite(b) else f"> {a:g} N"
             for a, b in zip(bins[:-1], bins[1:])]
    lines += ["", "| group | section | " + " | ".join(heads) + " |",
              "|---|---|" + "---|" * len(heads)]
    for c in checks:
        for part, reading in (("sides", c.reading_sides), ("tip", c.reading_tip)):
            if reading and any(n for _, n in reading):
                lines.append(f"| {c.group} | {part} | " + " | ".join(
                    f"{r:.2f} ({n})" if n else "—" for r, n in reading) + " |")
    lines += ["", "The photoelastic reading by true force level: measured over true force of "
              "one section (left and right pooled as the sides), summed over the frames whose "
              "true force falls in the bin (number of section-frames in brackets; frames after "
              "impact, v > 1 m/s). Weak sections read low (G² grows as ~F³ near the noise, "
              "which hides the weakest grains), saturated ones too."]
    lines += ["", "λ+ realised: the same fit applied to each measured trajectory's true tilt "
              "and depth (`truth.csv`), averaged like the measured one (number of trajectories "
              "in brackets). The world's static force grows to several m g late in a run, the "
              "term the model's λ+ neglects, so realised and model rates differ by a few per "
              "cent."]
    return "\n".join(lines)


def _synthetic_truth(out: Path, recipe: Recipe) -> str:
    """One line on the world parameters the rendered stacks were made with, if any."""
    values = set()
    for t in recipe.trajectories:
        w = out / "stacks" / t.name / "world.json"
        if w.is_file():
            try:
                world = json.loads(w.read_text())
            except ValueError:
                continue
            p = world.get("parameters", {})
            values.add((p.get("b0_kg_m2"), p.get("tip_a_kg_m"), p.get("tip_b")))
    if len(values) != 1:
        return ""
    b0, a, b = values.pop()
    return (f"The rendered stacks were made with B0 = {b0} kg/m² and tip law a = {a} kg/m, "
            f"b = {b}.")
