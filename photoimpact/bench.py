"""Run time against error on synthetic stacks with truth (``photoimpact bench``, issue 6).

What one run does
-----------------
1. **Stacks.** Renders synthetic impacts with their truth (:mod:`photoimpact.synth`)
   into a cache folder, once, and calibrates each (:func:`photoimpact.calibration.calibrate_files`):
   by default the paper's camera (584 x 256 px, 0.5 mm/px, 40 kHz) and its s = 1.5
   triangle at 3.55 and 3.0 m/s; ``quick`` renders small stacks (1 mm/px, 10 kHz,
   288 x 128 px) instead.
2. **Floor.** In a fresh process, page cache warm: one pass that only reads every
   frame, every byte loaded as uint64 words and summed (the physical floor of a job
   that must see every frame), timed two ways and the faster kept: memory-mapped
   chunks of :func:`photoimpact.frames.open_frames`, and positional reads
   (:meth:`~photoimpact.frames.FrameStack.read_rows` of whole frames,
   :data:`FLOOR_READ_FRAMES` at a time, into one buffer), which the pipeline uses
   for the rows around the intruder and which on this machine usually cost less than
   mapping the pages; and the peer a lab would use today, pepe-granular's G2
   (``gSquared``) on the same whole frames, as read.
3. **Sweep.** For every setting of :data:`SWEEP` a fresh process runs
   :func:`photoimpact.process.process_stack` on each stack twice and reports the
   second run (compiled kernels loaded, page cache warm): wall seconds per 1,000
   frames and frames/s of each stage (``run.json`` ``timings_s``) and of the whole,
   and the peak resident memory (the process's own and its workers' largest).
   The sweep is passed ``rounds`` times, every other pass backwards (a machine
   whose speed drifts through the sweep then favours neither end of it). In each pass
   every setting is also timed against the default in one more fresh process, which
   runs the two by turns, ``pairs`` pairs of runs after one run of each
   (:func:`paired_ratios`); the setting's *default time* is the median of all its pairs'
   ratios. A pair is timed within seconds, at one speed of the machine: the same
   setting in fresh processes timed side by side spread by 14-22 % over three passes,
   a pair's ratio by ~7 %. The read-only floor is timed just before each setting (the
   setting's *floor time*, the same over the floor), and just after the default;
   each setting and the floor keep their fastest. The floor is a poor yardstick of the machine's drift: it copies
   memory, and on this machine the copy's speed held (31-33 us a frame) while the
   pipeline's halved and came back within minutes (104 against 177-242 us a frame on
   two threads), other tenants taking compute and memory bandwidth by turns (a 64 MB
   copy ran at 7.4 and at 23.9 GB/s minutes apart). The ratio to the floor is printed twice:
   the fastest default over the fastest floor, and paired, each pass's default over
   the mean of the two floor passes around it (the median over the passes): this
   machine's speed drifts by tens of per cent within minutes, and a pair is timed at
   one speed.
4. **Errors** of the SPEC quantities against ``truth.csv`` (the pipeline never
   reads it): x, z and theta RMS over the moving frames, v0, vz and az (away from
   the first and last 2 ms), the slope of the low-passed F_z against the truth's
   while v > 2.5 m/s, the mean cluster size; with ``with_fit`` also h0 and lambda+
   from :func:`photoimpact.fit.run_fit` on a small ensemble against the synthetic
   world's values (``world.json``). The *combined error* is the RMS of each error
   over its target (:data:`TARGETS`, the process and fit issues): 1 means "on
   target on average".
5. **Pareto front**, marked ``*``, among the settings that measure every frame: a
   setting is on it when no other is as fast, holds as little memory (peak RSS of
   its processes, the kept workers' included) and is at least as accurate in *every*
   error column (each error over its target): processes kept beside the main one
   are faster than its threads and hold more memory, a trade, not a win. The combined error, which the plot
   shows against the time, averages the columns: a setting can match another's
   while it is twice as far off in v0 and 40 % in z (fewer pose probes: their
   errors are far below their targets, the cluster size and F_z slope near
   theirs), and a front on the combined error alone counted it as good as the
   other. Those that measure the forces and
   cluster sizes on every n-th frame only (``region_stride``) are marked ``s`` and
   kept off the front: ``trajectory.csv`` promises a measurement per frame, and
   theirs interpolates three frames in four. The bench cannot see what that
   loses, because the synthetic chain forces change smoothly (on the bench stacks
   0.09 N RMS from frame to frame, against 0.36 N of per-frame measurement noise,
   so interpolating even lowers the per-frame error), while in a real bed "the force
   is spatio-temporally highly fluctuating due to intermittent emission of acoustic
   energy" along the chains (Clark, Petersen & Behringer, Sec. I). A setting beats
   another only by more than the run's resolution: default times within the *timing resolution* (:func:`timing_resolution`:
   two standard errors of a setting's median pair ratio, the median over the settings,
   printed) and errors within :data:`COMBINED_ERROR_RESOLUTION` of their
   targets count as equal (h0 and lambda+ within the fit's own standard error, when
   larger: :func:`error_resolution`). A machine whose speed drifts by tens of per cent through a sweep
   otherwise puts a setting doing the same work as another on or off the front by
   chance. The table goes to ``bench.csv``, the plot to ``bench.png``.

Example
-------
::

    photoimpact bench --out bench_out            # realistic stacks, ~10 minutes
    photoimpact bench --quick --out bench_out    # small stacks, ~2.5 minutes
"""

from __future__ import annotations

import csv
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .outputs import write_atomic

#: Scene of the benchmark stacks: the paper's s = 1.5 triangle on its camera.
DEFAULT_SCENE = Path(__file__).resolve().parents[1] / "pipelines" / "triangle_s1.5.toml"
#: (v0 [m/s], seed) of the sweep's stacks.
SWEEP_STACKS = ((3.55, 1), (3.0, 2))
#: (v0 [m/s], seed) of the ensemble that ``with_fit`` fits: fast enough that the tilt grows
#: enough for the fit to measure lambda+ (by 1.5 over its exponential part).
FIT_STACKS = ((4.5, 11), (5.25, 12), (6.0, 13))
#: Small stacks of ``quick``: the tests' camera (1 mm/px, 5 px per grain, 10 kHz).
QUICK_CAMERA = dict(fps=10000.0, m_per_px=1.0e-3, surface_row=60.0)
QUICK_SIZE_PX = (288, 128)
#: Pairs of runs (the default's and a setting's, by turns in one process) a pass times
#: each setting with against the default (:func:`paired_ratios`): with a pair's ratio
#: scattered by ~7 % here, three passes' 12 pairs put the median within ~5 % (2 standard
#: errors), against the 14-22 % spread of fresh processes timed side by side.
DEFAULT_PAIRS = 4
#: The timing resolution is this many standard errors of each setting's median ratio to
#: the default (:func:`timing_resolution`).
TIMING_RESOLUTION_SIGMAS = 2.0
#: Standard error of the median of n normal values, times sqrt(n), in units of their
#: standard deviation: sqrt(pi / 2) (asymptotic).
MEDIAN_SE_FACTOR = math.sqrt(math.pi / 2.0)
#: Frames a positional read of the floor takes at a time: a buffer that stays in the
#: caches (16 frames of 584 x 256 uint16 read ~35 % faster than 128 on this machine).
FLOOR_READ_FRAMES = 16
#: Targets of the process issue (x, z: 0.1 px; theta: 0.05 deg; v0: 0.5 %; vz: 1 % of
#: v0; az: 5 % of the peak; F_z slope: 5 %; cluster size: 15 %) and of the fit issue
#: (h0 and lambda+ from the fit: 10 %); the combined error divides by these.
TARGETS = {"x_rms_px": 0.1, "z_rms_px": 0.1, "theta_rms_deg": 0.05, "v0_err_pct": 0.5,
           "vz_rms_pct": 1.0, "az_rms_pct": 5.0, "fz_slope_err_pct": 5.0,
           "cluster_err_pct": 15.0, "h0_err_pct": 10.0, "lambda_err_pct": 10.0}
