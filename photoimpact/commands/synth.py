"""``photoimpact synth``: render a synthetic impact video with its ground truth.

Example::

    photoimpact synth --scene pipelines/triangle_s1.5.toml --v0 3.55 --seed 1 --out run1

writes ``run1/frames.tif``, ``truth.csv``, ``scene.toml``, ``calibration.tif``,
``calibration.csv`` and ``world.json`` (see :mod:`photoimpact.synth.driver`).
"""

from __future__ import annotations

import argparse
import math

from ..errors import InputError
from ..scene import load_scene


#: Fastest impact the synthetic world renders [m/s]: the paper's impacts are 1-7 m/s,
#: and far above them (10^6 m/s) the world's integration of the impact has no frames.
MAX_V0_M_S = 100.0


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``photoimpact synth``."""
    from ..synth.driver import DEFAULT_HEIGHT_PX, DEFAULT_WIDTH_PX

    parser.add_argument("--scene", required=True, help="scene file (TOML, SPEC.md)")
    parser.add_argument("--v0", required=True, type=_float, help="impact speed [m/s]")
    parser.add_argument("--seed", type=int, default=0,
                        help="random seed: the same seed gives the same files (default 0)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--height", type=int, default=DEFAULT_HEIGHT_PX,
                        help=f"frame height [px] (default {DEFAULT_HEIGHT_PX})")
    parser.add_argument("--width", type=int, default=DEFAULT_WIDTH_PX,
                        help=f"frame width [px] (default {DEFAULT_WIDTH_PX})")
    parser.add_argument("--fps", type=_float, default=None,
                        help="frame rate [1/s] (default: the scene's)")
    parser.add_argument("--m-per-px", type=_float, default=None, dest="m_per_px",
                        help="scale [m/px] (default: the scene's)")
    parser.add_argument("--surface-row", type=_float, default=None, dest="surface_row",
                        help="bed surface row [px] (default: the scene's)")
    parser.add_argument("--duration-s", type=_float, default=None, dest="duration_s",
                        help="time after impact to render [s] (default: until rest "
                             "plus a margin)")
    parser.add_argument("--no-noise", action="store_true",
                        help="leave out the camera noise")
    parser.add_argument("--world", action="append", default=[], metavar="NAME=VALUE",
                        help="set a parameter of the synthetic world, e.g. b0_kg_m2=5.0 "
                             "or k_N_m=80 (repeatable; names as in world.json)")


def run(args: argparse.Namespace) -> int:
    """Render the impact and print a short summary."""
    from ..synth.driver import scene_with_overrides, synthesize
    from ..synth.dynamics import WorldParameters

    for name, value in (("--fps", args.fps), ("--m-per-px", args.m_per_px)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise InputError(f"{name}: must be > 0, got {value:g}")
    if args.surface_row is not None and not math.isfinite(args.surface_row):
        raise InputError(f"--surface-row: must be finite, got {args.surface_row:g}")
    if args.seed < 0:
        raise InputError(f"--seed: must be >= 0, got {args.seed}")
    if not (math.isfinite(args.v0) and 0 < args.v0 <= MAX_V0_M_S):
        raise InputError(f"--v0: must be a speed > 0 and at most {MAX_V0_M_S:g} m/s, got "
                         f"{args.v0:g}")
    overrides = {}
    for item in args.world:
        name, sep, value = item.partition("=")
        if not sep:
            raise InputError(f"--world: expected NAME=VALUE, got {item!r}")
        overrides[name.strip()] = value.strip()
    try:
        world = WorldParameters().with_overrides(overrides)
    except ValueError as exc:
        raise InputError(f"--world: {exc}") from None
    scene = scene_with_overrides(load_scene(args.scene), fps=args.fps, m_per_px=args.m_per_px,
                                 surface_row=args.surface_row)
    res = synthesize(scene, args.v0, args.seed, args.out, height_px=args.height,
                     width_px=args.width, duration_s=args.duration_s,
                     noise=not args.no_noise, world=world)
    stop = (f"rest at z = {100 * res.z_stop_m:.1f} cm after {1e3 * res.t_stop_s:.1f} ms"
            if math.isfinite(res.t_stop_s) else "not at rest by the end")
    print(f"synth: {scene.intruder.label()} at v0 = {args.v0:g} m/s, {res.n_frames} frames "
          f"({args.height} x {args.width} px at {scene.camera.fps:g} fps), impact at frame "
          f"{res.impact_frame}, {stop}, final tilt {math.degrees(res.theta_end_rad):.1f} deg "
          f"-> {res.out_dir}")
    return 0
