"""Run time against error of ``photoimpact process`` on realistic synthetic stacks.

A thin wrapper of :func:`photoimpact.bench.run_bench` (the ``photoimpact bench``
command): renders the paper's camera (584 x 256 px, 0.5 mm/px, 40 kHz) and its
s = 1.5 triangle into a cache folder once, measures the read-only floor and
pepe-granular's G2 on the same frames, sweeps the settings that trade speed for
accuracy, each in a fresh process, and prints the table (seconds per 1,000 frames
and frames/s per stage, peak RSS, errors against the truth, Pareto front); writes
``bench.csv`` and ``bench.png``.

Usage::

    /tmp/venv/bin/python benchmarks/bench_process.py [--out DIR] [--quick] [--with-fit]
        [--only "default,1 core"] [--long-frames 20000] [--cache DIR]
"""

from __future__ import annotations

import argparse
import sys

from photoimpact.commands import bench as bench_command


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bench_command.add_arguments(parser)
    return bench_command.run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