#: Errors closer than this, in units of their targets, count as equal on the Pareto
#: front: the table's precision, 1 % of each target (1 = on target).
COMBINED_ERROR_RESOLUTION = 0.01
#: Peak memories closer than this (relative) count as equal on the Pareto front: the
#: same setting's peak RSS moves by a few per cent from run to run.
MEMORY_RESOLUTION = 0.05
#: Error columns measured by a fit on a small ensemble, and the key of their standard error
#: (the fit's own, in the same unit): two settings whose h0 differ by less than the fit
#: can resolve are not told apart by it. On the bench's five-stack ensemble h0's
#: standard error is 0.55-1.2 % of h0 (the cutoff settings), against differences of
#: 0.1-0.2 % between settings that change nothing late in the run.
FIT_SIGMA_KEYS = {"h0_err_pct": "h0_sigma_pct", "lambda_err_pct": "lambda_sigma_pct"}
#: The plot's lower panel shows the settings whose combined error is within this
#: fraction of the default's (most of the sweep: they differ in columns the RMS hides).
PLOT_ZOOM_FRACTION = 0.1
#: Frames dropped at both ends of the motion for the az error [s] (process issue).
AZ_END_S = 2.0e-3
#: Low-pass of the F_z comparison (the tests' 2nd-order Butterworth at 100 Hz).
FZ_LOWPASS_HZ = 100.0
FZ_MIN_SPEED_M_S = 2.5
#: Stages reported per row (run.json ``timings_s``).
STAGES = ("read", "background", "pose", "kinematics", "forces", "clusters")

#: The settings swept: (name, ProcessSettings overrides); ``n_probes`` sets the pose
#: tracker's probe count through its point spacing.
SWEEP = (
    ("default", {}),
    ("1 core", {"workers": 1}),
    ("fork processes", {"backend": "fork"}),
    ("kept processes", {"backend": "pool"}),
    ("probes 60", {"n_probes": 60}),
    ("probes 240", {"n_probes": 240}),
    ("pose 2 fine steps", {"pose": {"fine_iterations": 2}}),
    ("margin 1.0 px", {"region_margin_px": 1.0}),
    ("margin 2.5 px", {"region_margin_px": 2.5}),
    ("bands 0.75 d", {"region_scale": 0.75}),
    ("bands 1.5 d", {"region_scale": 1.5}),
    ("chunk 128", {"chunk_frames": 128}),
    ("chunk 1024", {"chunk_frames": 1024}),
    ("cutoff 100 Hz", {"cutoff_hz": 100.0}),
    ("cutoff 400 Hz", {"cutoff_hz": 400.0}),
    ("G2 float64", {"g2_precision": "float64"}),
    ("background 16", {"background_frames": 16}),
    ("background 201", {"background_frames": 201}),
    ("noise model 64", {"noise_frames": 64}),
    ("forces every 2nd", {"region_stride": 2}),
    ("forces every 4th", {"region_stride": 4}),
)
#: The sweep of ``quick``.
QUICK_SWEEP = ("default", "1 core", "probes 60", "margin 2.5 px", "cutoff 400 Hz",
               "G2 float64", "background 16", "forces every 4th")


# --------------------------------------------------------------------------- stacks

@dataclass(frozen=True)
class Stack:
    """A rendered, calibrated stack with its truth."""

    path: Path

    @property
    def frames(self) -> Path:
        return self.path / "frames.tif"

    @property
    def scene(self) -> Path:
        return self.path / "scene.toml"

    @property
    def calibration(self) -> Path:
        return self.path / "calibration.toml"

    @property
    def truth(self) -> Path:
        return self.path / "truth.csv"

    def n_frames(self) -> int:
        with open(self.path / "world.json") as fh:
            return int(json.load(fh)["frame"]["n_frames"])


def _complete(d: Path) -> bool:
    """A cached stack is complete, and its calibration frames are the present
    renderer's (grains loaded in chains: ``world.json`` records each one's chain)."""
    if not all((d / f).is_file() for f in ("frames.tif", "scene.toml", "truth.csv",
                                            "calibration.toml", "world.json")):
        return False
    try:
        world = json.loads((d / "world.json").read_text())
    except (OSError, ValueError):
        return False
    return "chain" in world.get("calibration", {})


def render_stacks(cache: Path, scene_path: Path, specs, *, quick: bool,
                  duration_s: float | None = None, say=print) -> list[Stack]:
    """Render (if not cached) and calibrate (always) one stack per ``(v0, seed)``."""
    from .calibration import calibrate_files
    from .scene import load_scene
    from .synth.driver import scene_with_overrides, synthesize

    scene = load_scene(scene_path)
    kw = {}
    tag = "real"
    if quick:
        scene = scene_with_overrides(scene, **QUICK_CAMERA)
        kw = dict(height_px=QUICK_SIZE_PX[0], width_px=QUICK_SIZE_PX[1])
        tag = "quick"
    out = []
    for v0, seed in specs:
        name = f"{scene_path.stem}_{tag}_v{v0:g}_s{seed}" + (f"_d{duration_s:g}" if duration_s
                                                            else "")
        d = cache / name
        if not _complete(d):
            say(f"rendering {d} ...")
            synthesize(scene, v0, seed, d, progress=False, duration_s=duration_s, **kw)
        # calibrated on every run, cached or not: the calibration is the code under test
        # (a cached one would carry an older version's curve)
        calibrate_files(d / "calibration.tif", d / "calibration.csv", d / "scene.toml",
                        d / "calibration.toml", log=None)
        out.append(Stack(d))
    return out


def warm_page_cache(path: Path) -> None:
    """Read a file once so that the timed passes find it in the page cache."""
    with open(path, "rb") as fh:
        while fh.read(1 << 24):
            pass


# --------------------------------------------------------------------------- errors

def errors_against_truth(out_dir: Path, stack: Stack) -> dict:
    """Errors of one run's reports against the stack's truth (module docstring, step 4)."""
    import pandas as pd
    from scipy.signal import butter, sosfiltfilt

    traj = pd.read_csv(out_dir / "trajectory.csv")
    run = json.loads((out_dir / "run.json").read_text())
    truth = pd.read_csv(stack.truth)
    m_per_px, fps = float(run["m_per_px"]), float(run["fps"])
    after = truth.t_s.to_numpy() >= 0
    moving = after & (truth.at_rest.to_numpy() == 0) & np.isfinite(traj.z_m.to_numpy())

    def rms(a, b, sel):
        d = (np.asarray(a, float) - np.asarray(b, float))[sel]
        return float(np.sqrt(np.mean(d ** 2))) if d.size else float("nan")

    e = {"x_rms_px": rms(traj.x_m, truth.x_m, moving) / m_per_px,
         "z_rms_px": rms(traj.z_m, truth.z_m, moving) / m_per_px,
         "theta_rms_deg": math.degrees(rms(traj.theta_rad, truth.theta_rad, moving))}
    v0_true = float(np.interp(0.0, truth.t_s, truth.vz_m_s))
    e["v0_err_pct"] = 100.0 * abs(run["v0_m_s"] / v0_true - 1.0)
    e["vz_rms_pct"] = 100.0 * rms(traj.vz_m_s, truth.vz_m_s, moving) / v0_true
    t = truth.t_s.to_numpy()
    t_end = t[moving].max() if moving.any() else 0.0
    mid = moving & (t > AZ_END_S) & (t < t_end - AZ_END_S)
    peak = float(np.max(np.abs(truth.az_m_s2.to_numpy()[moving]))) if moving.any() else 1.0
    e["az_rms_pct"] = 100.0 * rms(traj.az_m_s2, truth.az_m_s2, mid) / peak
    if "F_z_N" in traj:
        fast = (truth.vz_m_s.to_numpy() > FZ_MIN_SPEED_M_S) & (t > 0)
        sos = butter(2, FZ_LOWPASS_HZ, fs=fps, output="sos")
        meas = sosfiltfilt(sos, np.nan_to_num(traj.F_z_N.to_numpy()))[fast]
        true = sosfiltfilt(sos, truth.F_z_N.to_numpy())[fast]
        slope = float(np.sum(meas * true) / np.sum(true * true))
        e["fz_slope"] = slope
        e["fz_slope_err_pct"] = 100.0 * abs(slope - 1.0)
    if "cluster_size" in traj:
        rel = np.nanmean(traj.cluster_size) / np.nanmean(truth.cluster_size) - 1.0
        e["cluster_err_pct"] = 100.0 * abs(float(rel))
    return e


