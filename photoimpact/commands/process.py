"""``photoimpact process``: frames of one impact in, ``trajectory.csv`` and ``run.json`` out.

Examples
--------
::

    photoimpact process sample_data/frames.tif --scene sample_data/scene.toml \\
        --calibration sample_data/calibration.toml --out out/sample
    photoimpact process a.tif b.tif c.tif --scene S.toml --out out/ --workers 2
    photoimpact process stacks/*.tif --scene S.toml --out out/ --scheduler tcp://10.0.0.5:8786

With one stack, ``--workers`` cores share its frames (``photoimpact.process``,
"Both cores on one stack"). With several stacks, each gets its own folder
``OUT/<stack name>/`` and the stacks run on a pool of ``--workers`` processes (one
core each) or on a Dask cluster; stacks whose reports are complete and newer than
the stack, scene and calibration are skipped (``--force`` redoes them); a failing
stack is reported and the others go on. Either way the reports are byte for byte
those of a run on one core.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from ..parallel import LOCAL_BACKENDS
from ..plan import REQUESTABLE, parse_only
from ..scene import Scene, load_calibration, load_scene


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``photoimpact process``."""
    parser.add_argument("frames", nargs="+", metavar="FRAMES",
                        help="multi-page TIFF, folder of TIFF/PNG frames, or Photron .cihx/.cih")
    parser.add_argument("--scene", required=True, metavar="SCENE.toml", help="scene file")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--calibration", metavar="CAL.toml",
                        help="calibration from `photoimpact calibrate` (overrides the scene's)")
    parser.add_argument("--only", metavar="STAGES",
                        help=f"comma-separated stages to run, from {', '.join(REQUESTABLE)} "
                             "(pose and kinematics always run)")
    parser.add_argument("--cutoff-hz", type=float, metavar="HZ",
                        help="low-pass cutoff of the derivatives (default: from the frame rate "
                             "and the measured pose noise)")
    parser.add_argument("--chunk-frames", type=int, default=None, metavar="N",
                        help="frames read at a time per worker (default 64): sets the "
                             "memory; other sizes move the pose by a few thousandths of a "
                             "pixel")
    parser.add_argument("--workers", type=int, metavar="N",
                        help="cores: for one stack, workers sharing its frames; for several, "
                             "stacks processed at once (default: all cores)")
    parser.add_argument("--backend", choices=LOCAL_BACKENDS, default=None,
                        help="how one stack's workers run: thread (default), fork (processes "
                             "forked for each pass) or pool (processes kept from run to run "
                             "of one Python process, forked when it starts its second stack; "
                             "a command that processes one stack runs it on threads, which "
                             "is faster there); the results are the same")
    parser.add_argument("--segments", type=int, default=None, metavar="N",
                        help="pieces the pose pass cuts a stack into (results depend on it, "
                             "not on --workers; default 2)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run the stacks on a Dask distributed scheduler (tcp://host:port)")
    parser.add_argument("--force", action="store_true",
                        help="redo stacks whose reports are already up to date")
    parser.add_argument("--quiet", action="store_true", help="no summary, no progress bar")


@dataclass(frozen=True)
class StackJob:
    """One stack to process (picklable for the worker pool).

    Attributes
    ----------
    frames : str
    scene_path : str
    calibration : str or None
    out_dir : str
    only : frozenset or None
    cutoff_hz : float or None
    chunk_frames : int or None
    segments : int or None
    stack_workers : int or None
        Cores for this one stack (None: all; 1 when stacks run side by side).
    backend : str or None
        How this stack's workers run (``ProcessSettings.backend``; None: its default).
    """

    frames: str
    scene_path: str
    calibration: str | None
    out_dir: str
    only: frozenset | None = None
    cutoff_hz: float | None = None
    chunk_frames: int | None = None
    segments: int | None = None
    stack_workers: int | None = 1
    backend: str | None = None

    def __str__(self) -> str:
        return self.frames


def load_scene_with_calibration(scene_path, calibration) -> Scene:
    """The scene, with the calibration's ``[photoelastic]`` table applied when given."""
    scene = load_scene(scene_path)
    if calibration:
        scene = load_calibration(calibration, scene)
    return scene


def run_stack_job(job: StackJob, progress: bool | None = False, log=None) -> dict:
    """Process one stack (used by the pool, by ``study`` and by the single-stack command)."""
    from ..process import ProcessSettings, process_stack
    scene = load_scene_with_calibration(job.scene_path, job.calibration)
    kwargs = {"progress": progress, "workers": job.stack_workers}
    for name in ("cutoff_hz", "chunk_frames", "segments", "backend"):
        if getattr(job, name) is not None:
            kwargs[name] = getattr(job, name)
    return process_stack(job.frames, scene, job.out_dir,
                         only=set(job.only) if job.only else None,
                         settings=ProcessSettings(**kwargs), log=log)


