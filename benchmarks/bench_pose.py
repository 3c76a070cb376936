"""Accuracy and speed of the pose stage on realistic synthetic impacts.

Renders impacts with ``photoimpact synth`` at the paper's camera (256 x 584 px at
0.5 mm/px, 40 kHz; Clark, Petersen & Behringer, Sec. III A), tracks them with
:func:`photoimpact.stages.pose.track_pose` and prints, against ``truth.csv``:

* RMS and largest errors of the centre of mass (x, z in px and mm) and of theta,
  over the frames where the visible outline fixed the whole pose (held frames, whose
  held tilt or depth comes with a stated uncertainty instead, are reported apart:
  their largest error in units of that uncertainty);
* the impact instant (frames), the speed at impact (%), the stop time (ms);
* the time per frame of the tracking (best of a few passes over the stack held in
  memory, wall clock and CPU), and of one pass straight from the TIFF file;
* the frames whose tilt or depth the visible outline left open and the tracker held
  at its prediction (a round nose with only its arc in view, a flat bottom on the
  bed surface line).

Another camera (``--fps``, ``--m-per-px``, ``--height``, ``--width``,
``--surface-row``: e.g. the default study's 1 mm/px, 20 kHz, 400 x 128 px, surface at
row 110) and the driver's background (``--background opening``: the median of the
opening frames, which at 20 kHz run well past the impact, as ``photoimpact process``
takes it) show the bed surface line's effect on a flat bottom.

A sweep over the settings that trade speed for accuracy follows (probe count,
fine iterations, with and without the pre-impact background), one row each, so
the speed/accuracy trade-off of the default can be seen.

Usage::

    /tmp/venv/bin/python benchmarks/bench_pose.py [--scene pipelines/triangle_s1.5.toml]
        [--v0 3.5] [--seed 1] [--keep DIR] [--no-sweep] [--background pre|opening]
        [--fps 20000 --m-per-px 1e-3 --height 400 --width 128 --surface-row 110]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from photoimpact.frames import open_frames  # noqa: E402
from photoimpact.geometry import IntruderGeometry  # noqa: E402
from photoimpact.scene import load_scene  # noqa: E402
from photoimpact import process  # noqa: E402
from photoimpact.stages import flatten  # noqa: E402
from photoimpact.stages import pose as pose_mod  # noqa: E402
from photoimpact.stages.flatten import estimate_background  # noqa: E402
from photoimpact.stages.pose import fit_impact, find_stop, track_pose  # noqa: E402
from photoimpact.synth.driver import scene_with_overrides, synthesize  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
#: The paper's camera (Sec. III A): the synth driver's default frame, 40 kHz, 0.5 mm/px.
HEIGHT_PX, WIDTH_PX = 584, 256


def _render(scene_path: Path, v0: float, seed: int, out: Path, args) -> float:
    t0 = time.perf_counter()
    scene = scene_with_overrides(load_scene(scene_path), fps=args.fps, m_per_px=args.m_per_px,
                                 surface_row=args.surface_row)
    synthesize(scene, v0, seed, out, height_px=args.height, width_px=args.width,
               progress=False)
    return time.perf_counter() - t0


def _background(frames: np.ndarray, pre: int, scene, how: str):
    """The pre-impact background, or the driver's from the opening frames."""
    if how == "pre":
        sub = frames[:pre]
    else:   # the driver's frames (photoimpact.process)
        n_open = min(len(frames), flatten.MAX_BACKGROUND_FRAMES)
        sub = frames[process._evenly_spaced(0, n_open, process.DEFAULT_BACKGROUND_FRAMES)]
    return estimate_background(sub, surface_row=scene.bed.surface_row,
                               grain_px=scene.bed.grain_diameter_m / scene.camera.m_per_px,
                               appearance=scene.intruder.appearance)


