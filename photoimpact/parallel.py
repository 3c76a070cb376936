"""Run many independent jobs (stacks, trajectories) on a local pool or a Dask cluster.

Every job is a picklable call ``fn(job)``. A job that fails is reported with a
one-line reason and does not stop the others. Results come back in the order of
the jobs, so a parallel run writes exactly what the serial run writes.

Examples
--------
>>> results = run_jobs(abs, [-1, 2], workers=1)
>>> [r.value for r in results]
[1, 2]

One stack on the cores of this machine
--------------------------------------
:func:`map_local` runs the pieces of one job (frame ranges of one stack) on the
local cores, either in threads (nothing to start or copy; the compiled ``nogil``
kernels, where the pipeline spends its time, run concurrently, the Python around
them takes turns) or in processes started by ``fork`` (they share the parent's
memory at the moment of the call -- the open memory-mapped stack, the
background, the pose track -- copy-on-write, so nothing large is pickled, and
each runs its own interpreter; starting them and copying the pages the
interpreter touches costs ~0.05 s per process), or in processes forked once and
kept for the next calls (``pool``: each piece's function is pickled to a file once
a call and loaded once a worker; the workers keep their heaps, so the frame buffers
are not faulted in again each pass). ``photoimpact bench`` measures all three.
"""

from __future__ import annotations

import atexit
import concurrent.futures as cf
import contextlib
import ctypes
import itertools
import multiprocessing as mp
import os
import pickle
import sys
import tempfile
import threading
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
            # this client is not the default one, so as_completed is given its loop
            for fut in as_completed(futures, loop=client.loop):
                i = index[fut.key]
                try:
                    res = fut.result()
                except Exception as exc:  # noqa: BLE001 - a worker that died
                    res = JobResult(jobs[i], False, None, f"worker failed: {exc}")
                results[i] = res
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


# --------------------------------------------------------------------------- one job, many cores

#: How :func:`map_local` runs the pieces: threads, ``fork``-started processes made for
#: each call, or a pool of forked processes kept from call to call (``pool``).
LOCAL_BACKENDS = ("thread", "fork", "pool")
#: Seconds between two looks at the workers' progress counter.
PROGRESS_POLL_S = 0.1

#: Functions handed to forked workers, by token (a fork copies this table, so the
#: function itself, often a closure over large arrays, is never pickled).
_FORK_TABLE: dict[int, tuple[Callable, Any]] = {}
_FORK_TOKENS = itertools.count()


def can_fork() -> bool:
    """True when this process may start ``fork`` children (POSIX, not a daemon)."""
    return "fork" in mp.get_all_start_methods() and not mp.current_process().daemon


def _forked_call(token: int, item):
    fn, counter = _FORK_TABLE[token]

    def tick(n: int) -> None:
        with counter.get_lock():
            counter.value += int(n)
    return fn(item, tick)


class _PersistentPool:
    """Worker processes forked once and kept for the next calls of :func:`map_local`.

    Forked the first time a call asks for them (the parent's modules, compiled
    kernels and their caches are inherited), they keep their own heaps from piece to
    piece and run to run: the buffers they read frames into are faulted in once, not
    once per pass as with processes forked for each call. A call with another number
    of workers replaces them; they are stopped at exit.
    """

    def __init__(self):
        self.pool = None
        self.workers = 0
        self.pid = None

    def get(self, workers: int) -> cf.ProcessPoolExecutor:
        if self.pool is not None and (self.workers != workers or self.pid != os.getpid()):
            self.close()
        if self.pool is None:
            # a fork context starts all its workers at the first submission: here, now,
            # not later beside threads the caller may have started since
            self.pool = cf.ProcessPoolExecutor(max_workers=workers,
                                               mp_context=mp.get_context("fork"))
            self.pool.submit(int).result()
            self.workers, self.pid = workers, os.getpid()
        return self.pool

    def close(self) -> None:
        if self.pool is not None and self.pid == os.getpid():
            self.pool.shutdown(wait=True, cancel_futures=True)
        self.pool, self.workers, self.pid = None, 0, None