def up_to_date(job: StackJob) -> bool:
    """True when the job's reports exist, are complete and newer than all its inputs."""
    out = Path(job.out_dir)
    run_json, traj = out / "run.json", out / "trajectory.csv"
    if not (run_json.is_file() and traj.is_file()):
        return False
    try:
        run = json.loads(run_json.read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(run, dict) or run.get("frames_path") != str(Path(job.frames)):
        return False                # (not a report of ours: redone)
    newest_input = 0.0
    for p in (job.frames, job.scene_path, job.calibration):
        if p:
            path = Path(p)
            stamps = [path.stat().st_mtime]
            if path.is_dir():
                stamps += [f.stat().st_mtime for f in path.iterdir()]
            newest_input = max(newest_input, *stamps)
    return min(run_json.stat().st_mtime, traj.stat().st_mtime) >= newest_input


def _summary(run: dict, out_dir: str) -> str:
    """Short human summary of a run."""
    def fmt(v, unit, scale=1.0, f=".4g"):
        return "n/a" if v is None else f"{v * scale:{f}} {unit}"
    lines = [f"{run['frames']} frames, impact at frame {run['impact_frame']:.2f}, "
             f"v0 = {fmt(run['v0_m_s'], 'm/s')}, stop at t = {fmt(run['t_stop_s'], 'ms', 1e3)}, "
             f"z = {fmt(run['z_stop_m'], 'cm', 1e2)}"]
    lines.append("stages: " + "; ".join(f"{k} {v}" for k, v in run["stages"].items()))
    for w in run.get("warnings", []):
        lines.append(f"warning: {w}")
    lines.append(f"wrote {Path(out_dir) / 'trajectory.csv'} and run.json")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run ``photoimpact process``."""
    only = parse_only(args.only)
    for p in args.frames:
        if not Path(p).exists():
            raise InputError(f"{p}: no such file or folder")
    if args.chunk_frames is not None and args.chunk_frames < 1:
        raise InputError(f"--chunk-frames: must be >= 1, got {args.chunk_frames}")
    if args.cutoff_hz is not None and not args.cutoff_hz > 0:
        raise InputError(f"--cutoff-hz: must be > 0, got {args.cutoff_hz}")
    for name in ("workers", "segments"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise InputError(f"--{name}: must be >= 1, got {value}")
    # validate scene and calibration once, before any work
    scene = load_scene_with_calibration(args.scene, args.calibration)
    if args.cutoff_hz is not None:
        from ..kinematics import cutoff_problem
        problem = cutoff_problem(args.cutoff_hz, scene.camera.fps)
        if problem:
            raise InputError(f"--cutoff-hz: {problem} ({args.scene})")
    common = dict(scene_path=args.scene, calibration=args.calibration,
                  only=frozenset(only) if only else None, cutoff_hz=args.cutoff_hz,
                  chunk_frames=args.chunk_frames, segments=args.segments)
    if len(args.frames) == 1 and not args.scheduler:
        job = StackJob(frames=args.frames[0], out_dir=args.out, stack_workers=args.workers,
                       backend=args.backend, **common)
        run_info = run_stack_job(job, progress=None if not args.quiet else False)
        if not args.quiet:
            print(_summary(run_info, args.out))
        return 0
    from ..parallel import report_failures, run_jobs
    names = [Path(p).stem if Path(p).is_file() else Path(p).name for p in args.frames]
    if len(set(names)) != len(names):
        names = [f"{i:03d}_{n}" for i, n in enumerate(names)]
    jobs = [StackJob(frames=p, out_dir=str(Path(args.out) / n), **common)
            for p, n in zip(args.frames, names)]
    todo = [j for j in jobs if args.force or not up_to_date(j)]
    skipped = len(jobs) - len(todo)
    if not args.quiet and skipped:
        print(f"{skipped} of {len(jobs)} stacks already up to date (use --force to redo)")

    def progress(res):
        if not args.quiet:
            state = "ok" if res.ok else "FAILED"
            print(f"  {state}: {res.job.frames}", file=sys.stderr)

    results = run_jobs(run_stack_job, todo, workers=args.workers, scheduler=args.scheduler,
                       progress=progress)
    failed = report_failures(results, "stack")
    if not args.quiet:
        print(f"processed {len(todo) - failed} stacks, {failed} failed, {skipped} up to date; "
              f"reports in {args.out}/")
    return 2 if failed else 0