def _evaluate(run: Path, frames: np.ndarray, background, params: dict, passes: int = 3):
    scene = load_scene(run / "scene.toml")
    truth = pd.read_csv(run / "truth.csv")
    world = json.loads((run / "world.json").read_text())
    geom = IntruderGeometry(scene.intruder)
    mpp, fps = scene.camera.m_per_px, scene.camera.fps
    walls, cpus = [], []
    track = None
    # fine Gauss-Newton samplings per frame (the tracker's main cost), counted on the last pass
    counted = {"fine": 0}
    step = pose_mod._Fitter.step

    def counting_step(self, frames, pose, half_width, area, *a, **k):
        if area:
            counted["fine"] += len(pose)
        return step(self, frames, pose, half_width, area, *a, **k)
    for p in range(passes):
        counted["fine"] = 0
        pose_mod._Fitter.step = counting_step if p == passes - 1 else step
        t0, c0 = time.perf_counter(), time.process_time()
        track = track_pose(frames, geom, mpp, scene.intruder.appearance, background=background,
                           fps=fps, **params)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    pose_mod._Fitter.step = step
    n = len(frames)
    eu = track.u_px - truth.u_com_px.to_numpy()
    er = track.r_px - truth.r_com_px.to_numpy()
    et = np.degrees(track.theta_rad - truth.theta_rad.to_numpy())
    held = track.theta_held | track.r_held
    meas = track.visible & ~held
    z_u = np.abs(eu[held]) / track.sigma_u_px[held]
    z_r = np.abs(er[held]) / track.sigma_r_px[held]
    z_t = np.abs(np.radians(et[held])) / track.sigma_theta_rad[held]
    res = dict(frames=n, visible=int(track.visible.sum()), partly_out=int(track.partly_out.sum()),
               rms_x_px=float(np.sqrt(np.mean(eu[meas] ** 2))),
               rms_z_px=float(np.sqrt(np.mean(er[meas] ** 2))),
               rms_theta_deg=float(np.sqrt(np.mean(et[meas] ** 2))),
               max_x_px=float(np.max(np.abs(eu[meas]))), max_z_px=float(np.max(np.abs(er[meas]))),
               max_theta_deg=float(np.max(np.abs(et[meas]))),
               theta_held=int(track.theta_held.sum()), r_held=int(track.r_held.sum()),
               held_max_sigmas=float(max(np.max(z_u), np.max(z_r), np.max(z_t)))
               if held.any() else float("nan"),
               ms_per_frame=min(walls) / n * 1e3, cpu_ms_per_frame=min(cpus) / n * 1e3,
               fine_steps_per_frame=counted["fine"] / n,
               mpp=mpp)
    try:
        imp = fit_impact(track, geom, mpp, scene.bed.surface_row, fps,
                         gravity_m_s2=scene.bed.gravity_m_s2)
        true_frame = float(np.interp(0.0, truth.t_s, truth.frame))
        res["impact_err_frames"] = imp.frame - true_frame
        v0 = imp.v0_px_per_frame * mpp * fps
        res["v0_err_pct"] = 100.0 * (v0 / world["v0_m_s"] - 1.0)
        _, t_stop = find_stop(track, imp.frame, fps)
        res["t_stop_err_ms"] = 1e3 * (t_stop - world["trajectory"]["t_stop_s"])
    except Exception as exc:  # report, do not stop the benchmark
        res["impact_error"] = str(exc)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path, action="append",
                    help="scene file(s) (default: the s = 1.5 triangle and the s = 0 one)")
    ap.add_argument("--v0", type=float, default=3.5, help="impact speed [m/s]")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--keep", type=Path, help="render into / reuse this folder")
    ap.add_argument("--no-sweep", action="store_true", help="default settings only")
    ap.add_argument("--background", choices=("pre", "opening"), default="pre",
                    help="background from the pre-impact frames (default) or, as the driver "
                         "takes it, from the opening frames")
    ap.add_argument("--fps", type=float, help="frame rate [1/s] (default: the scene's)")
    ap.add_argument("--m-per-px", type=float, help="scale [m/px] (default: the scene's)")
    ap.add_argument("--height", type=int, default=HEIGHT_PX, help="frame height [px]")
    ap.add_argument("--width", type=int, default=WIDTH_PX, help="frame width [px]")
    ap.add_argument("--surface-row", type=float, help="bed surface row (default: the scene's)")
    args = ap.parse_args()
    scenes = args.scene or [REPO / "pipelines" / "triangle_s1.5.toml",
                            REPO / "pipelines" / "triangle_s0.toml"]
    base = args.keep or Path(tempfile.mkdtemp(prefix="bench_pose_"))
    for scene_path in scenes:
        cam = "" if (args.fps, args.m_per_px, args.surface_row) == (None, None, None) and \
            (args.height, args.width) == (HEIGHT_PX, WIDTH_PX) else \
            f"_{args.fps}_{args.m_per_px}_{args.height}x{args.width}_{args.surface_row}"
        run = base / f"{scene_path.stem}_v{args.v0:g}_s{args.seed}{cam}"
        if not (run / "truth.csv").exists():
            secs = _render(scene_path, args.v0, args.seed, run, args)
            print(f"rendered {run.name} in {secs:.1f} s")
        scene = load_scene(run / "scene.toml")
        truth = pd.read_csv(run / "truth.csv")
        stack = open_frames(run / "frames.tif")
        frames = np.ascontiguousarray(stack[:])
        pre = int((truth.t_s < 0).sum())
        bg = _background(frames, pre, scene, args.background)
        print(f"\n== {scene.intruder.label()}, v0 = {args.v0:g} m/s: {len(frames)} frames "
              f"{frames.shape[2]}x{frames.shape[1]} px at {scene.camera.m_per_px * 1e3:g} mm/px, "
              f"{scene.camera.fps:g} fps ({pre} before impact)")
        r = _evaluate(run, frames, bg, {})
        mm = scene.camera.m_per_px * 1e3
        print(f"visible {r['visible']}/{r['frames']}, partly out {r['partly_out']}, held: tilt "
              f"{r['theta_held']}, depth {r['r_held']} (largest error {r['held_max_sigmas']:.2f} "
              f"of their stated sigma; background: {args.background} frames)")
        for c in ("x", "z"):
            print(f"{c} RMS {r[f'rms_{c}_px']:.4f} px ({r[f'rms_{c}_px'] * mm:.4f} mm), "
                  f"max {r[f'max_{c}_px']:.3f} px")
        print(f"theta RMS {r['rms_theta_deg']:.4f} deg, max {r['max_theta_deg']:.3f} deg")
        if "impact_error" in r:
            print("impact:", r["impact_error"])
        else:
            print(f"impact {r['impact_err_frames']:+.3f} frames, v0 {r['v0_err_pct']:+.3f} %, "
                  f"t_stop {r['t_stop_err_ms']:+.3f} ms")
        print(f"speed: {r['ms_per_frame']:.4f} ms/frame wall ({1e3 / r['ms_per_frame']:.0f} "
              f"frames/s), {r['cpu_ms_per_frame']:.4f} ms/frame CPU, one core; "
              f"{r['fine_steps_per_frame']:.2f} fine steps per frame")
        # straight from the file, chunk by chunk, as the driver streams it
        t0 = time.perf_counter()
        track_pose(open_frames(run / "frames.tif"), IntruderGeometry(scene.intruder),
                   scene.camera.m_per_px, scene.intruder.appearance, background=bg,
                   fps=scene.camera.fps)
        dt = (time.perf_counter() - t0) / len(frames) * 1e3
        print(f"from the TIFF file (read + track): {dt:.4f} ms/frame")
        if args.no_sweep:
            continue
        print(f"\n{'setting':34s} {'ms/fr':>7s} {'x rms':>7s} {'z rms':>7s} {'th rms':>7s} "
              f"{'impact':>7s} {'v0 %':>7s} {'stop ms':>8s}")
        rows = [("default", {}, bg), ("no background", {}, None)]
        for n_probes in (60, 240):
            rows.append((f"n_probes {n_probes}", {"_n_probes": n_probes}, bg))
        for it in (1, 3):
            rows.append((f"fine_iterations {it}", {"fine_iterations": it}, bg))
        for name, params, b in rows:
            params = dict(params)
            n_probes = params.pop("_n_probes", None)
            if n_probes is not None:
                saved = pose_mod.DEFAULT_N_PROBES
                pose_mod.DEFAULT_N_PROBES = n_probes
            try:
                r = _evaluate(run, frames, b, params, passes=2)
            finally:
                if n_probes is not None:
                    pose_mod.DEFAULT_N_PROBES = saved
            imp = (f"{r.get('impact_err_frames', math.nan):+7.3f} "
                   f"{r.get('v0_err_pct', math.nan):+7.3f} "
                   f"{r.get('t_stop_err_ms', math.nan):+8.3f}")
            print(f"{name:34s} {r['ms_per_frame']:7.4f} {r['rms_x_px']:7.4f} {r['rms_z_px']:7.4f} "
                  f"{r['rms_theta_deg']:7.4f} {imp}")
    if not args.keep:
        import shutil
        shutil.rmtree(base, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
