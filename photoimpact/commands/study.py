"""``photoimpact study RECIPE.toml --out DIR``: the end-to-end study (the main job).

Examples
--------
::

    photoimpact study pipelines/study_default.toml --out out/study
    photoimpact study pipelines/study_paper.toml --out out/paper --scheduler tcp://10.0.0.5:8786
"""

from __future__ import annotations

import argparse

from ..errors import InputError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``photoimpact study``."""
    parser.add_argument("recipe", metavar="RECIPE.toml", help="study recipe (see pipelines/)")
    parser.add_argument("--out", required=True, metavar="DIR", help="study folder")
    parser.add_argument("--workers", type=int, metavar="N",
                        help="local worker processes (default: the recipe's, else all cores)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run on a Dask distributed scheduler (tcp://host:port)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def run(args: argparse.Namespace) -> int:
    """Run ``photoimpact study``."""
    from ..study import run_study
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers: must be >= 1, got {args.workers}")
    outcome = run_study(args.recipe, args.out, workers=args.workers, scheduler=args.scheduler,
                        quiet=args.quiet)
    if not args.quiet:
        print(outcome.report.read_text())
    # as `process` of many stacks: the report holds the others, the status says some failed
    return 2 if outcome.n_failed else 0
