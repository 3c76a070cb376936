"""Run many independent jobs (stacks, trajectories) on a local pool or a Dask cluster.

Every job is a picklable call ``fn(job)``. A job that fails is reported with a
one-line reason and does not stop the others. Results come back in the order of
the jobs, so a parallel run writes exactly what the serial run writes.

Examples
--------
>>> results = run_jobs(abs, [-1, 2], workers=1)
>>> [r.value for r in results]
[1, 2]
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
import sys
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from .errors import InputError


@dataclass
class JobResult:
    """Outcome of one job.

    Attributes
    ----------
    job : object
        The job as given.
    ok : bool
        True when the call returned.
    value : object
        What the call returned (None on failure).
    error : str
        One-line reason on failure, empty otherwise.
    """

    job: Any
    ok: bool
    value: Any = None
    error: str = ""


def _single_thread_libraries() -> None:
    """One thread per worker process for the numeric libraries: the pool parallelises."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    try:
        import cv2
        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - cv2 is a dependency
        pass


class _Guarded:
    """``fn`` wrapped so that any failure becomes a :class:`JobResult` (picklable)."""

    def __init__(self, fn: Callable):
        self.fn = fn

    def __call__(self, job):
        try:
            return JobResult(job, True, self.fn(job))
        except InputError as exc:
            return JobResult(job, False, None, str(exc))
        except Exception as exc:  # noqa: BLE001 - one failing stack must not stop the others
            return JobResult(job, False, None, f"{type(exc).__name__}: {exc}")


def default_workers() -> int:
    """Number of local worker processes: the usable cores."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


def run_jobs(fn: Callable, jobs: Sequence, *, workers: int | None = None,
             scheduler: str | None = None, progress: Callable[[JobResult], None] | None = None
             ) -> list[JobResult]:
    """Run ``fn(job)`` for every job; never raises for a failing job.

    Parameters
    ----------
    fn : callable
        Module-level function (picklable).
    jobs : sequence
        Picklable job descriptions.
    workers : int, optional
        Local worker processes; default: the usable cores; 1 runs in this process.
    scheduler : str, optional
        Address of a Dask distributed scheduler (``tcp://host:port``); when given,
        the jobs run on that cluster instead of the local pool.
    progress : callable, optional
        Called with each :class:`JobResult` as it completes.

    Returns
    -------
    list of JobResult
        In the order of ``jobs``.
    """
    guarded = _Guarded(fn)
    jobs = list(jobs)
    results: list[JobResult | None] = [None] * len(jobs)
    if scheduler:
        try:
            from dask.distributed import Client, as_completed
        except ImportError as exc:  # pragma: no cover - dask is a dependency
            raise InputError(f"--scheduler: dask.distributed is not installed ({exc})") from None
        try:
            client = Client(scheduler, timeout="10s", set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise InputError(f"--scheduler: cannot reach {scheduler} ({exc})") from None
        try:
            futures = client.map(guarded, jobs, pure=False)
            index = {f.key: i for i, f in enumerate(futures)}
            for fut in as_completed(futures):
                res = fut.result()
                results[index[fut.key]] = res
                if progress:
                    progress(res)
        finally:
            client.close()
        return results  # type: ignore[return-value]
    n = default_workers() if workers is None else max(1, int(workers))
    n = min(n, max(1, len(jobs)))
    if n == 1:
        for i, job in enumerate(jobs):
            results[i] = guarded(job)
            if progress:
                progress(results[i])
        return results  # type: ignore[return-value]
    method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    with cf.ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context(method),
                                initializer=_single_thread_libraries) as pool:
        futs = {pool.submit(guarded, job): i for i, job in enumerate(jobs)}
        for fut in cf.as_completed(futs):
            i = futs[fut]
            try:
                res = fut.result()
            except Exception as exc:  # noqa: BLE001 - a worker that died
                res = JobResult(jobs[i], False, None, f"worker failed: {exc}")
            results[i] = res
            if progress:
                progress(res)
    return results  # type: ignore[return-value]


def report_failures(results: Sequence[JobResult], what: str = "job") -> int:
    """Print one line per failed job on stderr; return the number of failures."""
    bad = [r for r in results if not r.ok]
    for r in bad:
        print(f"warning: {what} {r.job!s}: {r.error}", file=sys.stderr)
    return len(bad)