def fit_errors(fit_dir: Path, stacks: list[Stack]) -> dict:
    """h0 and lambda+ of ``fit`` against the synthetic world (one group)."""
    import pandas as pd
    rows = pd.read_csv(fit_dir / "summary.csv")
    world = json.loads((stacks[0].path / "world.json").read_text())["derived"]
    out = {}
    if len(rows):
        h0 = float(rows.h0_kg_m.iloc[0])
        lam = float(rows.lambda_plus_per_m.iloc[0])
        out["h0_kg_m"] = h0
        out["h0_err_pct"] = 100.0 * abs(h0 / world["h0_kg_m"] - 1.0)
        out["h0_sigma_pct"] = 100.0 * float(rows.h0_err_kg_m.iloc[0]) / world["h0_kg_m"]
        out["lambda_plus_per_m"] = lam
        out["lambda_err_pct"] = 100.0 * abs(lam / world["lambda_plus_model_per_m"] - 1.0)
        out["lambda_sigma_pct"] = (100.0 * float(rows.lambda_plus_err_per_m.iloc[0])
                                   / world["lambda_plus_model_per_m"])
    return out


def combined_error(errors: dict) -> float:
    """RMS of each error over its target (:data:`TARGETS`), over the errors present."""
    terms = [errors[k] / v for k, v in TARGETS.items()
             if k in errors and np.isfinite(errors[k])]
    return float(np.sqrt(np.mean(np.square(terms)))) if terms else float("nan")


def dominators(times, errors, time_tol: float = 0.0, error_tol=0.0, memory=None,
               memory_tol: float = 0.0) -> np.ndarray:
    """``out[j, i]`` True when point ``j`` beats point ``i`` (:func:`pareto_front`)."""
    t = np.asarray(times, float)
    e = np.asarray(errors, float)
    if e.ndim == 1:
        e = e[:, None]
    valid = np.isfinite(t) & np.isfinite(e).any(axis=1)
    e = np.where(np.isfinite(e), e, np.inf)
    tol = np.broadcast_to(np.asarray(error_tol, float), e.shape[1:])
    m = np.zeros(len(t)) if memory is None else np.asarray(memory, float)
    if not np.isfinite(m).all():
        m = np.zeros(len(t))          # memory not measured for every point: not compared
    out = np.zeros((len(t), len(t)), bool)
    for i in np.flatnonzero(valid):
        no_worse = (valid & (t <= t[i] * (1.0 + time_tol)) & (e <= e[i] + tol).all(axis=1)
                    & (m <= m[i] * (1.0 + memory_tol)))
        better = ((t < t[i] * (1.0 - time_tol)) | (e < e[i] - tol).any(axis=1)
                  | (m < m[i] * (1.0 - memory_tol)))
        out[:, i] = no_worse & better
    return out


def pareto_front(times, errors, time_tol: float = 0.0, error_tol=0.0, memory=None,
                 memory_tol: float = 0.0) -> np.ndarray:
    """True for the points no other point beats in time, memory and error.

    Point ``j`` beats point ``i`` when it is no worse in time, memory or any error,
    each within its resolution (``t_j <= t_i (1 + time_tol)``, ``m_j <= m_i (1 +
    memory_tol)``, ``e_j <= e_i + error_tol`` in every error column), and better in
    one beyond it (``t_j < t_i (1 - time_tol)``, ``m_j < m_i (1 - memory_tol)`` or
    ``e_j < e_i - error_tol`` in some column). With the tolerances 0, no memory and
    one error column this is the plain front.

    Parameters
    ----------
    times : array_like (n,)
        Each point's time (non-finite: never on the front, beats none).
    errors : array_like (n,) or (n, m)
        Each point's error, or its ``m`` errors (NaN in a column: worse than any
        number there; a point with no finite error is never on the front).
    time_tol : float
        Relative resolution of the times (:func:`timing_resolution`).
    error_tol : float or array_like (m,)
        Absolute resolution of the errors (of each column).
    memory : array_like (n,), optional
        Each point's peak memory (compared only when every point has one).
    memory_tol : float
        Relative resolution of the memory.
    """
    t = np.asarray(times, float)
    e = np.asarray(errors, float)
    valid = np.isfinite(t) & np.isfinite(e.reshape(len(t), -1)).any(axis=1)
    return valid & ~dominators(times, errors, time_tol, error_tol, memory,
                               memory_tol).any(axis=0)


def timing_resolution(rows) -> float:
    """Relative resolution of the times the front compares (:func:`front_times`).

    Against the default (:meth:`Row.default_time`, the ratios of pairs of runs timed by
    turns in one process, :func:`paired_ratios`): the median over the settings of
    :data:`TIMING_RESOLUTION_SIGMAS` standard errors of each one's median ratio, from
    the ratios' scatter (``sqrt(pi / 2) * 1.4826 * MAD / sqrt(n)``, relative to the median;
    the default itself, 1 by definition, left out). Against the read-only floor timed
    just before each setting (:meth:`Row.floor_time`) or by wall time, one time a pass:
    the median over the settings timed in more than one pass of the spread of their
    passes, ``(slowest - fastest) / fastest``. 0 when nothing was timed twice (the
    plain front).

    The same setting timed twice differs by the machine's drift and the other load on
    it; a setting that is faster than another by less than that is not measurably
    faster. The drift moves the floor with it: on this machine four passes of the
    default took 0.163-0.216 s per 1,000 frames (33 % apart) but 3.09-3.23 floors
    (4.5 %), and `probes 240` 0.181-0.242 s but 3.32-3.68 floors, 9 % above the
    default's; fresh processes timed side by side, each against the default in the
    other, spread by 14-22 % over three passes, pairs in one process by ~7 % a pair.
    """
    how = _time_basis(rows)
    if how == "default":
        from .kinematics import MAD_TO_SIGMA
        out = []
        for r in rows:
            x = np.asarray([v for v in r.default_ratios if np.isfinite(v)], float)
            if r.error or r.name == "default" or len(x) < 2:
                continue
            med = float(np.median(x))
            mad = float(np.median(np.abs(x - med)))
            if med > 0:
                out.append(TIMING_RESOLUTION_SIGMAS * MEDIAN_SE_FACTOR * MAD_TO_SIGMA * mad
                           / math.sqrt(len(x)) / med)
        return float(np.median(out)) if out else 0.0
    times = [r.floor_ratios if how == "floor" else r.walls for r in rows if not r.error]
    spreads = [(max(w) - min(w)) / min(w) for w in times if len(w) > 1 and min(w) > 0]
    return float(np.median(spreads)) if spreads else 0.0


def _time_basis(rows) -> str:
    """What the front's times are (:func:`front_times`): ``"default"`` when every row
    that ran was timed against the default by turns (:meth:`Row.default_time`),
    else ``"floor"`` when every one was against the read-only floor
    (:meth:`Row.floor_time`), else ``"wall"``."""
    ok = [r for r in rows if not r.error]
    if ok and all(np.isfinite(r.default_time()) for r in ok) \
            and any(r.name != "default" for r in ok):
        return "default"
    if ok and all(np.isfinite(r.floor_time()) for r in ok):
        return "floor"
    return "wall"


def front_times(rows) -> list[float]:
    """The times the front compares (:func:`_time_basis`)."""
    how = _time_basis(rows)
    return [r.default_time() if how == "default" else r.floor_time() if how == "floor"
            else r.s_per_kframe() for r in rows]


def _front_keys(rows) -> list[str]:
    """The error columns (:data:`TARGETS`) that some row has."""
    return [k for k in TARGETS if any(np.isfinite(r.errors.get(k, np.nan)) for r in rows)]


