"""What the machine's second core adds, by kind of work.

``photoimpact bench`` finds two workers of ``process`` only 1.1–1.6x as fast as one,
with 30–50 % more CPU time per frame. This script measures what two cores give on
loops that share nothing (no GIL, no common data), so that the pipeline's scaling
can be read against the machine's:

* a **scalar chain** (one dependent multiply-add after another: latency-bound, it
  leaves a core's execution units mostly idle);
* a **vector loop** (independent multiply-adds over 32 kB held in L1/L2, compiled
  to SIMD: throughput-bound, the kind of work of the pose, G² and cluster kernels);
* a **copy within L2** (128 kB) and a **copy through memory** (16 MB, numpy);
* an **interpreter loop** (pure Python).

Each kind runs once alone and then as two copies at once, in two threads
(compiled, ``nogil``) or in two forked processes (numpy and Python), by turns,
``--trials`` times; the script prints the throughput of two copies over one's
(2.0: the second core adds a whole core) as the median and the range over the
trials. On this VM, one set of trials: scalar chain 1.93–2.02 (median 1.97),
vector loop 1.39–2.00 (median 1.55): the vector units do not scale as the
latency-bound work does, so the compiled kernels slow down beside each other.

Usage::

    /tmp/venv/bin/python benchmarks/bench_cores.py [--trials 8]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import threading
import time

import numpy as np
from numba import njit

#: Multiply-add constants of the compiled loops (values stay finite for ~1e9 steps).
GROWTH = 1.0000001
STEP = 1.0e-9
#: Work sizes: ~0.2 s a copy on this machine.
SCALAR_STEPS = 300_000_000
VECTOR_WORDS, VECTOR_SWEEPS = 4096, 300_000          # 32 kB of float64
L2_WORDS, L2_COPIES = 16_384, 40_000                 # 128 kB
MEMORY_WORDS, MEMORY_COPIES = 2_000_000, 40          # 16 MB
PYTHON_STEPS = 3_000_000


@njit(nogil=True)
def _scalar_chain(x, n):  # pragma: no cover - compiled
    for _ in range(n):
        x = x * GROWTH + STEP
    return x


@njit(nogil=True, fastmath=True)
def _vector_loop(a, n):  # pragma: no cover - compiled
    for _ in range(n):
        for i in range(a.size):
            a[i] = a[i] * GROWTH + STEP
    return a[0]


def _timed(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def _in_threads(fn, make_args, copies: int) -> float:
    """Wall time of ``copies`` threads each running ``fn(*make_args())``."""
    threads = [threading.Thread(target=fn, args=make_args()) for _ in range(copies)]
    t0 = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    return time.perf_counter() - t0


def _copy(words: int, copies: int) -> None:
    a = np.ones(words)
    b = np.empty_like(a)
    for _ in range(copies):
        np.copyto(b, a)


def _python_loop(n: int) -> int:
    s = 0
    for i in range(n):
        s += i * i % 7
    return s


def _compiled_ratio(fn, make_args) -> float:
    one = _in_threads(fn, make_args, 1)
    two = _in_threads(fn, make_args, 2)
    return 2.0 * one / two


def _process_ratio(pool, fn, *args) -> float:
    one = pool.apply(_timed, (fn, *args))
    jobs = [pool.apply_async(_timed, (fn, *args)) for _ in range(2)]
    two = max(j.get() for j in jobs)
    return 2.0 * one / two


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=8, help="trials of each kind (default 8)")
    args = ap.parse_args()
    _scalar_chain(1.0, 1)
    _vector_loop(np.ones(8), 1)
    ratios: dict[str, list[float]] = {k: [] for k in (
        "scalar chain (threads)", "vector loop, 32 kB (threads)", "copy within L2, 128 kB (processes)",
        "copy through memory, 16 MB (processes)", "interpreter loop (processes)")}
    keys = list(ratios)
    with mp.get_context("fork").Pool(2) as pool:
        for _ in range(args.trials):
            ratios[keys[0]].append(_compiled_ratio(_scalar_chain, lambda: (1.0, SCALAR_STEPS)))
            ratios[keys[1]].append(_compiled_ratio(
                _vector_loop, lambda: (np.ones(VECTOR_WORDS), VECTOR_SWEEPS)))
            ratios[keys[2]].append(_process_ratio(pool, _copy, L2_WORDS, L2_COPIES))
            ratios[keys[3]].append(_process_ratio(pool, _copy, MEMORY_WORDS, MEMORY_COPIES))
            ratios[keys[4]].append(_process_ratio(pool, _python_loop, PYTHON_STEPS))
    print(f"two copies' throughput over one's, {args.trials} trials (2.00: a whole second core)")
    for name, r in ratios.items():
        r = np.asarray(r)
        print(f"  {name:40s} median {np.median(r):.2f}  range {r.min():.2f}-{r.max():.2f}")


if __name__ == "__main__":
    main()
