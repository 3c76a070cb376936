"""Streaming driver for one trajectory: frames in, ``trajectory.csv`` and ``run.json`` out.

The stages are plain functions (``photoimpact.stages``, ``kinematics``, ``regions``);
this module only decides what runs (:mod:`photoimpact.plan`), streams the frames
in chunks, times each stage and writes the reports atomically.

Passes over the stack
---------------------
1. *Background*: the static scene and the illumination field from frames before
   impact (:func:`photoimpact.stages.flatten.estimate_background`).
2. *Pose*: centre of mass and tilt in every frame, then the impact instant, the
   stop and the low-pass derivatives.
3. *Forces and clusters* (when planned): only frames from impact to rest, and on
   each of them only the pixels of the regions placed from that frame's pose.
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from . import __version__
from .errors import InputError
from .frames import FrameStack, open_frames
from .geometry import IntruderGeometry
from .kinematics import differentiate
from .plan import Plan, make_plan
from .regions import DEFAULT_MARGIN_PX
from .scene import Scene
from .stages import flatten as flatten_stage
from .stages import pose as pose_stage

#: Frames read at a time: 256 frames of 256 x 584 uint16 are 77 MB, flat in stack length.
DEFAULT_CHUNK_FRAMES = 256
#: Frames after the stop that still get the force and cluster stages (rest, for reference).
AFTER_STOP_FRAMES = 0
#: Pre-impact frames whose differences give the camera's noise model (G2 noise floor).
NOISE_MODEL_FRAMES = 64


@dataclass(frozen=True)
class ProcessSettings:
    """Settings of one ``process`` run that trade speed for accuracy.

    Attributes
    ----------
    chunk_frames : int
        Frames read and processed at a time.
    cutoff_hz : float or None
        Low-pass cutoff of the derivatives [Hz]; None for the default from the
        frame rate and the measured noise (:func:`photoimpact.kinematics.default_cutoff_hz`).
    pose : dict
        Extra parameters of the pose tracker (:class:`photoimpact.stages.pose.PoseTracker`).
    region_margin_px : float
        Gap between the outline and the G2 regions [px] (:mod:`photoimpact.regions`).
    progress : bool or None
        Progress bar; None shows it only on a terminal.
    """

    chunk_frames: int = DEFAULT_CHUNK_FRAMES
    cutoff_hz: float | None = None
    pose: dict = field(default_factory=dict)
    region_margin_px: float = DEFAULT_MARGIN_PX
    progress: bool | None = None


def _progress(total: int, desc: str, enabled: bool | None):
    from tqdm import tqdm
    if enabled is None:
        enabled = sys.stderr.isatty()
    return tqdm(total=total, desc=desc, unit="frame", disable=not enabled, leave=False)


def check_scene_fits(scene: Scene, stack: FrameStack) -> None:
    """Reject a scene that cannot describe this stack (one-line InputError)."""
    h, w = stack.shape
    width_px = scene.intruder.width_m / scene.camera.m_per_px
    if width_px >= w:
        raise InputError(f"{scene.source}: intruder.width_m: the intruder is {width_px:.0f} px "
                         f"wide at camera.m_per_px = {scene.camera.m_per_px:g}, wider than the "
                         f"{w} px frames of {stack.path}")
    if not 0 <= scene.bed.surface_row < h - 1:
        raise InputError(f"{scene.source}: bed.surface_row: {scene.bed.surface_row:g} is outside "
                         f"the {h} rows of {stack.path}")


class _Timer:
    """Accumulates wall time per stage."""

    def __init__(self):
        self.seconds: dict[str, float] = {}

    def add(self, name: str, t0: float) -> float:
        now = time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + (now - t0)
        return now


def _interp_at(frames_f: float, values: np.ndarray) -> float:
    """Linear interpolation of a per-frame series at a fractional frame index."""
    idx = np.arange(len(values), dtype=float)
    ok = np.isfinite(values)
    return float(np.interp(frames_f, idx[ok], values[ok]))


def process_stack(frames_path: str | os.PathLike, scene: Scene, out_dir: str | os.PathLike, *,
                  only: set[str] | None = None, settings: ProcessSettings = ProcessSettings(),
                  log=None) -> dict:
    """Process one recording and write ``trajectory.csv`` and ``run.json`` into ``out_dir``.

    Parameters
    ----------
    frames_path : path
        Multi-page TIFF, folder of frames, or Photron ``.cihx``/``.cih``.
    scene : Scene
        Scene with any calibration applied (:func:`photoimpact.scene.load_calibration`).
    out_dir : path
        Output folder (created if needed). Nothing is left in it on failure.
    only : set of str, optional
        Stages requested (``process --only``); None for all.
    settings : ProcessSettings
    log : callable, optional
        Receives human-readable lines (the terminal summary); default: silent.

    Returns
    -------
    dict
        The content of ``run.json``.

    Raises
    ------
    InputError
        Bad stack, scene that does not fit it, intruder never found, never reaching
        the bed, or an output folder that cannot be written.
    """
    say = log or (lambda *_: None)
    out_dir = Path(out_dir)
    timer = _Timer()
    t0 = time.perf_counter()
    stack = open_frames(frames_path)
    try:
        check_scene_fits(scene, stack)
        plan = make_plan(scene, only)
        geom = IntruderGeometry(scene.intruder)
        t0 = timer.add("read", t0)
        result = _run(stack, scene, geom, plan, settings, timer, say)
    finally:
        stack.close()
    table, run = result
    _write_outputs(out_dir, table, run)
    return run


def _run(stack: FrameStack, scene: Scene, geom: IntruderGeometry, plan: Plan,
         settings: ProcessSettings, timer: _Timer, say) -> tuple[pd.DataFrame, dict]:
    cam, bed = scene.camera, scene.bed
    m_per_px, fps = cam.m_per_px, cam.fps
    n = len(stack)
    warn: list[str] = []

    # -- pass 1: a first background from the opening frames (the pose's coarse search) ----
    t0 = time.perf_counter()
    n_open = min(n, flatten_stage.MAX_BACKGROUND_FRAMES)
    background = _background(stack, scene, n_open, warn)
    t0 = timer.add("background", t0)

    # -- pass 2: pose ----------------------------------------------------------------
    with _progress(n, "pose", settings.progress) as bar:
        def chunks():
            for s, arr in stack.chunks(settings.chunk_frames):
                yield s, arr
                bar.update(len(arr))
        pose_params = {"fps": fps, "surface_row": bed.surface_row, **settings.pose}
        track = pose_stage.track_pose(chunks(), geom, m_per_px, scene.intruder.appearance,
                                      background, chunk_size=settings.chunk_frames,
                                      **pose_params)
    t0 = timer.add("pose", t0)
    if not np.any(track.visible):
        raise InputError(f"{stack.path}: the intruder ({scene.intruder.label()}) was not found "
                         "in any frame")
    impact_frame, t_s = pose_stage.find_impact(track, geom, m_per_px, bed.surface_row, fps,
                                               gravity_m_s2=bed.gravity_m_s2,
                                               source=str(stack.path))
    stop_frame, t_stop_s = pose_stage.find_stop(track, impact_frame, fps)
    t0 = timer.add("pose", t0)

    # -- kinematics --------------------------------------------------------------------
    u_imp = _interp_at(impact_frame, track.u_px)
    r_imp = _interp_at(impact_frame, track.r_px)
    x_m = (track.u_px - u_imp) * m_per_px
    z_m = (track.r_px - r_imp) * m_per_px
    breaks = [impact_frame] + ([stop_frame] if stop_frame is not None and
                               np.isfinite(stop_frame) else [])
    _, vx, _ = differentiate(t_s, x_m, fps, settings.cutoff_hz, breaks=breaks)
    zs, vz, az, kin_info = differentiate(t_s, z_m, fps, settings.cutoff_hz, breaks=breaks,
                                         return_info=True)
    _, omega, _ = differentiate(t_s, track.theta_rad, fps, settings.cutoff_hz, breaks=breaks)
    v0 = _interp_at(impact_frame, vz)
    z_stop = (_interp_at(stop_frame, z_m) if stop_frame is not None and np.isfinite(stop_frame)
              else float("nan"))
    t0 = timer.add("kinematics", t0)

    table = {"frame": np.arange(n), "t_s": t_s, "x_m": x_m, "z_m": z_m,
             "theta_rad": track.theta_rad, "vx_m_s": vx, "vz_m_s": vz, "az_m_s2": az,
             "omega_rad_s": omega}

    # -- pass 3: forces and clusters ------------------------------------------------
    if plan.runs("forces") or plan.runs("clusters"):
        first = max(0, int(math.ceil(impact_frame)))
        last = n if stop_frame is None or not np.isfinite(stop_frame) else \
            min(n, int(stop_frame) + 1 + AFTER_STOP_FRAMES)
        cols, extra_warn = _region_pass(stack, track, scene, geom, plan, background,
                                        impact_frame, first, last, settings, timer)
        table.update(cols)
        warn += extra_warn

    # -- report ---------------------------------------------------------------------
    plan.mark_ran()
    columns = plan.columns()
    df = pd.DataFrame({c: table[c] for c in columns})
    partly_out = int(np.count_nonzero(track.partly_out))
    if partly_out:
        warn.append(f"{partly_out} frames show the intruder partly out of the frame "
                    "(pose from the visible outline)")
    run = {
        "frames": int(n),
        "impact_frame": float(impact_frame),
        "v0_m_s": float(v0),
        "t_stop_s": None if not np.isfinite(t_stop_s) else float(t_stop_s),
        "z_stop_m": None if not np.isfinite(z_stop) else float(z_stop),
        "stages": dict(plan.stages),
        "timings_s": {k: round(v, 6) for k, v in timer.seconds.items()},
        "scene": scene.to_dict(),
        "version": __version__,
        "frames_path": str(stack.path),
        "fps": fps,
        "m_per_px": m_per_px,
        "regions": plan.regions,
        "cutoff_hz": kin_info.get("cutoff_hz"),
        "pose_noise_m": kin_info.get("noise"),
        "partly_out_frames": partly_out,
        "notes": plan.notes,
        "warnings": warn,
    }
    return df, run


def _background(stack: FrameStack, scene: Scene, n_frames: int, warn: list):
    """Background from the first ``n_frames`` frames (InputError on frames it cannot use)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            bg = flatten_stage.estimate_background(
                stack[:n_frames], surface_row=scene.bed.surface_row,
                grain_px=scene.bed.grain_diameter_m / scene.camera.m_per_px,
                appearance=scene.intruder.appearance, all_frames=stack)
        except ValueError as exc:
            raise InputError(f"{stack.path}: cannot estimate the background ({exc})") from None
    for w in caught:
        warn.append(f"background: {w.message}")
    return bg