def error_resolution(rows) -> np.ndarray:
    """Resolution of each column of :func:`front_errors`, in units of its target:
    :data:`COMBINED_ERROR_RESOLUTION`, or for the fit's columns (:data:`FIT_SIGMA_KEYS`)
    the median over the rows of the fit's standard error when that is larger."""
    keys = _front_keys(rows)
    if not keys:
        return np.array([COMBINED_ERROR_RESOLUTION])
    out = np.full(len(keys), COMBINED_ERROR_RESOLUTION)
    for i, k in enumerate(keys):
        sig = [r.errors.get(FIT_SIGMA_KEYS[k], np.nan) for r in rows] if k in FIT_SIGMA_KEYS \
            else []
        sig = [x for x in sig if np.isfinite(x)]
        if sig:
            out[i] = max(out[i], float(np.median(sig)) / TARGETS[k])
    return out


def front_errors(rows) -> np.ndarray:
    """The error columns the front compares: each error over its target
    (:data:`TARGETS`; NaN where a row has none), the columns some row has; the
    combined error alone when no row has any."""
    keys = _front_keys(rows)
    if not keys:
        return np.array([[r.combined] for r in rows], float).reshape(len(rows), 1)
    return np.array([[r.errors.get(k, np.nan) / TARGETS[k] for k in keys] for r in rows],
                    float)


def mark_front(rows, time_tol: float = 0.0) -> None:
    """Set ``pareto`` on the rows of the front among those that measure every frame
    (module docstring, step 5): a row beats another when it is no slower, holds no
    more memory (:meth:`Row.memory_mb`) and is no worse in *every* error column
    (:func:`front_errors`), times within ``time_tol`` (relative), memories within
    :data:`MEMORY_RESOLUTION` and errors within their resolution
    (:func:`error_resolution`) counting as equal; subsampled rows are never on it. ``beaten_by`` lists, for each row, the
    names of the rows that beat it."""
    every = [r for r in rows if not r.subsampled]
    times = front_times(every)
    beats = dominators(times, front_errors(every), time_tol, error_resolution(every),
                       [r.memory_mb() for r in every], MEMORY_RESOLUTION)
    for r in rows:
        r.pareto = False
        r.beaten_by = []
    for i, r in enumerate(every):
        r.beaten_by = [every[j].name for j in np.flatnonzero(beats[:, i])]
        # (a row with no finite time or error is never on the front, as in pareto_front)
        r.pareto = not r.beaten_by and bool(np.isfinite(times[i]) and np.isfinite(r.combined))


# --------------------------------------------------------------------------- child processes

def _child(job: dict) -> dict:
    """Run one job in a fresh process: ``python -m photoimpact.bench JOB.json``."""
    cmd = [sys.executable, "-m", "photoimpact.bench", "--child"]
    with tempfile.TemporaryDirectory(prefix="photoimpact_bench_") as tmp:
        jpath = Path(tmp) / "job.json"
        rpath = Path(tmp) / "result.json"
        jpath.write_text(json.dumps(job))
        env = dict(os.environ)
        proc = subprocess.run(cmd + [str(jpath), str(rpath)], env=env, capture_output=True,
                              text=True)
        if proc.returncode != 0 or not rpath.is_file():
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
            raise RuntimeError(f"benchmark child failed ({job['kind']}): {tail[0]}")
        return json.loads(rpath.read_text())


def _cpu_s() -> float:
    """CPU seconds of this process (all its threads), of its reaped children and of the
    ``pool`` backend's live workers."""
    from .parallel import pool_usage
    a = resource.getrusage(resource.RUSAGE_SELF)
    b = resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime + pool_usage()[0]


def _peak_rss_mb() -> tuple[float, float]:
    """Peak RSS [MB] of this process, and of its workers: the largest reaped child's
    (the ``fork`` backend's), or the ``pool`` backend's live workers' summed."""
    from .parallel import pool_usage
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    return own, max(kids, pool_usage()[1])


def probe_spacing_px(scene, n_probes: int) -> float:
    """Pose probe spacing [px] that gives about ``n_probes`` probes on the outline."""
    from .geometry import IntruderGeometry
    poly = np.asarray(IntruderGeometry(scene.intruder).outline_body) / scene.camera.m_per_px
    perimeter = float(np.sum(np.hypot(*(np.roll(poly, -1, axis=0) - poly).T)))
    return perimeter / float(n_probes)


def _settings_for(overrides: dict, scene):
    """The :class:`~photoimpact.process.ProcessSettings` of a sweep setting on a scene
    (``n_probes`` becomes the pose tracker's point spacing)."""
    from .process import ProcessSettings
    kw = dict(overrides)
    n_probes = kw.pop("n_probes", None)
    if n_probes:
        kw["pose"] = {**kw.get("pose", {}), "point_spacing_px": probe_spacing_px(scene, n_probes)}
    return ProcessSettings(progress=False, **kw)


def _child_paired(job: dict) -> dict:
    """The default and a setting by turns in one process (:func:`paired_ratios`)."""
    from .commands.process import load_scene_with_calibration
    from .process import process_stack
    items = job["stacks"]
    scenes = [load_scene_with_calibration(it["scene"], it["calibration"]) for it in items]

    def run(overrides: dict, out_key: str) -> float:
        t = time.perf_counter()
        for it, scene in zip(items, scenes):
            process_stack(it["frames"], scene, it[out_key],
                          settings=_settings_for(overrides, scene))
        return time.perf_counter() - t

    setting = dict(job["settings"])
    run({}, "default_out")                 # kernels loaded, buffers made, for both
    run(setting, "out")
    ratios = []
    for k in range(int(job["pairs"])):
        if k % 2 == 0:
            d = run({}, "default_out")
            s = run(setting, "out")
        else:
            s = run(setting, "out")
            d = run({}, "default_out")
        ratios.append(s / d)
    return {"ratios": ratios}


def _child_process(job: dict) -> dict:
    t0 = time.perf_counter()
    from .commands.process import load_scene_with_calibration
    from .process import process_stack
    t_import = time.perf_counter() - t0
    overrides = dict(job["settings"])
    runs = []
    for item in job["stacks"]:
        scene = load_scene_with_calibration(item["scene"], item["calibration"])
        settings = _settings_for(overrides, scene)
        timed = []
        for _ in range(max(1, job.get("repeats", 2))):
            ta, ca = time.perf_counter(), _cpu_s()
            run = process_stack(item["frames"], scene, item["out"], settings=settings)
            timed.append((time.perf_counter() - ta, _cpu_s() - ca, run))
        cold = timed[0][0]
        wall, cpu, run = min(timed[1:] or timed, key=lambda x: x[0])
        runs.append({"frames": run["frames"], "wall_s": wall, "cpu_s": cpu, "cold_wall_s": cold,
                     "timings_s": run["timings_s"], "workers": run["workers"]})
    own, kids = _peak_rss_mb()
    return {"import_s": t_import, "runs": runs, "rss_mb": own, "workers_rss_mb": kids}


def _child_floor(job: dict) -> dict:
    """Read-only floor and pepe-granular's G2 on the same whole frames."""
    from .frames import open_frames
    stack = open_frames(job["frames"])
    n = len(stack)
    chunk = int(job.get("chunk", 256))

    def mapped():
        total = 0
        for _, c in stack.chunks(chunk):
            total += int(c.reshape(len(c), -1).view(np.uint64).sum(dtype=np.uint64))
        return total

    whole = slice(0, stack.shape[0])
    buf = np.empty((FLOOR_READ_FRAMES,) + stack.shape, stack.dtype)

    def positional():
        total = 0
        for i in range(0, n, FLOOR_READ_FRAMES):
            c = stack.read_rows(i, min(n, i + FLOOR_READ_FRAMES), whole, buf)
            total += int(c.reshape(len(c), -1).view(np.uint64).sum(dtype=np.uint64))
        return total

    best = {"memory-mapped": [], "positional reads": []}
    for _ in range(int(job.get("repeats", 3))):
        for how, read_all in (("memory-mapped", mapped), ("positional reads", positional)):
            t = time.perf_counter()
            read_all()
            best[how].append(time.perf_counter() - t)
    how = min(best, key=lambda k: min(best[k]))
    out = {"frames": n, "read_s": min(best[how]), "read_how": how,
           "read_s_each": {k: min(v) for k, v in best.items()}}
    g2, how = (None, "not timed") if job.get("read_only") else load_pepe_gsquared()
    out["pepe"] = how
    if g2 is not None:
        m = min(n, int(job.get("pepe_frames", n)))
        g2(np.asarray(stack[0]))                 # compile (numba) outside the timing
        t = time.perf_counter()
        for _, c in stack.chunks(chunk, stop=m):
            for f in c:
                g2(f)
        out["pepe_s"] = time.perf_counter() - t
        out["pepe_frames"] = m
    stack.close()
    return out