_POOL = _PersistentPool()


def close_pool() -> None:
    """Stop the worker processes of the ``pool`` backend (also done at exit)."""
    _POOL.close()


atexit.register(close_pool)


def pool_running(workers: int) -> bool:
    """Whether the ``pool`` backend's ``workers`` processes, forked from this process,
    run now."""
    return (_POOL.pool is not None and _POOL.workers == workers
            and _POOL.pid == os.getpid())


def start_pool(workers: int) -> None:
    """Start the ``pool`` backend's ``workers`` processes now, if they do not run yet.

    They are forked from this process: call it while no other thread of it runs
    (a fork beside a running thread may copy a lock that thread holds). Does nothing
    where fork is not available.
    """
    if workers > 1 and can_fork():
        _POOL.get(workers)


#: The ``pool`` workers' last function, by token: a call's function (often holding the
#: run's background and maps, a few MB) is written once to a file and loaded once a
#: worker, not pickled into each of its many items.
_POOL_FN: dict = {}


def _blob_dir() -> str | None:
    """Where the ``pool`` backend writes a call's function: memory-backed when it can."""
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None


def pool_usage() -> tuple[float, float]:
    """CPU seconds and summed peak RSS [MB] of the ``pool`` backend's live workers.

    Read from ``/proc`` (Linux); zeros where it is not there. A live process is no
    reaped child, so ``getrusage(RUSAGE_CHILDREN)`` does not count them. (psutil
    reads the same files; two numbers for the bench do not make it a dependency.)
    """
    pool = _POOL.pool
    procs = getattr(pool, "_processes", None) or {}
    cpu = rss = 0.0
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    for pid in list(procs):
        try:
            with open(f"/proc/{pid}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            cpu += (int(fields[11]) + int(fields[12])) / tick     # utime, stime
            with open(f"/proc/{pid}/status") as fh:
                for line in fh:
                    if line.startswith("VmHWM:"):
                        rss += int(line.split()[1]) / 1024.0
        except (OSError, IndexError, ValueError):
            continue
    return cpu, rss


def _pool_call(payload):
    path, token, item = payload
    fn = _POOL_FN.get(token)
    if fn is None:
        with open(path, "rb") as fh:
            fn = pickle.load(fh)
        _POOL_FN.clear()
        _POOL_FN[token] = fn
    done = [0]

    def tick(n: int) -> None:
        done[0] += int(n)
    return fn(item, tick), done[0]


def map_local(fn: Callable, items: Sequence, *, workers: int = 1, backend: str = "thread",
              progress: Callable[[int], None] | None = None) -> list:
    """``[fn(item, tick) for item in items]`` on ``workers`` cores of this machine.

    Parameters
    ----------
    fn : callable
        ``fn(item, tick)``; ``tick(n)`` reports ``n`` units of work done (frames).
        With the ``fork`` backend ``fn`` may be any callable (a closure): the
        children inherit it; its arguments and results are pickled. With ``pool``
        ``fn`` must be picklable (a module-level function, a ``functools.partial`` of
        one, or an instance of a module-level class): it is pickled once a call to a
        file and loaded once a worker, and its progress is reported when its item is
        done.
    items : sequence
        One entry per piece of work (small, picklable).
    workers : int
        Cores to use; 1 (or a single item) runs everything in this process.
    backend : {"thread", "fork", "pool"}
        Threads, processes started by ``fork`` for this call, or the processes
        forked once and kept (:class:`_PersistentPool`; see the module docstring).
        Where fork is not available (not POSIX, or this process is a daemon such as
        a pool worker) the pieces run in this process.
    progress : callable, optional
        Called in this process with the number of units done so far.

    Returns
    -------
    list
        The results in the order of ``items`` (the same whatever ``workers`` and
        ``backend``: the caller's pieces must not depend on who runs them).

    Raises
    ------
    Exception
        The first exception a piece raised (the others are not waited for).
    """
    if backend not in LOCAL_BACKENDS:
        raise ValueError(f"backend must be one of {LOCAL_BACKENDS}, got {backend!r}")
    items = list(items)
    workers = max(1, min(int(workers), len(items)))
    done = [0]
    lock = threading.Lock()

    def tick_here(n: int) -> None:
        with lock:
            done[0] += int(n)
            if progress:
                progress(done[0])

    if workers == 1 or (backend != "thread" and not can_fork()):
        return [fn(item, tick_here) for item in items]
    if backend == "thread":
        with cf.ThreadPoolExecutor(max_workers=workers) as pool:
            return list(pool.map(lambda it: fn(it, tick_here), items))
    if backend == "pool":
        pool = _POOL.get(workers)
        token = f"{os.getpid()}-{next(_FORK_TOKENS)}"
        fd, path = tempfile.mkstemp(prefix="photoimpact-", suffix=".pkl", dir=_blob_dir())
        out = []
        try:
            with os.fdopen(fd, "wb") as fh:
                pickle.dump(fn, fh, protocol=pickle.HIGHEST_PROTOCOL)
            for value, n in pool.map(_pool_call, [(path, token, it) for it in items]):
                out.append(value)
                tick_here(n)
        except cf.process.BrokenProcessPool:
            _POOL.close()            # a worker died: the next call starts new ones
            raise
        finally:
            os.unlink(path)
        return out
    ctx = mp.get_context("fork")
    counter = ctx.Value("q", 0)
    token = next(_FORK_TOKENS)
    _FORK_TABLE[token] = (fn, counter)
    try:
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futures = [pool.submit(_forked_call, token, item) for item in items]
            pending = set(futures)
            while pending:
                _, pending = cf.wait(pending, timeout=PROGRESS_POLL_S,
                                     return_when=cf.FIRST_EXCEPTION)
                if progress:
                    progress(counter.value)
                failed = [f for f in futures if f.done() and f.exception() is not None]
                if failed:
                    for f in pending:
                        f.cancel()
                    raise failed[0].exception()
            return [f.result() for f in futures]
    finally:
        del _FORK_TABLE[token]


# --------------------------------------------------------------------------- BLAS threads

#: Entry points that set and get OpenBLAS's thread count (numpy and scipy wheels bundle
#: OpenBLAS with a symbol prefix and, for 64-bit integers, a suffix).
_OPENBLAS_SYMBOLS = (("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
                     ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
                     ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
                     ("openblas_set_num_threads", "openblas_get_num_threads"))


def _openblas_controls() -> list:
    """(set, get) functions of every OpenBLAS loaded in this process (Linux)."""
    try:
        with open("/proc/self/maps") as fh:
            paths = sorted({ln.split()[-1] for ln in fh if "openblas" in ln.lower()
                            and ln.split()[-1].startswith("/")})
    except OSError:                     # pragma: no cover - not Linux
        return []
    out = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:                 # pragma: no cover
            continue
        for set_name, get_name in _OPENBLAS_SYMBOLS:
            if hasattr(lib, set_name) and hasattr(lib, get_name):
                out.append((getattr(lib, set_name), getattr(lib, get_name)))
                break
    return out


@contextlib.contextmanager
def blas_threads(n: int):
    """Run the block with OpenBLAS limited to ``n`` threads (restored afterwards).

    The pipeline's linear algebra is on tiny matrices (least squares of a few
    hundred rows by a few columns, thousands of times): OpenBLAS's own threads
    cost more than they compute there and keep spinning on the cores the
    workers need (the kinematics stage runs 3.5 times faster on one BLAS thread).
    ``threadpoolctl`` does this for every BLAS; it is not a dependency, so the
    OpenBLAS that numpy and scipy bundle is addressed directly.
    """
    controls = _openblas_controls()
    saved = []
    for set_fn, get_fn in controls:
        try:
            saved.append((set_fn, int(get_fn())))
            set_fn(int(n))
        except (OSError, ValueError):   # pragma: no cover - advisory only
            pass
    try:
        yield
    finally:
        for set_fn, old in saved:
            set_fn(old)