def _pre_impact_background(stack: FrameStack, scene: Scene, background, impact_frame: float,
                           timer: _Timer, warn: list):
    """Background and noise model from the frames strictly before impact.

    The first background (from the opening frames) may include frames after
    impact when the recording starts late; the force and cluster stages need the
    unloaded bed, so it is re-estimated from the frames before impact only.
    """
    from .stages import g2 as g2_stage
    t0 = time.perf_counter()
    n_pre = max(0, int(math.floor(impact_frame)))
    n_open = min(len(stack), flatten_stage.MAX_BACKGROUND_FRAMES)
    if n_pre < n_open:
        background = _background(stack, scene, max(n_pre, 1), warn)
    n_used = min(max(n_pre, 1), flatten_stage.MAX_BACKGROUND_FRAMES)
    bed_rows = slice(int(math.ceil(scene.bed.surface_row)) + 2, None)
    if n_pre >= 2:
        frames = stack[max(0, n_pre - NOISE_MODEL_FRAMES):n_pre]
        mask = np.zeros(stack.shape, bool)
        mask[bed_rows] = True
        noise = g2_stage.fit_noise_model(frames, mask)
    else:
        noise = None
    floor = None
    if noise is not None:
        floor = g2_stage.g2_floor_map(
            background.static, background.illumination, noise,
            static_variance_factor=g2_stage.MEDIAN_VARIANCE_FACTOR / n_used)
    timer.add("background", t0)
    return background, floor