def load_pepe_gsquared():
    """pepe-granular's ``gSquared`` and how it was imported (None when not installed).

    ``from pepe.analysis import gSquared`` imports the whole package, which needs
    libraries pepe-granular does not declare (alphashape, lmfit, scikit-learn,
    opencv-contrib); when that fails, the module that defines ``gSquared``
    (``pepe/analysis/BrightnessGSquared.py``) is loaded on its own, with its one
    import from the package (``checkImageType``, unused by ``gSquared``) stubbed.
    The function timed is the same either way.
    """
    try:
        from pepe.analysis import gSquared
        return gSquared, "pepe.analysis.gSquared"
    except ImportError:
        pass
    import importlib.util
    import types
    spec = importlib.util.find_spec("pepe")
    if spec is None or not spec.submodule_search_locations:
        return None, "pepe-granular not installed (pip install pepe-granular)"
    path = Path(list(spec.submodule_search_locations)[0]) / "analysis" / "BrightnessGSquared.py"
    if not path.is_file():
        return None, f"pepe-granular without {path.name}"
    stub = types.ModuleType("pepe.preprocess.Image")
    stub.checkImageType = lambda frame: np.asarray(frame)
    saved = sys.modules.get("pepe.preprocess.Image")
    sys.modules["pepe.preprocess.Image"] = stub
    try:
        mspec = importlib.util.spec_from_file_location("_pepe_brightness_g2", path)
        mod = importlib.util.module_from_spec(mspec)
        mspec.loader.exec_module(mod)
    finally:
        if saved is None:
            sys.modules.pop("pepe.preprocess.Image", None)
        else:
            sys.modules["pepe.preprocess.Image"] = saved
    return mod.gSquared, f"pepe-granular {path.parent.name}/{path.name} (package import fails)"


def _child_main(argv: list[str]) -> int:
    jpath, rpath = Path(argv[0]), Path(argv[1])
    job = json.loads(jpath.read_text())
    result = {"floor": _child_floor, "paired": _child_paired}.get(job["kind"],
                                                                   _child_process)(job)
    rpath.write_text(json.dumps(result))
    return 0


# --------------------------------------------------------------------------- the sweep

@dataclass
class Row:
    """One line of the table."""

    name: str
    settings: dict
    frames: int = 0
    seconds: dict = field(default_factory=dict)     # stage -> wall s (summed over stacks)
    wall_s: float = float("nan")
    cpu_s: float = float("nan")
    cold_wall_s: float = float("nan")
    load: float = float("nan")
    import_s: float = float("nan")
    rss_mb: float = float("nan")
    workers_rss_mb: float = float("nan")
    errors: dict = field(default_factory=dict)
    combined: float = float("nan")
    pareto: bool = False
    error: str = ""
    walls: list = field(default_factory=list)       # wall s of each timing pass
    #: each pass's s per 1,000 frames over the read-only floor timed just before it
    floor_ratios: list = field(default_factory=list)
    #: each pair's time over the default's, the two run by turns in one process
    #: (:func:`paired_ratios`), all passes' pairs
    default_ratios: list = field(default_factory=list)
    beaten_by: list = field(default_factory=list)   # names of the rows that beat it

    @property
    def subsampled(self) -> bool:
        """Forces and cluster sizes measured on every n-th frame only (off the front)."""
        return int(self.settings.get("region_stride", 1)) > 1

    def floor_time(self) -> float:
        """Median over the passes of the time over the floor timed just before it (NaN
        when not timed so)."""
        r = [x for x in self.floor_ratios if np.isfinite(x)]
        return float(np.median(r)) if r else float("nan")

    def memory_mb(self) -> float:
        """Peak memory of the setting's processes [MB]: its own peak RSS plus its
        workers' (the kept processes' summed; shared pages counted in each, so an
        upper bound)."""
        extra = self.workers_rss_mb if np.isfinite(self.workers_rss_mb) else 0.0
        return self.rss_mb + extra

    def default_time(self) -> float:
        """Median of the pairs' times over the default's (:attr:`default_ratios`; 1 for
        the default itself; NaN when not timed so)."""
        if self.name == "default" and not self.error:
            return 1.0
        r = [x for x in self.default_ratios if np.isfinite(x)]
        return float(np.median(r)) if r else float("nan")

    def s_per_kframe(self, stage: str | None = None) -> float:
        s = self.wall_s if stage is None else self.seconds.get(stage, float("nan"))
        return 1000.0 * s / self.frames if self.frames else float("nan")


def _mean_errors(per_stack: list[dict]) -> dict:
    keys = sorted({k for e in per_stack for k in e})
    return {k: float(np.nanmean([e.get(k, np.nan) for e in per_stack])) for k in keys}


def _slug(name: str) -> str:
    """A setting's name as a folder name (its runs' reports go there)."""
    return "".join(c if c.isalnum() else "_" for c in name)


def run_setting(name: str, overrides: dict, stacks: list[Stack], work: Path, *,
                fit_stacks: list[Stack] | None = None, repeats: int = 3) -> Row:
    """Measure one setting in a fresh process (module docstring, steps 3-4)."""
    row = Row(name, overrides)
    row.load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    slug = _slug(name)
    items = [{"frames": str(s.frames), "scene": str(s.scene), "calibration": str(s.calibration),
              "out": str(work / slug / s.path.name)} for s in stacks]
    res = _child({"kind": "process", "settings": overrides, "stacks": items,
                  "repeats": repeats})
    row.frames = sum(r["frames"] for r in res["runs"])
    row.wall_s = sum(r["wall_s"] for r in res["runs"])
    row.walls = [row.wall_s]
    row.cpu_s = sum(r["cpu_s"] for r in res["runs"])
    row.cold_wall_s = sum(r["cold_wall_s"] for r in res["runs"])
    for r in res["runs"]:
        for k, v in r["timings_s"].items():
            row.seconds[k] = row.seconds.get(k, 0.0) + v
    row.import_s = res["import_s"]
    row.rss_mb, row.workers_rss_mb = res["rss_mb"], res["workers_rss_mb"]
    row.errors = _mean_errors([errors_against_truth(Path(it["out"]), s)
                               for it, s in zip(items, stacks)])
    if fit_stacks:
        from .fit import run_fit
        fitems = [{"frames": str(s.frames), "scene": str(s.scene),
                   "calibration": str(s.calibration),
                   "out": str(work / slug / "ensemble" / s.path.name)} for s in fit_stacks]
        _child({"kind": "process", "settings": overrides, "stacks": fitems, "repeats": 1})
        fit_dir = work / slug / "fit"
        run_fit([it["out"] for it in fitems], fit_dir, figures=False)
        row.errors.update(fit_errors(fit_dir, fit_stacks))
    row.combined = combined_error(row.errors)
    return row


@dataclass
class Floor:
    """The read-only pass and the peer's G2 on the same frames."""

    frames: int
    read_s: float
    pepe: str
    pepe_s: float = float("nan")
    pepe_frames: int = 0
    #: how the fastest read went, and each way's fastest pass [s]
    read_how: str = "memory-mapped"
    read_s_each: dict = field(default_factory=dict)

    @property
    def read_s_per_kframe(self) -> float:
        return 1000.0 * self.read_s / self.frames

    @property
    def pepe_s_per_kframe(self) -> float:
        return 1000.0 * self.pepe_s / self.pepe_frames if self.pepe_frames else float("nan")


