"""``photoimpact fit RUN_DIR... --out DIR``: force law, drag coefficients and rotation.

Reads processed runs (``trajectory.csv`` + ``run.json``), groups them by
intruder, and writes ``forcelaw.csv``, ``rotation.csv``, ``summary.csv``,
``model_fit.json`` (SPEC.md), ``fit_log.txt`` and PNG figures to ``DIR``.
Runs that cannot be used are reported on stderr, one line each, and left out.
"""

from __future__ import annotations

import argparse
import math
import sys

from ..fit import FitParams, RotationParams, run_fit, summary_text
from ..fit import compare as cmp
from ..fit import forcelaw as fl
from ..fit import photodrag as pd_
from ..fit import rotation as rot


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR",
                        help="processed run directories (a folder of them is expanded)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    g = parser.add_argument_group("force law")
    g.add_argument("--bin-width-m", type=float, default=fl.DEFAULT_BIN_WIDTH_M,
                   help="depth-bin width [m] (default %(default)g: one grain diameter)")
    g.add_argument("--min-n", type=int, default=fl.DEFAULT_MIN_TRAJECTORIES,
                   help="fewest trajectories in a depth bin (default %(default)d)")
    g.add_argument("--min-v2-range", type=float, default=fl.DEFAULT_MIN_V2_RANGE_M2_S2,
                   help="smallest v^2 range across a bin's trajectories [m^2/s^2] "
                        "(default %(default)g)")
    g.add_argument("--h0-margin-grains", type=float, default=fl.DEFAULT_H0_MARGIN_GRAINS,
                   help="h0 plateau and photoelastic fits start this many grain diameters "
                        "beyond the nose's submersion depth (default %(default)g)")
    g = parser.add_argument_group("photoelastic drag")
    g.add_argument("--photo-min-speed", type=float, default=pd_.PAPER_PHOTO_MIN_SPEED_M_S,
                   help="fit F against v^2 for v above this [m/s] (default %(default)g, "
                        "the paper's)")
    g.add_argument("--lowpass-hz", type=float, default=pd_.DEFAULT_FORCE_LOWPASS_HZ,
                   help="low-pass cut-off of the force series [Hz] (default %(default)g)")
    g = parser.add_argument_group("rotation")
    g.add_argument("--min-v0", type=float, default=rot.PAPER_MIN_V0_M_S,
                   help="keep trajectories with v0 above this [m/s] (default %(default)g)")
    g.add_argument("--min-tilt-deg", type=float, default=math.degrees(rot.DEFAULT_MIN_TILT_RAD),
                   help="a trajectory must tilt beyond this [deg] (default %(default)g; the "
                        f"paper: {math.degrees(rot.PAPER_MIN_TILT_RAD):g})")
    g.add_argument("--min-tilted-ms", type=float,
                   default=1e3 * rot.DEFAULT_MIN_TILTED_DURATION_S,
                   help="... for at least this long [ms] (default %(default)g; the paper: "
                        f"{1e3 * rot.PAPER_MIN_TILTED_DURATION_S:g})")
    g.add_argument("--theta-floor-deg", type=float,
                   default=math.degrees(rot.DEFAULT_THETA_FLOOR_RAD),
                   help="smallest |theta| fitted [deg] (default %(default)g)")
    g.add_argument("--max-lambda-error", type=float, default=rot.DEFAULT_MAX_LAMBDA_ERROR,
                   help="largest |lambda'+/lambda+ - 1| in the fit window "
                        "(default %(default)g)")
    g.add_argument("--min-points", type=int, default=rot.DEFAULT_MIN_POINTS,
                   help="fewest samples in the fit window (default %(default)d)")
    g.add_argument("--min-growth", type=float, default=rot.DEFAULT_MIN_GROWTH,
                   help="smallest growth factor of |theta| in the window (default %(default).3g)")
    g.add_argument("--rotation-method", choices=rot.METHODS, default="two_mode",
                   help="two_mode: the paper's theta = A exp(lambda+ z) + B exp(lambda- z) "
                        "with lambda- = h0/m - lambda+; line: a straight line in ln|theta| "
                        "(default %(default)s)")
    g.add_argument("--rotation-start-grains", type=float,
                   default=cmp.DEFAULT_ROTATION_START_GRAINS,
                   help="the rotation fit starts this many grain diameters below impact "
                        "(default %(default)g)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")


def params_from_args(args) -> FitParams:
    """FitParams from the parsed command line."""
    return FitParams(
        bin_width_m=args.bin_width_m, min_trajectories=args.min_n,
        min_v2_range_m2_s2=args.min_v2_range, h0_margin_grains=args.h0_margin_grains,
        photo_min_speed_m_s=args.photo_min_speed, lowpass_hz=args.lowpass_hz,
        rotation=RotationParams(
            min_v0_m_s=args.min_v0, min_tilt_rad=math.radians(args.min_tilt_deg),
            min_tilted_duration_s=1e-3 * args.min_tilted_ms,
            theta_floor_rad=math.radians(args.theta_floor_deg),
            max_lambda_error=args.max_lambda_error, min_points=args.min_points,
            min_growth=args.min_growth, method=args.rotation_method),
        rotation_start_grains=args.rotation_start_grains)


def _check(args) -> None:
    from ..errors import InputError
    if not args.bin_width_m > 0:
        raise InputError(f"--bin-width-m: must be > 0, got {args.bin_width_m:g}")
    if args.min_n < 2:
        raise InputError(f"--min-n: must be >= 2, got {args.min_n}")
    if not args.lowpass_hz >= pd_.MIN_FORCE_LOWPASS_HZ:
        raise InputError(f"--lowpass-hz: must be at least {pd_.MIN_FORCE_LOWPASS_HZ:g} Hz, got "
                         f"{args.lowpass_hz:g}")
    if args.min_points < 3:
        raise InputError(f"--min-points: must be >= 3, got {args.min_points}")
    if not args.rotation_start_grains >= 0:
        raise InputError(f"--rotation-start-grains: must be >= 0, got "
                         f"{args.rotation_start_grains:g}")


def run(args) -> int:
    _check(args)
    report = run_fit(args.run_dirs, args.out, params_from_args(args),
                     figures=not args.no_figures)
    for p in report.problems:
        print(f"warning: {p}", file=sys.stderr)
    print(summary_text(report.result, report.problems))
    notes = list(report.result.messages)
    for r in report.result.groups:
        notes += [f"{r.name}: {m}" for m in r.messages]
    for n in notes:
        print(f"note: {n}")
    print(f"wrote {len(report.files)} files to {args.out} (details in fit_log.txt)")
    return 0