def _region_pass(stack: FrameStack, track, scene: Scene, geom: IntruderGeometry, plan: Plan,
                 background, impact_frame: float, first: int, last: int,
                 settings: ProcessSettings, timer: _Timer) -> tuple[dict, list[str]]:
    """G2 forces and cluster sizes on frames ``first`` to ``last`` (exclusive).

    Only the pixels of the regions placed from each frame's pose are flattened
    and differentiated. Columns are NaN on the frames outside the range or
    without a pose.
    """
    from .regions import region_template, union_window
    from .stages import clusters as cluster_stage
    from .stages import g2 as g2_stage

    warn: list[str] = []
    background, floor = _pre_impact_background(stack, scene, background, impact_frame, timer,
                                               warn)
    n = len(stack)
    shape = stack.shape
    forces = plan.runs("forces")
    clusters = plan.runs("clusters")
    names = list(plan.regions) + (["edge", "cluster"] if clusters else [])
    tpl = region_template(geom, scene.camera.m_per_px, scene.bed.grain_diameter_m,
                          settings.region_margin_px)
    conv = g2_stage.G2ToForce(scene.photoelastic) if forces else None
    min_edge = cluster_stage.min_edge_px(scene.bed.grain_diameter_m, scene.camera.m_per_px)
    thr = scene.photoelastic.bright_threshold
    out = {k: np.full(n, np.nan) for k in ("F_left_N", "F_right_N", "F_tip_N", "F_z_N",
                                           "cluster_size")}
    out_of_range = 0
    t_g2 = t_cl = 0.0
    with _progress(max(0, last - first), "forces", settings.progress) as bar:
        for start, chunk in stack.chunks(settings.chunk_frames, start=first, stop=last):
            for k in range(len(chunk)):
                i = start + k
                if not track.visible[i]:
                    continue
                regions = tpl.place(track.u_px[i], track.r_px[i], track.theta_rad[i], shape,
                                    names)
                rows, cols = union_window(regions, shape, halo=1)
                if rows.stop <= rows.start or cols.stop <= cols.start:
                    continue
                frame = chunk[k]
                origin = (rows.start, cols.start)
                ta = time.perf_counter()
                if forces:
                    flat = flatten_stage.flatten(frame, background, rows, cols)
                    res = g2_stage.region_forces(
                        flat, regions, conv, origin=origin,
                        g2_floor=0.0 if floor is None else floor[rows, cols],
                        names=plan.regions)
                    fz = 0.0
                    for name, col in (("left", "F_left_N"), ("right", "F_right_N"),
                                      ("tip", "F_tip_N")):
                        if name in res:
                            out[col][i] = res[name].force_N
                            fz += res[name].fz_up_N
                            out_of_range += res[name].out_of_range
                    out["F_z_N"][i] = fz
                tb = time.perf_counter()
                if clusters:
                    bright = flatten_stage.bright_mask(frame, background, thr, rows, cols)
                    out["cluster_size"][i] = cluster_stage.cluster_size(bright, regions,
                                                                        min_edge, origin)
                tc = time.perf_counter()
                t_g2 += tb - ta
                t_cl += tc - tb
            bar.update(len(chunk))
    timer.seconds["forces"] = timer.seconds.get("forces", 0.0) + t_g2
    timer.seconds["clusters"] = timer.seconds.get("clusters", 0.0) + t_cl
    if out_of_range:
        hi = conv.g2_high if conv is not None else float("nan")
        warn.append(f"{out_of_range} region-frames had a grain patch above the calibrated G2 "
                    f"range (> {hi:.4g}); their forces are extrapolated")
    return out, warn