def paired_ratios(name: str, overrides: dict, stacks: list[Stack], work: Path,
                  pairs: int) -> list[float]:
    """A setting's time over the default's, pair by pair, timed by turns in one fresh
    process: the default and the setting once each (kernels loaded, buffers made), then
    ``pairs`` pairs, the default first in every other one (the second of two runs went
    faster here whatever the two did). A pair is timed within seconds, at one speed of
    the machine; fresh processes a minute apart differed by tens of per cent.

    Returns
    -------
    list of float
        Each pair's wall time of the setting over the default's (both summed over the
        stacks).
    """
    slug = _slug(name)
    items = [{"frames": str(s.frames), "scene": str(s.scene), "calibration": str(s.calibration),
              "out": str(work / slug / s.path.name),
              "default_out": str(work / "_paired_default" / s.path.name)} for s in stacks]
    res = _child({"kind": "paired", "settings": overrides, "stacks": items, "pairs": pairs})
    return [float(r) for r in res["ratios"]]


def _faster_floor(a: Floor, b: Floor) -> Floor:
    """The floor with each of its two timings the faster of ``a``'s and ``b``'s."""
    read = b if b.read_s_per_kframe < a.read_s_per_kframe else a
    pepe = b if b.pepe_s_per_kframe < a.pepe_s_per_kframe else a
    each = {k: min(x for x in (a.read_s_each.get(k), b.read_s_each.get(k)) if x is not None)
            for k in {*a.read_s_each, *b.read_s_each}}
    return Floor(read.frames, read.read_s, pepe.pepe, pepe.pepe_s, pepe.pepe_frames,
                 read.read_how, each)


def measure_floor(stack: Stack, pepe_frames: int | None = None, *,
                  read_only: bool = False) -> Floor:
    """Step 2 of the module docstring, in a fresh process (``read_only``: the read pass
    alone, the yardstick timed before each setting)."""
    warm_page_cache(stack.frames)
    res = _child({"kind": "floor", "frames": str(stack.frames), "repeats": 3,
                  "pepe_frames": pepe_frames or stack.n_frames(), "read_only": read_only})
    return Floor(res["frames"], res["read_s"], res["pepe"], res.get("pepe_s", float("nan")),
                 res.get("pepe_frames", 0), res.get("read_how", "memory-mapped"),
                 res.get("read_s_each", {}))


COLUMNS = ("setting", "frames", "whole_s_per_kframe", "whole_fps", *(
    f"{s}_s_per_kframe" for s in STAGES), *(f"{s}_fps" for s in STAGES), "cpu_s_per_kframe",
    "cold_s_per_kframe", "load_average", "import_s", "rss_mb", "workers_rss_mb", "x_rms_px", "z_rms_px", "theta_rms_deg",
    "v0_err_pct", "vz_rms_pct", "az_rms_pct", "fz_slope", "cluster_err_pct", "h0_err_pct",
    "h0_sigma_pct", "lambda_err_pct", "lambda_sigma_pct", "floor_time", "default_time",
    "combined_error",
    "pareto",
    "overrides", "error")


def row_record(row: Row) -> dict:
    """The CSV record of a row."""
    rec = {"setting": row.name, "frames": row.frames,
           "whole_s_per_kframe": row.s_per_kframe(),
           "whole_fps": row.frames / row.wall_s if row.wall_s > 0 else float("nan")}
    for s in STAGES:
        sec = row.seconds.get(s, float("nan"))
        rec[f"{s}_s_per_kframe"] = row.s_per_kframe(s)
        rec[f"{s}_fps"] = row.frames / sec if sec and sec > 0 else float("nan")
    rec["cpu_s_per_kframe"] = 1000.0 * row.cpu_s / row.frames if row.frames else np.nan
    rec["cold_s_per_kframe"] = 1000.0 * row.cold_wall_s / row.frames if row.frames else np.nan
    rec["load_average"] = row.load
    rec.update(import_s=row.import_s, rss_mb=row.rss_mb, workers_rss_mb=row.workers_rss_mb)
    for k in ("x_rms_px", "z_rms_px", "theta_rms_deg", "v0_err_pct", "vz_rms_pct",
              "az_rms_pct", "fz_slope", "cluster_err_pct", "h0_err_pct", "h0_sigma_pct",
              "lambda_err_pct", "lambda_sigma_pct"):
        rec[k] = row.errors.get(k, float("nan"))
    rec["floor_time"] = row.floor_time()
    rec["default_time"] = row.default_time()
    rec["combined_error"] = row.combined
    rec["pareto"] = bool(row.pareto)
    rec["overrides"] = json.dumps(row.settings, sort_keys=True)
    rec["error"] = row.error
    return rec


def write_csv(path: Path, rows: list[Row]) -> None:
    """The table as CSV (temporary file, then rename)."""
    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(COLUMNS))
            w.writeheader()
            for r in rows:
                rec = row_record(r)
                w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v)
                            for k, v in rec.items()})

    write_atomic(path, write)


