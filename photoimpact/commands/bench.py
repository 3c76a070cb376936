"""``photoimpact bench``: run time against error on synthetic stacks with truth.

Examples
--------
::

    photoimpact bench --out bench_out                  # realistic stacks (584 x 256, 40 kHz)
    photoimpact bench --quick --out bench_out          # small stacks, short sweep
    photoimpact bench --with-fit --only "default,probes 60" --out bench_out

See :mod:`photoimpact.bench` for what is measured.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``photoimpact bench``."""
    parser.add_argument("--out", default="bench_out", metavar="DIR",
                        help="folder for bench.csv, bench.png and the runs' reports "
                             "(default bench_out)")
    parser.add_argument("--cache", metavar="DIR",
                        help="folder of the rendered stacks (default ~/.cache/photoimpact/bench)")
    parser.add_argument("--quick", action="store_true",
                        help="small stacks (288 x 128 px, 10 kHz) and a short sweep")
    parser.add_argument("--with-fit", action="store_true",
                        help="also fit a small ensemble per setting (h0 and lambda+ errors)")
    parser.add_argument("--only", metavar="NAMES",
                        help="comma-separated settings to run (default: all)")
    parser.add_argument("--scene", metavar="SCENE.toml",
                        help="scene of the stacks (default: the repository's "
                             "pipelines/triangle_s1.5.toml)")
    parser.add_argument("--repeats", type=int, default=3, metavar="N",
                        help="runs per stack and setting; the first loads the compiled "
                             "kernels, the fastest of the others is reported (default 3)")
    parser.add_argument("--rounds", type=int, default=2, metavar="N",
                        help="passes over the whole sweep, each setting keeping its fastest "
                             "(a slow spell of a shared machine then hits every setting "
                             "alike; default 2)")
    parser.add_argument("--pairs", type=int, default=4, metavar="N",
                        help="pairs of runs, the default's and a setting's by turns in one "
                             "process, that time each setting against the default in each "
                             "pass (default 4)")
    parser.add_argument("--long-frames", type=int, metavar="N",
                        help="also time the default on an N-frame stack (memory flatness)")


def run(args: argparse.Namespace) -> int:
    """Run ``photoimpact bench``."""
    from ..bench import run_bench
    from ..errors import InputError
    if args.repeats < 1:
        raise InputError(f"--repeats: must be >= 1, got {args.repeats}")
    if args.rounds < 1:
        raise InputError(f"--rounds: must be >= 1, got {args.rounds}")
    if args.pairs < 1:
        raise InputError(f"--pairs: must be >= 1, got {args.pairs}")
    if args.long_frames is not None and args.long_frames < 1000:
        raise InputError(f"--long-frames: must be >= 1000, got {args.long_frames}")
    only = [s.strip() for s in args.only.split(",") if s.strip()] if args.only else None
    run_bench(args.out, cache=args.cache, quick=args.quick, with_fit=args.with_fit, only=only,
              scene_path=args.scene, repeats=args.repeats, rounds=args.rounds,
              pairs=args.pairs, long_frames=args.long_frames,
              say=lambda line: print(line, flush=True))
    return 0