def _write_outputs(out_dir: Path, table: pd.DataFrame, run: dict) -> None:
    """Write both reports into ``out_dir`` atomically (temporary files, then rename)."""
    created = not out_dir.exists()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out_dir}: cannot create the output folder ({exc.strerror})") from None
    tmp = []
    try:
        for name in ("trajectory.csv", "run.json"):
            fd, path = tempfile.mkstemp(prefix=f".{name}.", dir=out_dir)
            os.close(fd)
            tmp.append((path, out_dir / name))
        table.to_csv(tmp[0][0], index=False, float_format="%.9g")
        with open(tmp[1][0], "w") as fh:
            json.dump(_finite_or_null(run), fh, indent=2, allow_nan=False)
            fh.write("\n")
        for src, dst in tmp:
            os.replace(src, dst)
    except OSError as exc:
        for src, _ in tmp:
            if os.path.exists(src):
                os.unlink(src)
        if created:
            try:
                out_dir.rmdir()
            except OSError:
                pass
        raise InputError(f"{out_dir}: cannot write the reports ({exc.strerror or exc})") from None


def _finite_or_null(value):
    """JSON-ready copy: numpy scalars to Python, NaN and inf to null."""
    if isinstance(value, dict):
        return {str(k): _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_null(v) for v in value]
    if isinstance(value, np.ndarray):
        return [_finite_or_null(v) for v in value.tolist()]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value