def plot(path: Path, rows: list[Row], floor: Floor | None, time_tol: float = 0.0) -> None:
    """Combined error against seconds per 1,000 frames, the front marked (PNG); below, the
    settings near the default's error, zoomed in (most of the sweep lies there), against
    the times the front compares (:func:`front_times`: over the default's, with
    ``time_tol``, the run's timing resolution, shaded around the default's)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([r.s_per_kframe() for r in rows])
    rel = np.array(front_times(rows), float)
    basis = _time_basis(rows)
    e = np.array([r.combined for r in rows])
    front = np.array([r.pareto for r in rows])
    sub = np.array([r.subsampled for r in rows])
    fig, axes = plt.subplots(2, 1, figsize=(8.0, 9.0))
    e_def = next((r.combined for r in rows if r.name == "default"), np.nanmin(e))
    near = np.isfinite(e) & (e <= e_def * (1.0 + PLOT_ZOOM_FRACTION))
    for k, ax in enumerate(axes):
        show = np.ones(len(rows), bool) if k == 0 else near & np.isfinite(rel)
        x = t if k == 0 else rel
        ax.scatter(x[show & ~front & ~sub], e[show & ~front & ~sub], color="0.55",
                   label="setting")
        if (show & sub).any():
            ax.scatter(x[show & sub], e[show & sub], color="0.55", marker="x",
                       label="forces on every n-th frame (off the front)")
        # (not joined: the front is over every error column, of which the axis shows
        # the RMS)
        ax.scatter(x[show & front], e[show & front], color="C3",
                   label="Pareto front: no setting as fast and as accurate in every error")
        # labels staggered in height, in order of time, so that neighbours do not overlap
        for n, i in enumerate(np.flatnonzero(show)[np.argsort(x[show])]):
            r = rows[i]
            dy = 3 + (n % 4) * 8 if k == 1 else 3
            ax.annotate(r.name, (x[i], e[i]), fontsize=7, xytext=(3, dy),
                        textcoords="offset points",
                        color="k" if r.name != "default" else "C0",
                        fontweight="bold" if r.name == "default" else "normal",
                        arrowprops=dict(arrowstyle="-", lw=0.4, color="0.6") if dy > 3
                        else None)
        ax.grid(alpha=0.3)
    ax = axes[0]
    if floor is not None:
        ax.axvline(floor.read_s_per_kframe, color="C2", ls="--", lw=1,
                   label=f"read-only floor ({floor.read_s_per_kframe:.3g} s)")
        ax.axvline(3 * floor.read_s_per_kframe, color="C2", ls=":", lw=1,
                   label="3x the floor")
        if np.isfinite(floor.pepe_s_per_kframe):
            ax.axvline(floor.pepe_s_per_kframe, color="C1", ls="--", lw=1,
                       label=f"pepe-granular G2 alone ({floor.pepe_s_per_kframe:.3g} s)")
    ax.set_xlim(left=0.0)
    ax.set_xlabel("seconds per 1,000 frames (whole process, warm; fastest pass)")
    ax.set_yscale("log")
    ax.axhline(1.0, color="0.3", ls=":", lw=1)
    ax.set_ylabel("combined error (RMS of error / target; 1: on target)")
    ax.set_title("photoimpact process: run time against error")
    ax.legend(fontsize=7, loc="best")
    ax = axes[1]
    ref = 1.0 if basis == "default" else next(
        (rel[i] for i, r in enumerate(rows) if r.name == "default"), np.nan)
    if time_tol > 0 and np.isfinite(ref):
        ax.axvspan(ref * (1.0 - time_tol), ref * (1.0 + time_tol), color="C0", alpha=0.08,
                   label=f"the default's time, within the timing resolution "
                         f"({100 * time_tol:.0f} %)")
        ax.legend(fontsize=7, loc="best")
    ax.set_xlabel({"default": "time over the default's (median of pairs of runs timed by "
                              "turns in one process)",
                   "floor": "time over the read-only floor timed just before it (median "
                            "of the passes)"}.get(basis, "seconds per 1,000 frames"))
    ax.margins(y=0.12)              # room for the staggered labels of the top points
    ax.set_ylabel("combined error")
    ax.set_title(f"the settings within {100 * PLOT_ZOOM_FRACTION:.0f} % of the default's "
                 "combined error, against the times the front compares", fontsize=9)
    fig.tight_layout()
    try:
        write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=120))
    finally:
        plt.close(fig)


def format_table(rows: list[Row], floor: Floor | None) -> str:
    """The table printed on the terminal."""
    head = (f"{'setting':<18} {'s/kfr':>6} {'fr/s':>6} {'x fl':>5} {'x def':>5} {'cpu':>5} {'bg':>5} {'pose':>5} {'kin':>5} "
            f"{'force':>5} {'clust':>5} {'RSS':>5} {'x px':>6} {'z px':>6} {'th deg':>6} "
            f"{'v0 %':>5} {'vz %':>5} {'az %':>5} {'Fz sl':>6} {'cl %':>5}")
    extra = any("h0_err_pct" in r.errors for r in rows)
    if extra:
        head += f" {'h0 %':>5} {'lam %':>5}"
    head += f" {'comb':>5}  P"
    lines = [head, "-" * len(head)]

    def f(v, fmt):
        return format(v, fmt) if v is not None and np.isfinite(v) else "-"
    for r in rows:
        if r.error:
            lines.append(f"{r.name:<18} failed: {r.error}")
            continue
        e = r.errors
        line = (f"{r.name:<18} {f(r.s_per_kframe(), '6.3f')} "
                f"{f(r.frames / r.wall_s, '6.0f')} {f(r.floor_time(), '5.2f')} "
                f"{f(r.default_time(), '5.2f')} "
                f"{f(1000.0 * r.cpu_s / r.frames, '5.3f')} "
                + " ".join(f(r.s_per_kframe(s), "5.3f") for s in
                           ("background", "pose", "kinematics", "forces", "clusters"))
                + f" {f(r.rss_mb, '5.0f')} {f(e.get('x_rms_px'), '6.4f')} "
                f"{f(e.get('z_rms_px'), '6.4f')} {f(e.get('theta_rms_deg'), '6.4f')} "
                f"{f(e.get('v0_err_pct'), '5.3f')} {f(e.get('vz_rms_pct'), '5.2f')} "
                f"{f(e.get('az_rms_pct'), '5.1f')} {f(e.get('fz_slope'), '6.3f')} "
                f"{f(e.get('cluster_err_pct'), '5.1f')}")
        if extra:
            line += f" {f(e.get('h0_err_pct'), '5.1f')} {f(e.get('lambda_err_pct'), '5.1f')}"
        line += f" {f(r.combined, '5.2f')}  {'*' if r.pareto else 's' if r.subsampled else ''}"
        lines.append(line)
    lines.append("s/kfr: wall seconds per 1,000 frames (warm, best of the repeats; stages "
                 "from run.json, overlapping ones each counted); x fl: the time over the "
                 "read-only floor timed just before it (median of the passes); x def: the "
                 "time over the default's, runs of the two timed by turns in one process "
                 "(median of the pairs; the front compares these, and the memory); cpu: CPU "
                 "seconds per 1,000 "
                 "frames; RSS: peak MB (the process; forked workers' peak in the CSV); "
                 "comb: RMS of error / target; P: Pareto front (*) of the settings that "
                 "measure every frame; s: forces on every n-th frame only, off the front")
    return "\n".join(lines)


def paired_floor_ratios(pairs) -> list[float]:
    """Each pass's default time over the mean of the floor timed just before and after it.

    Parameters
    ----------
    pairs : iterable of (float, float, float)
        Per pass: the default's seconds per 1,000 frames and the read-only floor's
        just before and just after it.

    Returns
    -------
    list of float
        One ratio per pass (the passes with a missing time left out).
    """
    out = []
    for ours, before, after in pairs:
        ref = 0.5 * (before + after)
        if np.isfinite(ours) and np.isfinite(ref) and ref > 0:
            out.append(float(ours / ref))
    return out


def format_floor(floor: Floor, default: Row | None, pairs=()) -> str:
    """The floor lines and our ratios to it (``pairs``: :func:`paired_floor_ratios`'s input)."""
    each = "; ".join(f"{k} {1000.0 * v / floor.frames:.4f} s" for k, v in
                     sorted(floor.read_s_each.items()))
    lines = [f"read-only floor: {floor.read_s_per_kframe:.4f} s per 1,000 frames "
             f"({floor.frames / floor.read_s:.0f} frames/s; every byte read, the faster of "
             f"two ways: {each or floor.read_how})"]
    if np.isfinite(floor.pepe_s_per_kframe):
        lines.append(f"pepe-granular G2 alone, whole frames: {floor.pepe_s_per_kframe:.4f} s per "
                     f"1,000 frames ({1000.0 / floor.pepe_s_per_kframe:.0f} frames/s; "
                     f"{floor.pepe})")
    else:
        lines.append(f"pepe-granular G2: not measured ({floor.pepe})")
    if default is not None:
        ours = default.s_per_kframe()
        lines.append(f"default process: {ours:.4f} s per 1,000 frames = "
                     f"{ours / floor.read_s_per_kframe:.2f} x the read-only floor"
                     + (f", {ours / floor.pepe_s_per_kframe:.2f} x pepe-granular's G2 alone"
                        if np.isfinite(floor.pepe_s_per_kframe) else ""))
        ratios = paired_floor_ratios(pairs)
        if ratios:
            lines.append("paired with the floor timed just before and after it, pass by pass: "
                         + ", ".join(f"{r:.2f}" for r in ratios)
                         + f" x the read-only floor (median {float(np.median(ratios)):.2f} x)")
    return "\n".join(lines)


def run_bench(out_dir: str | os.PathLike, *, cache: str | os.PathLike | None = None,
              quick: bool = False, with_fit: bool = False, only: list[str] | None = None,
              scene_path: str | os.PathLike | None = None, repeats: int = 3,
              rounds: int = 2, pairs: int = DEFAULT_PAIRS, long_frames: int | None = None,
              say=print) -> list[Row]:
    """The whole benchmark (module docstring); writes ``bench.csv`` and ``bench.png``.

    Parameters
    ----------
    out_dir : path
        Where the table, the plot and the runs' reports go.
    cache : path, optional
        Folder of the rendered stacks (default ``~/.cache/photoimpact/bench``).
    quick : bool
        Small stacks and a short sweep (:data:`QUICK_SWEEP`).
    with_fit : bool
        Also fit a small ensemble per setting (h0 and lambda+ errors).
    only : list of str, optional
        Settings to run (names of :data:`SWEEP`); default all (or the quick ones).
    scene_path : path, optional
        Scene of the stacks (default :data:`DEFAULT_SCENE`).
    repeats : int
        Runs per stack and setting; the first loads the compiled kernels, the
        fastest of the others is reported.
    rounds : int
        Passes over the whole sweep; each setting keeps the timings of its fastest
        pass, so that a slow spell of a shared machine does not fall on one setting
        only (the errors are the same in every pass: the runs are deterministic).
    pairs : int
        Pairs of runs, the default's and the setting's by turns in one process, that
        time each setting against the default in each pass (:func:`paired_ratios`).
    long_frames : int, optional
        Also time the default on a stack this long (rest after the stop) for the
        memory's flatness.
    say : callable
        Receives the progress and the tables.

    Returns
    -------
    list of Row
    """
    out = Path(out_dir)
    cache = Path(cache) if cache else Path.home() / ".cache" / "photoimpact" / "bench"
    scene_path = Path(scene_path) if scene_path else DEFAULT_SCENE
    if not scene_path.is_file():
        raise InputError(f"{scene_path}: no such scene file (give --scene)")
    for d, what in ((out, "output"), (cache, "cache")):
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"{d}: cannot create the {what} folder ({exc.strerror})") from None
    names = [n for n, _ in SWEEP]
    chosen = list(only) if only else (list(QUICK_SWEEP) if quick else names)
    unknown = [n for n in chosen if n not in names]
    if unknown:
        raise InputError(f"--only: unknown setting {unknown[0]!r}; choose from "
                         f"{', '.join(names)}")
    if "default" not in chosen:
        chosen.insert(0, "default")
    stacks = render_stacks(cache, scene_path, SWEEP_STACKS, quick=quick, say=say)
    fit_stacks = (render_stacks(cache, scene_path, FIT_STACKS, quick=quick, say=say)
                  if with_fit else None)
    for s in stacks + (fit_stacks or []):
        warm_page_cache(s.frames)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    from .parallel import default_workers
    say(f"stacks: {', '.join(s.path.name for s in stacks)} ({sum(s.n_frames() for s in stacks)} "
        f"frames); {default_workers()} cores; load average {load:.2f} at the start")
    floor = measure_floor(stacks[0])
    work = out / "runs"
    rows = []
    settings = dict(SWEEP)
    floor_pairs = []           # per pass: default s/kframe, floor just before and after it
    for name in chosen:
        say(f"  {name} ...")
        # (the first setting's yardstick is the floor just timed above)
        yardstick = floor if not rows else measure_floor(stacks[0], read_only=True)
        try:
            rows.append(run_setting(name, settings[name], stacks, work, fit_stacks=fit_stacks,
                                    repeats=repeats))
            rows[-1].floor_ratios = [rows[-1].s_per_kframe() / yardstick.read_s_per_kframe]
            if name != "default":
                rows[-1].default_ratios = paired_ratios(name, settings[name], stacks, work,
                                                        pairs)
        except (RuntimeError, OSError, ValueError) as exc:   # one setting, not the sweep
            say(f"    failed: {exc}")
            rows.append(Row(name, settings[name], error=str(exc)))
        if name == "default":
            after = measure_floor(stacks[0])
            floor_pairs.append((rows[-1].s_per_kframe(), floor.read_s_per_kframe,
                          after.read_s_per_kframe))
            floor = _faster_floor(floor, after)
    for k in range(1, max(1, int(rounds))):
        say(f"  timing pass {k + 1} of {rounds} ...")
        # every other pass backwards, so that a machine that speeds up or slows down
        # through the sweep favours no end of it; the read-only floor just before every
        # setting (the yardstick of its floor_time), and just after the default too
        order = list(enumerate(chosen))
        if k % 2:
            order.reverse()
        for i, name in order:
            if rows[i].error:
                continue
            before = measure_floor(stacks[0], read_only=name != "default")
            try:
                again = run_setting(name, settings[name], stacks, work, repeats=repeats)
                if name != "default":
                    rows[i].default_ratios += paired_ratios(name, settings[name], stacks,
                                                            work, pairs)
            except (RuntimeError, OSError, ValueError) as exc:
                say(f"    {name} failed: {exc}")
                continue
            rows[i].walls.append(again.wall_s)
            rows[i].floor_ratios.append(again.s_per_kframe() / before.read_s_per_kframe)
            if again.wall_s < rows[i].wall_s:
                for attr in ("wall_s", "cpu_s", "cold_wall_s", "seconds", "import_s",
                             "load"):
                    setattr(rows[i], attr, getattr(again, attr))
            if name == "default":
                after = measure_floor(stacks[0])
                floor_pairs.append((again.s_per_kframe(), before.read_s_per_kframe,
                              after.read_s_per_kframe))
                floor = _faster_floor(_faster_floor(floor, before), after)
    tol = timing_resolution(rows)
    mark_front(rows, tol)
    default = next(r for r in rows if r.name == "default")
    if default.error:
        raise InputError(f"the default setting failed: {default.error}")
    say("")
    say(format_table(rows, floor))
    say("")
    say(format_floor(floor, default, floor_pairs))
    every = [r for r in rows if not r.subsampled]
    fit_res = [f"{k.removesuffix('_err_pct')} {res:.2f}" for k, res in
               zip(_front_keys(every), error_resolution(every))
               if k in FIT_SIGMA_KEYS and res > COMBINED_ERROR_RESOLUTION]
    n_pairs = [len(r.default_ratios) for r in rows if r.name != "default" and not r.error]
    say(f"timing resolution of this run: {100 * tol:.0f} % ({TIMING_RESOLUTION_SIGMAS:g} "
        "standard errors of each setting's median time over the default's, from "
        f"{min(n_pairs, default=0)}-{max(n_pairs, default=0)} pairs of runs timed by turns "
        "in one process; the median over the settings); the front counts times within it, "
        "memories within "
        f"{100 * MEMORY_RESOLUTION:.0f} %, and errors within "
        f"{COMBINED_ERROR_RESOLUTION:g} of their targets"
        + (f" ({', '.join(fit_res)} for the fit's columns: its median standard error)"
           if fit_res else "")
        + ", as equal, and a setting beats another only when it is at least as accurate in "
        "every error column")
    on_front = "yes" if default.pareto else (
        "NO" + (f" (beaten by {', '.join(default.beaten_by)})" if default.beaten_by else ""))
    say(f"default on the Pareto front: {on_front}; one-off start-up "
        f"of a fresh process: imports {default.import_s:.2f} s, first run "
        f"{default.cold_wall_s - default.wall_s:+.2f} s (kernels loaded from the cache)")
    if long_frames:
        from .scene import load_scene
        fps = QUICK_CAMERA["fps"] if quick else load_scene(scene_path).camera.fps
        pre = json.loads((stacks[0].path / "world.json").read_text())["frame"]["impact_frame"]
        duration = (long_frames - pre) / fps
        long = render_stacks(cache, scene_path, (SWEEP_STACKS[0],), quick=quick,
                             duration_s=duration, say=say)
        warm_page_cache(long[0].frames)
        lr = run_setting("default, long stack", {}, long, work, repeats=1)
        say(f"long stack: {lr.frames} frames in {lr.wall_s:.2f} s ({lr.frames / lr.wall_s:.0f} "
            f"frames/s, {lr.s_per_kframe() / floor.read_s_per_kframe:.2f} x the read-only floor "
            f"per frame: most of its frames are at rest), peak RSS {lr.rss_mb:.0f} MB "
            f"(workers' peak {lr.workers_rss_mb:.0f} MB); the {stacks[0].n_frames()}-frame "
            f"stacks: {default.rss_mb:.0f} MB")
        rows.append(lr)
    write_csv(out / "bench.csv", rows)
    plot(out / "bench.png", [r for r in rows if r.name != "default, long stack" and not r.error],
         floor, tol)
    say(f"wrote {out / 'bench.csv'} and {out / 'bench.png'}")
    return rows


if __name__ == "__main__":   # the fresh processes of the sweep
    if len(sys.argv) >= 4 and sys.argv[1] == "--child":
        status = _child_main(sys.argv[2:])
        from .cli import leave_alive_at_exit
        leave_alive_at_exit()           # its result is written
        sys.exit(status)
    print("usage: photoimpact bench (this module's own entry point is internal)",
          file=sys.stderr)
    sys.exit(2)
