"""Streaming driver for one trajectory: frames in, ``trajectory.csv`` and ``run.json`` out.

The stages are plain functions (``photoimpact.stages``, ``kinematics``, ``regions``);
this module only decides what runs (:mod:`photoimpact.plan`), streams the frames
in chunks, spreads the work over the cores, times each stage and writes the
reports atomically.

Passes over the stack
---------------------
1. *Background*: the static scene and the illumination field from the opening
   ``background_frames`` frames (:func:`photoimpact.stages.flatten.estimate_background`);
   the pose's coarse search and edge model use it.
2. *Pose*: centre of mass and tilt in every frame, then the impact instant, the
   stop and the low-pass derivatives.
3. *Forces and clusters* (when planned): the same background when those frames
   all precede the impact (else again from the frames before it), the camera's
   noise model from the first of them, then only the frames from impact to rest,
   and on each of them only the pixels of the regions placed from that frame's
   pose. Frames before impact and after rest get the pose only.

Both cores on one stack
-----------------------
The pose pass cuts the stack into ``segments`` consecutive pieces (fewer when a
piece would be shorter than :data:`MIN_SEGMENT_FRAMES`) of equal estimated cost
(:func:`pose_costs`: a frame costs more the more of the intruder is in view, and a
piece after the first pays for its detection and warm-up). Each piece is tracked
by its own tracker, which finds the intruder afresh
:data:`POSE_WARMUP_FRAMES` before the piece starts, so that the tracker's
history is settled when the piece's first frame comes, and tracks it
:data:`POSE_OVERLAP_FRAMES` past its end, where the next piece's poses must agree
with it (else the two pieces are tracked again as one). The force and cluster
pass measures every frame on its own, so its chunks can go anywhere. Both passes
run on ``workers`` cores (:func:`photoimpact.parallel.map_local`, threads by
default: the stages' compiled kernels release the GIL): the pieces depend on
the frames and ``segments`` only, never on ``workers`` or the backend, so a run on one core
writes byte for byte what a run on two writes.

Rows around the intruder
------------------------
Both passes read only the rows they can touch (:meth:`FrameStack.read_rows`, about
half of a 584-row frame for the paper's s = 1.5 triangle): the pose pass those of
the outline at the chunk's predicted poses (:meth:`PoseTracker.rows_needed
<photoimpact.stages.pose.PoseTracker.rows_needed>`; whole frames for a chunk that
starts with a search), and tracks the chunk again from whole frames should its
poses leave them (:meth:`~photoimpact.stages.pose.PoseTracker.within_rows`); the
force and cluster pass those of the chunk's regions (``_RegionMeasure.rows_needed``).
What is read is what would be looked at, so the report is byte for byte that of
whole frames (``tests/test_process.py::test_windows_of_rows_change_nothing``).

``run.json``
------------
The keys SPEC.md requires (``frames``, ``impact_frame``, ``v0_m_s``, ``t_stop_s``,
``z_stop_m``, ``stages``, ``timings_s``, ``scene``, ``version``; ``timings_s`` times the
work as it is done, which is not one stage each: ``read`` the stack's opening,
``background`` the static scene and illumination, which the pose needs whether or not
the ``flatten`` stage runs, then ``pose``, ``kinematics``, ``forces`` and ``clusters``,
the seconds of stages run side by side each counted) and, for the
record: ``frames_path``, ``fps``, ``m_per_px``, ``regions`` (the G2 regions
placed), ``cutoff_hz`` and ``pose_noise_m`` (the derivatives' low-pass, chosen
on z and used for x, z and theta alike: ``cutoff_hz`` is its cutoff where the
deceleration peaks, lower where the deceleration is smaller, see
:func:`photoimpact.kinematics.local_cutoffs`),
``partly_out_frames`` (frames showing the intruder partly out of the frame),
``no_pose_frames`` (the ``[first, stop)`` runs of frames without a pose: the intruder
not found in them, or too little of it in view; their columns are empty),
``force_out_of_range_frames`` (per force section, ``left``, ``right`` and
``tip``: the ``[first, stop)`` runs of frames on which a grain patch of that
section lay above the calibrated G2 range, so that its force is only
extrapolated; present when the forces ran), ``theta_held_frames`` and
``r_held_frames`` (frames whose tilt, or depth, the
tracker held at its prediction instead of measuring it: a circular arc alone in
view, a flat bottom on the bed surface line; the track's ``theta_held`` and
``r_held`` flags; a held tilt's frames are left out of the derivatives of the tilt and
of the horizontal position, whose columns are empty there), ``depth_outlier_frames`` (the ``[first, stop)`` runs of frames
whose tracked depth lay farther from its low-passed series than a pose can be off,
:data:`DEPTH_OUTLIER_PX` or :data:`DEPTH_OUTLIER_SIGMAS` of its standard error: their
``z_m`` is as tracked, and the derivatives are taken without them), ``background`` (how
the static scene was made), ``settings``,
``workers``, ``notes``, ``warnings`` and ``wall_s``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import threading
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import __version__
from .errors import InputError
from .frames import FrameStack, open_frames
from .geometry import IntruderGeometry
from .kinematics import differentiate
from .outputs import AtomicWriter
from .parallel import (LOCAL_BACKENDS, blas_threads, default_workers, map_local, pool_running,
                       start_pool)
from .plan import KINEMATICS_COLUMNS, POSE_COLUMNS, Plan, make_plan
# the force sections, in the order of the G2 kernel's out-of-range bits (1 << j)
from .regions import FORCE_REGIONS
from .scene import Scene
from .stages import flatten as flatten_stage
from .stages import pose as pose_stage

#: Frames read at a time, per worker: 64 frames of 256 x 584 uint16 are 19 MB, flat in
#: stack length. On the bench (three passes, each timed beside the default) 128 frames
#: took 1.07 of 64's time, within the run's 14 % resolution, with the same errors to the
#: printed digit but for x, z and v0's last, and 420 MB of peak RSS against 360: the
#: memory-aware front put 64 on it and 128 off (a 20,000-frame stack on two workers: 443
#: MB with 128, 500-509 MB with 256, 411 MB with 64, in an earlier run).
DEFAULT_CHUNK_FRAMES = 64
#: A tracked depth farther than this from its low-passed series is a misread, not motion
#: [px]: the low-pass of the synthetic world's true depth stays within 0.03 px of it
#: (default and paper-scale studies, 124 impacts), while a flat bottom 1.5-3 px into the
#: bed, whose probes all read the loaded grains under it alike, was read up to 0.77 px
#: deep for ten frames with a stated error of 0.013 px (and the knot fit at the impact
#: leaned on it: vz 3.26 m/s at impact for 3.00). Such depths are left out of the
#: derivatives (:func:`photoimpact.kinematics.differentiate`'s ``outlier_bound``) ...
DEPTH_OUTLIER_PX = 0.1
#: ... as are those farther than this many of their own standard errors.
DEPTH_OUTLIER_SIGMAS = 5.0
#: Frames after the stop that still get the force and cluster stages (rest, for reference).
AFTER_STOP_FRAMES = 0
#: Rows read beyond a chunk's regions as its poses move them (``_RegionMeasure.rows_needed``)
#: [px]: a shifted region's pixel centres fall up to a pixel beyond the shifted box.
REGION_ROWS_SLACK_PX = 3.0
#: Frames the force and cluster pass reads and measures at a time: its kernels took 45 us
#: a frame on 16 frames held in the cache, 66 us on 128 (the paper's 584 x 256 frames),
#: and a call costs ~50 us of set-up.
REGION_READ_FRAMES = 16
#: Opening frames whose per-pixel median is the static scene (at most
#: ``flatten.MAX_BACKGROUND_FRAMES``). The median of n frames has pi / (2 n) of one
#: frame's noise variance (5 % for 32, which the G2 noise floor allows for); on the
#: benchmark's realistic stacks 32 frames give the errors of 201 at a sixth of the
#: cost (``photoimpact bench``).
DEFAULT_BACKGROUND_FRAMES = 32
#: Opening (pre-impact) frames whose differences give the camera's noise model (G2
#: noise floor): 15 differences of ~10^5 bed pixels fix its two parameters to ~1 %.
NOISE_MODEL_FRAMES = 16
#: The noise model uses every this-many-th column of the bed: camera noise is independent
#: from pixel to pixel, and half the pixels fix the model as well (0.05 % in its gain on
#: the benchmark's stacks) at half the cost.
NOISE_MODEL_COLUMN_STEP = 2
#: Pieces the pose pass cuts a stack into (results depend on this, not on the cores; the
#: force and cluster pass uses every core it is given whatever this is).
DEFAULT_SEGMENTS = 2
#: A pose piece shorter than this is not worth its own detection and warm-up.
MIN_SEGMENT_FRAMES = 1024
#: Frames a pose piece is tracked before its first frame (discarded): the tracker's
#: prediction history (``pose.PREDICTION_HISTORY_FRAMES``) and batch length settle.
POSE_WARMUP_FRAMES = 32
#: Frames a pose piece is tracked past its end, to check the seam with the next piece.
POSE_OVERLAP_FRAMES = 16
#: The pose pass's pieces are cut at equal estimated cost (:func:`pose_costs`): a
#: frame with the whole intruder in view costs ``1 + POSE_COST_PER_VISIBLE`` frames
#: without it (~100 against ~50 us on the benchmark's 584 x 256 frames: the probes'
#: work against the per-frame bookkeeping, ``benchmarks/bench_pose.py``) ...
POSE_COST_PER_VISIBLE = 1.0
#: ... and a piece's fresh detection about this many frames (the coarse search and
#: its refinement, ~1-2 ms).
POSE_DETECT_COST_FRAMES = 16
#: The part of the intruder in view is estimated on this many evenly spaced frames ...
POSE_COST_SAMPLES = 32
#: ... on every this-many-th row and column [px] ...
POSE_COST_GRID_PX = 8
#: ... as the pixels that differ from the static scene by more than this fraction of
#: its median level in the intruder's sense.
POSE_COST_LEVEL_FRACTION = 0.3
#: Two trackers agree at a seam when their poses differ by at most the pose targets of
#: the process issue (0.1 px, 0.05 deg) on every frame of the overlap.
SEAM_MAX_DIFF_PX = 0.1
SEAM_MAX_DIFF_RAD = math.radians(0.05)
#: Frames the driver tracks once before it starts forked workers, so that they inherit
#: the compiled kernels instead of each loading them (~0.2 s per kernel and process).
WARM_UP_FRAMES = 8
#: The force and cluster pass gives each worker about this many pieces (at most a chunk
#: each, at least ``MIN_TASK_FRAMES`` frames), so that none waits long for the last.
TASKS_PER_WORKER = 8
MIN_TASK_FRAMES = 128
#: The last pieces shrink (:func:`region_pieces`), to no fewer than this many frames (a
#: piece's own cost, ~0.1 ms, against ~3 ms of measuring), so that the workers finish
#: within a few ms of each other instead of up to a whole piece (~15 ms) apart.
MIN_TAIL_FRAMES = 32
#: OpenBLAS threads during a run: the stages' matrices are tiny, and BLAS threads would
#: spin on the cores the workers use (:func:`photoimpact.parallel.blas_threads`).
BLAS_THREADS = 1
#: Precisions of the G2 sums: the flattened window as it is (float32) or in float64.
G2_PRECISIONS = ("float32", "float64")


@dataclass(frozen=True)
class ProcessSettings:
    """Settings of one ``process`` run that trade speed for accuracy.

    Attributes
    ----------
    chunk_frames : int
        Frames read and processed at a time.
    cutoff_hz : float or None
        Low-pass cutoff of the derivatives [Hz]; None for the default from the
        frame rate and the measured noise (:func:`photoimpact.kinematics.default_cutoff_hz`).
    pose : dict
        Extra parameters of the pose tracker (:class:`photoimpact.stages.pose.PoseTracker`).
    region_margin_px : float or None
        Gap between the outline and the regions [px]; None for the defaults of the
        intruder's appearance (:func:`photoimpact.regions.default_force_margin_px` for
        the force band, :func:`photoimpact.regions.default_margin_px` for the cluster
        zones).
    region_scale : float
        Width of the side bands and radius of the tip disk, as a multiple of the
        regions' default (one grain diameter); the cluster zones keep their
        definition.
    background_frames : int
        Opening frames in the per-pixel median of the static scene.
    noise_frames : int
        Opening (pre-impact) frames that give the camera's noise model.
    region_stride : int
        Forces and cluster sizes on every ``region_stride``-th frame from impact
        only; forces are interpolated linearly in between, cluster sizes left
        empty (1: every frame).
    g2_precision : {"float32", "float64"}
        Precision of the flattened windows the G2 sums are taken on: float32 in
        one compiled pass per chunk, or float64 frame by frame (slower; shows what
        float32 costs).
    segments : int
        Pieces the pose pass cuts the stack into (module docstring).
    workers : int or None
        Cores for one stack; None for all usable cores (at most ``segments`` for
        the pose pass). Results do not depend on it.
    backend : {"thread", "fork", "pool"}
        How the workers run (:func:`photoimpact.parallel.map_local`): threads (the
        default: the compiled kernels release the GIL, and a thread costs nothing to
        start), processes forked for each pass (slower: their buffers are faulted in
        again each time), or processes forked once and kept from pass to pass and
        run to run (``pool``: no GIL to share, 0.84-0.90 of the threads' time on the
        bench from a process's second run on, at the price of the workers' memory, ~480
        MB of proportional set size for the three processes against ~375 for one; a
        process's first run goes on threads, which load the kernels, and the workers are
        forked at the start of its second, sharing them, so a process that runs one stack
        forks nothing; ``photoimpact bench`` measures all three).
    progress : bool or None
        Progress bar; None shows it only on a terminal.
    """

    chunk_frames: int = DEFAULT_CHUNK_FRAMES
    cutoff_hz: float | None = None
    pose: dict = field(default_factory=dict)
    region_margin_px: float | None = None
    region_scale: float = 1.0
    background_frames: int = DEFAULT_BACKGROUND_FRAMES
    noise_frames: int = NOISE_MODEL_FRAMES
    region_stride: int = 1
    g2_precision: str = "float32"
    segments: int = DEFAULT_SEGMENTS
    workers: int | None = None
    backend: str = "thread"
    progress: bool | None = None

    def __post_init__(self):
        for name in ("chunk_frames", "background_frames", "noise_frames", "region_stride",
                     "segments"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.noise_frames < 2:
            raise ValueError(f"noise_frames must be >= 2, got {self.noise_frames}")
        if self.g2_precision not in G2_PRECISIONS:
            raise ValueError(f"g2_precision must be one of {G2_PRECISIONS}")
        if self.backend not in LOCAL_BACKENDS:
            raise ValueError(f"backend must be one of {LOCAL_BACKENDS}")
        if not self.region_scale > 0 or not (self.region_margin_px is None
                                             or self.region_margin_px >= 0):
            raise ValueError("region_scale must be > 0 and region_margin_px >= 0")

    def n_workers(self) -> int:
        """Cores for one stack."""
        return max(1, default_workers() if self.workers is None else int(self.workers))

    def describe(self) -> dict:
        """The settings as plain values (run.json)."""
        return {k: getattr(self, k) for k in ("chunk_frames", "cutoff_hz", "pose",
                                              "region_margin_px", "region_scale",
                                              "background_frames", "noise_frames",
                                              "region_stride", "g2_precision", "segments")}


class _Bar:
    """Progress bar fed with running totals (from :func:`map_local`)."""

    def __init__(self, total: int, desc: str, enabled: bool | None):
        from tqdm import tqdm
        # no monitor thread (tqdm starts one even for a disabled bar, and it would run
        # beside the fork of the kept processes at the start of a process's second run)
        tqdm.monitor_interval = 0
        if enabled is None:
            enabled = sys.stderr.isatty()
        self.bar = tqdm(total=total, desc=desc, unit="frame", disable=not enabled, leave=False)
        self.shown = 0

    def __call__(self, done: int) -> None:
        if done > self.shown:
            self.bar.update(done - self.shown)
            self.shown = done

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.bar.close()


def check_scene_fits(scene: Scene, stack: FrameStack) -> None:
    """Reject a scene that cannot describe this stack (one-line InputError)."""
    h, w = stack.shape
    width_px = scene.intruder.width_m / scene.camera.m_per_px
    if width_px >= w:
        raise InputError(f"{scene.source}: intruder.width_m: the intruder is {width_px:.0f} px "
                         f"wide at camera.m_per_px = {scene.camera.m_per_px:g}, wider than the "
                         f"{w} px frames of {stack.path}")
    if not 0 <= scene.bed.surface_row < h - 1:
        raise InputError(f"{scene.source}: bed.surface_row: {scene.bed.surface_row:g} is outside "
                         f"the {h} rows of {stack.path}")


class _Timer:
    """Accumulates wall time per stage."""

    def __init__(self):
        self.seconds: dict[str, float] = {}

    def add(self, name: str, t0: float) -> float:
        now = time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + (now - t0)
        return now

    def share(self, wall_s: float, busy: dict[str, float]) -> None:
        """Split the wall time of a parallel pass among its stages by their busy time."""
        total = sum(busy.values())
        for name, b in busy.items():
            part = wall_s * b / total if total > 0 else wall_s / len(busy)
            self.seconds[name] = self.seconds.get(name, 0.0) + part


def frame_ranges(flags: np.ndarray) -> list[list[int]]:
    """Runs of set flags as ``[first, stop)`` frame pairs (compact for ``run.json``).

    Parameters
    ----------
    flags : ndarray of bool
        One flag per frame.

    Returns
    -------
    list of [int, int]
        ``[first, stop)`` of each run of consecutive set flags, in order.
    """
    f = np.concatenate([[False], np.asarray(flags, bool), [False]])
    edges = np.flatnonzero(f[1:] != f[:-1])
    return [[int(a), int(b)] for a, b in zip(edges[::2], edges[1::2])]


def _interp_at(frames_f: float, values: np.ndarray) -> float:
    """Linear interpolation of a per-frame series at a fractional frame index."""
    idx = np.arange(len(values), dtype=float)
    ok = np.isfinite(values)
    return float(np.interp(frames_f, idx[ok], values[ok]))


def _evenly_spaced(start: int, stop: int, k: int) -> np.ndarray:
    """At most ``k`` frame indices evenly spaced over ``[start, stop)``."""
    n = stop - start
    return start + np.unique(np.linspace(0, n - 1, min(n, k)).round().astype(np.int64))


def pose_segments(n_frames: int, segments: int = DEFAULT_SEGMENTS,
                  costs: np.ndarray | None = None) -> list[tuple[int, int]]:
    """The consecutive pieces ``[a, b)`` the pose pass cuts a stack of ``n_frames`` into.

    ``segments`` pieces, fewer when a piece would be shorter than
    :data:`MIN_SEGMENT_FRAMES`. Without ``costs`` they have equal lengths (a function of
    the stack length only); with ``costs`` (n_frames,), each frame's estimated tracking
    cost (:func:`pose_costs`), the cuts make the pieces' costs equal, each piece
    counted with its warm-up and overlap frames and, after the first, a detection
    (:data:`POSE_DETECT_COST_FRAMES`), so that the cores finish together.
    """
    k = max(1, min(int(segments), n_frames // MIN_SEGMENT_FRAMES))
    if costs is None or k == 1:
        bounds = np.linspace(0, n_frames, k + 1).round().astype(int)
    else:
        bounds = _balanced_bounds(np.asarray(costs, np.float64), k)
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def _balanced_bounds(costs: np.ndarray, k: int) -> np.ndarray:
    """Bounds of ``k`` pieces whose costs (:func:`pose_segments`) are as equal as the
    pieces' least length allows: the smallest largest piece cost, found by bisection
    over greedy cuts (each piece takes frames while it stays within the bound)."""
    n = len(costs)
    cum = np.concatenate([[0.0], np.cumsum(costs)])
    mean = cum[-1] / n if n else 1.0
    detect = POSE_DETECT_COST_FRAMES * mean

    def cost(a, b):
        w, e = max(0, a - POSE_WARMUP_FRAMES), min(n, b + POSE_OVERLAP_FRAMES)
        return cum[e] - cum[w] + (detect if a > 0 else 0.0)

    def cuts(limit):
        bounds = [0]
        for j in range(k - 1):
            a = bounds[-1]
            lo = a + MIN_SEGMENT_FRAMES
            hi = n - (k - 1 - j) * MIN_SEGMENT_FRAMES
            if lo > hi:
                break
            # the last end b in [lo, hi] with cost(a, b) <= limit (cost grows with b)
            b = lo
            step = 1 << max(0, (hi - lo).bit_length())
            while step:
                if b + step <= hi and cost(a, b + step) <= limit:
                    b += step
                step >>= 1
            bounds.append(b)
        bounds.append(n)
        return bounds

    lo, hi = 0.0, cost(0, n) + detect
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        b = cuts(mid)
        if cost(b[-2], n) <= mid:
            hi = mid
        else:
            lo = mid
    return np.array(cuts(hi))


def pose_costs(stack: FrameStack, background, appearance: str, area_px: float) -> np.ndarray | None:
    """Estimated cost of tracking each frame, in units of a frame without the intruder.

    The tracker's work per frame grows with the part of the outline in view (its
    probes), so the cost is ``1 + POSE_COST_PER_VISIBLE * v``, ``v`` the fraction of
    the intruder's area in view: the pixels of ``POSE_COST_SAMPLES`` evenly spaced
    frames, on a grid of every ``POSE_COST_GRID_PX``-th row and column, that differ
    from the static scene by more than ``POSE_COST_LEVEL_FRACTION`` of its median
    level in the intruder's sense (darker for a dark intruder), interpolated between
    the sampled frames. A function of the frames only (None without a static scene).
    """
    static = getattr(background, "static", None)
    n = len(stack)
    if static is None or n == 0 or not area_px > 0:
        return None
    g = POSE_COST_GRID_PX
    ref = np.asarray(static, np.float32)[::g, ::g]
    black = float(getattr(background, "black_level", 0.0))
    level = float(np.nanmedian(ref)) - black
    if not (np.isfinite(level) and level > 0):
        return None
    sign = 1.0 if appearance == "dark" else -1.0
    idx = _evenly_spaced(0, n, POSE_COST_SAMPLES)
    vis = np.empty(len(idx))
    for q, i in enumerate(idx):
        frame = np.asarray(stack[int(i)])[::g, ::g].astype(np.float32)
        differ = sign * (ref - frame) > POSE_COST_LEVEL_FRACTION * level
        vis[q] = min(1.0, float(np.count_nonzero(differ)) * g * g / area_px)
    v = np.interp(np.arange(n), idx, vis)
    return 1.0 + POSE_COST_PER_VISIBLE * v


class _RowBuffers:
    """Buffers for :meth:`FrameStack.read_rows`, kept from piece to piece and run to run.

    A fresh buffer would have its pages faulted in (and zeroed) by the kernel again,
    which costs about what mapping the frames does; the thread pools of the passes
    are made anew for each pass, so the buffers are pooled, not kept per thread.
    """

    def __init__(self, keep: int):
        self.keep = keep
        self.free: list[np.ndarray] = []
        self.lock = threading.Lock()

    def clear(self) -> None:
        """Let the kept buffers go (before forking workers that read for this process)."""
        with self.lock:
            self.free.clear()

    @contextlib.contextmanager
    def get(self, stack: FrameStack, n: int):
        """A buffer of at least ``n`` of the stack's frames, for the ``with`` block."""
        with self.lock:
            fits = [i for i, b in enumerate(self.free) if len(b) >= n
                    and b.shape[1:] == stack.shape and b.dtype == stack.dtype]
            buf = self.free.pop(min(fits, key=lambda i: len(self.free[i]))) if fits else None
        if buf is None:
            buf = np.empty((n,) + stack.shape, stack.dtype)
        try:
            yield buf
        finally:
            with self.lock:
                self.free.append(buf)
                del self.free[:-self.keep]


#: Row buffers of the passes, kept for as many workers as there are usable cores plus
#: one (a chunk's buffer is ~19 MB for 64 of the paper's frames, resident as its rows
#: are touched).
ROW_BUFFERS = _RowBuffers(keep=default_workers() + 1)


class _Reader:
    """The stack for one piece of work: the shared memory map, or a reader of its own.

    Memory-mapped stacks are shared (read-only views); other readers keep a file
    position, so a worker opens its own.
    """

    def __init__(self, stack: FrameStack, parallel: bool):
        self.own = parallel and stack.backend != "memmap"
        self.stack = open_frames(stack.path) if self.own else stack

    def __enter__(self) -> FrameStack:
        return self.stack

    def __exit__(self, *exc):
        if self.own:
            self.stack.close()


def process_stack(frames_path: str | os.PathLike, scene: Scene, out_dir: str | os.PathLike, *,
                  only: set[str] | None = None, settings: ProcessSettings = ProcessSettings(),
                  log=None) -> dict:
    """Process one recording and write ``trajectory.csv`` and ``run.json`` into ``out_dir``.

    Parameters
    ----------
    frames_path : path
        Multi-page TIFF, folder of frames, or Photron ``.cihx``/``.cih``.
    scene : Scene
        Scene with any calibration applied (:func:`photoimpact.scene.load_calibration`).
    out_dir : path
        Output folder (created if needed). Nothing is left in it on failure.
    only : set of str, optional
        Stages requested (``process --only``); None for all.
    settings : ProcessSettings
    log : callable, optional
        Receives human-readable lines (the terminal summary); default: silent.

    Returns
    -------
    dict
        The content of ``run.json``.

    Raises
    ------
    InputError
        Bad stack, scene that does not fit it, intruder never found, never reaching
        the bed, or an output folder that cannot be written.
    """
    say = log or (lambda *_: None)
    out_dir = Path(out_dir)
    timer = _Timer()
    t_start = t0 = time.perf_counter()
    stack = open_frames(frames_path)
    try:
        check_scene_fits(scene, stack)
        plan = make_plan(scene, only)
        geom = IntruderGeometry(scene.intruder)
        t0 = timer.add("read", t0)
        with blas_threads(BLAS_THREADS):
            table, run = _run(stack, scene, geom, plan, settings, timer, say)
    finally:
        stack.close()
    run["timings_s"] = {k: round(v, 6) for k, v in timer.seconds.items()}
    run["wall_s"] = round(time.perf_counter() - t_start, 6)   # before the reports are written
    _write_outputs(out_dir, table, run)
    return run


#: Runs this process has finished (:func:`_run`), in a list to be changed in place.
_RUNS_DONE = [0]


def _run(stack: FrameStack, scene: Scene, geom: IntruderGeometry, plan: Plan,
         settings: ProcessSettings, timer: _Timer, say) -> tuple[dict, dict]:
    warn: list[str] = []
    workers = settings.n_workers()
    # Side work in a thread, beside the main thread's and the workers' compiled or
    # GIL-free work (not beside forked workers: a fork beside a running thread could
    # inherit a held lock): the camera's noise model during the background (it needs
    # only the frames) and its floor map during the pose pass, the kinematics and the
    # text of their trajectory.csv columns during the force and cluster pass.
    regions = plan.runs("forces") or plan.runs("clusters")
    if workers > 1 and settings.backend == "pool" and not pool_running(workers):
        # the first run of a process goes on threads, which load the compiled kernels
        # into this process once; the workers are forked at the start of the next run,
        # before its side thread starts (a fork beside a running thread could copy a lock
        # it holds), with the kernels (never written to again, so shared with this
        # process instead of loaded and held by each worker): a process that runs one
        # stack forks nothing
        if _RUNS_DONE[0]:
            # the workers read the frames from now on: the first run's buffers, kept
            # here, would only be copied into them (after four runs, 515-524 MB of
            # proportional set size in all with them, 479-483 MB without)
            ROW_BUFFERS.clear()
            start_pool(workers)
        else:
            settings = replace(settings, backend="thread")
    side = ThreadPoolExecutor(max_workers=1) if (workers > 1 and
                                                 settings.backend != "fork") else None
    try:
        return _passes(stack, scene, geom, plan, settings, timer, side, regions, warn)
    finally:
        if side is not None:
            side.shutdown(wait=True)
        _RUNS_DONE[0] += 1


def _passes(stack: FrameStack, scene: Scene, geom: IntruderGeometry, plan: Plan,
            settings: ProcessSettings, timer: _Timer, side, regions: bool,
            warn: list) -> tuple[dict, dict]:
    cam, bed = scene.camera, scene.bed
    m_per_px, fps = cam.m_per_px, cam.fps
    n = len(stack)
    workers = settings.n_workers()
    n_open, n_noise = min(n, settings.background_frames), min(n, settings.noise_frames)
    noise_ahead = ahead = None
    if side is not None and regions:
        noise_ahead = side.submit(_noise_model, stack, scene, n_noise, quiet=True)

    # -- pass 1: a first background from the opening frames (the pose's coarse search) ----
    t0 = time.perf_counter()
    background = _background(stack, scene, np.arange(n_open), warn)
    t0 = timer.add("background", t0)
    if noise_ahead is not None:
        ahead = side.submit(lambda: _noise_floor(stack, scene, background, n_open, n_noise,
                                                 quiet=True, noise=noise_ahead.result()))

    # -- pass 2: pose ----------------------------------------------------------------
    track = _pose_pass(stack, scene, geom, background, settings, workers)
    t0 = timer.add("pose", t0)
    if not np.any(track.visible):
        raise InputError(f"{stack.path}: the intruder ({scene.intruder.label()}) was not found "
                         "in any frame")
    impact = pose_stage.fit_impact(track, geom, m_per_px, bed.surface_row, fps,
                                   gravity_m_s2=bed.gravity_m_s2, source=str(stack.path))
    impact_frame, t_s = impact.frame, impact.t_s
    # v0 from the free-fall fit before contact: the first frames after it are where a
    # flat bottom lies on the surface line and the low-passed vz leans on them
    v0_m_s = impact.v0_px_per_frame * m_per_px * fps
    stop_frame, t_stop_s = pose_stage.find_stop(track, impact_frame, fps)
    t0 = timer.add("pose", t0)

    # -- kinematics, and pass 3: forces and clusters ---------------------------------
    def kinematics():
        ta = time.perf_counter()
        u_imp = _interp_at(impact_frame, track.u_px)
        r_imp = _interp_at(impact_frame, track.r_px)
        x_m = (track.u_px - u_imp) * m_per_px
        z_m = (track.r_px - r_imp) * m_per_px
        breaks = [impact_frame] + ([stop_frame] if stop_frame is not None and
                                   np.isfinite(stop_frame) else [])
        # one low-pass for the whole pose, chosen on the depth (the series whose second
        # derivative the force law reads): vx, vz, az and omega resolve the same times
        # (each frame's cutoff, lowered where the deceleration is below its peak), and
        # run.json's cutoff_hz (the cutoff at the peak) describes every derivative column
        bound_m = m_per_px * np.maximum(DEPTH_OUTLIER_PX,
                                        DEPTH_OUTLIER_SIGMAS * np.nan_to_num(track.sigma_r_px))
        # before the impact the intruder falls freely: its acceleration there is known
        # (g down, none across, no torque), and the knot at the impact takes it
        _, vz, az, info = differentiate(t_s, z_m, fps, settings.cutoff_hz, breaks=breaks,
                                        local_cutoff=True, return_info=True,
                                        outlier_bound=bound_m,
                                        first_break_accel=bed.gravity_m_s2)
        # a tilt held instead of measured (a circular arc alone in view, before the tail
        # enters the frame) is no motion, nor is the horizontal position that follows it
        # (the centre of mass lies off the arc's centre): those frames are left out of the
        # tilt's and the position's derivatives, whose columns stay empty there, instead
        # of turning the step to the first measured tilt into a spin (a circle's
        # first frames read up to 45 rad/s and 0.77 m/s for none)
        held = _unmeasured_tilt(track, fps, info.get("cutoff_hz"))
        info["tilt_left_out"] = held
        _, vx, _ = differentiate(t_s, np.where(held, np.nan, x_m), fps, info["local_cutoff_hz"],
                                 breaks=breaks, first_break_accel=0.0)
        _, omega, _ = differentiate(t_s, np.where(held, np.nan, track.theta_rad), fps,
                                    info["local_cutoff_hz"], breaks=breaks,
                                    first_break_accel=0.0)
        z_stop = (_interp_at(stop_frame, z_m) if stop_frame is not None
                  and np.isfinite(stop_frame) else float("nan"))
        cols = {"frame": np.arange(n), "t_s": t_s, "x_m": x_m, "z_m": z_m,
                "theta_rad": track.theta_rad, "vx_m_s": vx, "vz_m_s": vz, "az_m_s2": az,
                "omega_rad_s": omega}
        kin_s = time.perf_counter() - ta
        if on_side:
            # their text too, joined, while the workers measure forces (less to write
            # at the end)
            return cols, info, z_stop, kin_s, join_columns({c: cols[c] for c in lead})
        return cols, info, z_stop, kin_s, None

    # trajectory.csv: the pose and kinematics columns, then the force and cluster ones
    columns = plan.columns()
    kin_names = set(POSE_COLUMNS) | set(KINEMATICS_COLUMNS)
    lead = [c for c in columns if c in kin_names]
    on_side = side is not None and regions and columns[:len(lead)] == lead
    kin = side.submit(kinematics) if on_side else None
    if kin is None:
        kin_result = kinematics()
    if regions:
        first = max(0, int(math.ceil(impact_frame)))
        last = n if stop_frame is None or not np.isfinite(stop_frame) else \
            min(n, int(stop_frame) + 1 + AFTER_STOP_FRAMES)
        cols, extra_warn, out_of_range, region_text = _region_pass(
            stack, track, scene, geom, plan, background, impact_frame, first, last, settings,
            timer, workers, ahead, text_columns=columns[len(lead):] if on_side else None)
        warn += extra_warn
    if kin is not None:
        kin_result = kin.result()
    table, kin_info, z_stop, kin_s, kin_text = kin_result
    timer.seconds["kinematics"] = timer.seconds.get("kinematics", 0.0) + kin_s
    if regions:
        table.update(cols)

    # -- report ---------------------------------------------------------------------
    plan.mark_ran()
    if kin_text is not None and region_text is not None:
        df = {"pose": kin_text, "regions": region_text}     # (their names in the header)
    else:
        df = {c: np.asarray(table[c]) for c in columns}
    n_outliers = int(np.count_nonzero(kin_info["outliers"]))
    if n_outliers:
        warn.append(f"{n_outliers} frames' tracked depth lay farther than {DEPTH_OUTLIER_PX:g} px "
                    f"(or {DEPTH_OUTLIER_SIGMAS:g} of its standard errors) from the low-passed "
                    "depth and was left out of the derivatives (run.json: depth_outlier_frames)")
    partly_out = int(np.count_nonzero(track.partly_out))
    if partly_out:
        warn.append(f"{partly_out} frames show the intruder partly out of the frame "
                    "(pose from the visible outline)")
    no_pose = ~track.visible
    if no_pose.any():
        warn.append(f"{int(np.count_nonzero(no_pose))} frames without a pose (the intruder not "
                    "found, or too little of it in view): their pose and derivative columns "
                    "are empty (run.json: no_pose_frames)")
    n_theta_held = int(np.count_nonzero(track.theta_held & track.visible))
    if n_theta_held:
        n_out = int(np.count_nonzero(kin_info["tilt_left_out"]))
        warn.append(f"{n_theta_held} frames' tilt held, not measured (the outline in view does "
                    f"not fix it): vx_m_s and omega_rad_s are empty on {n_out} frames, those "
                    "and the measured stretches between them shorter than the low-pass's "
                    "period (run.json: theta_held_frames)")
    run = {
        "frames": int(n),
        "impact_frame": float(impact_frame),
        "v0_m_s": float(v0_m_s),
        "t_stop_s": None if not np.isfinite(t_stop_s) else float(t_stop_s),
        "z_stop_m": None if not np.isfinite(z_stop) else float(z_stop),
        "stages": dict(plan.stages),
        "timings_s": {},
        "scene": scene.to_dict(),
        "version": __version__,
        "frames_path": str(stack.path),
        "fps": fps,
        "m_per_px": m_per_px,
        "regions": plan.regions,
        "cutoff_hz": kin_info.get("cutoff_hz"),
        "pose_noise_m": kin_info.get("noise"),
        "partly_out_frames": partly_out,
        "no_pose_frames": frame_ranges(no_pose),
        "theta_held_frames": n_theta_held,
        "r_held_frames": int(np.count_nonzero(track.r_held & track.visible)),
        "depth_outlier_frames": frame_ranges(kin_info["outliers"]),
        "background": background.method,
        "settings": settings.describe(),
        **({"force_out_of_range_frames": {
            name: frame_ranges(out_of_range & (1 << j) != 0)
            for j, name in enumerate(FORCE_REGIONS) if name in plan.regions}}
           if regions and plan.runs("forces") else {}),
        "workers": workers,
        "notes": plan.notes,
        "warnings": warn,
    }
    return df, run


def _unmeasured_tilt(track, fps: float, cutoff_hz) -> np.ndarray:
    """Frames whose tilt is left out of the tilt's and horizontal position's derivatives.

    The frames whose tilt the tracker held, and the measured stretches between held
    frames (or gaps without a pose) shorter than one period of the low-pass: where a
    tilt is held on and off (a circle's tail entering the frame) the frames between
    are at the edge of measurable, and a stretch shorter than the filter's period has
    no derivative of its own (a 3-frame stretch of a paper-scale circle read 18.7 rad/s
    for none).
    """
    held = track.theta_held & track.visible
    if not held.any():
        return held
    period = fps / cutoff_hz if cutoff_hz and np.isfinite(cutoff_hz) and cutoff_hz > 0 else 0.0
    out = held.copy()
    n = len(held)
    # each stretch of measured frames ends at a held frame, a gap or the stack's ends;
    # the last one (reaching the end of the stack) is the motion itself and stays
    for a, b in frame_ranges(~held & track.visible):
        next_to_hold = (a > 0 and held[a - 1]) or (b < n and held[b])
        if b < n and next_to_hold and b - a < period:
            out[a:b] = True
    return out


def _background(stack: FrameStack, scene: Scene, frames_idx: np.ndarray, warn: list):
    """Background from the frames ``frames_idx`` (InputError on frames it cannot use)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            bg = flatten_stage.estimate_background(
                stack[frames_idx], surface_row=scene.bed.surface_row,
                grain_px=scene.bed.grain_diameter_m / scene.camera.m_per_px,
                appearance=scene.intruder.appearance, all_frames=stack)
        except ValueError as exc:
            raise InputError(f"{stack.path}: cannot estimate the background ({exc})") from None
    for w in caught:
        warn.append(f"background: {w.message}")
    return bg


#: Stacks the ``pool`` backend's worker processes keep open, by file identity (a
#: TIFF's series is parsed once a run, not once a piece: ~9 ms a stack); only the
#: last, so that a worker holds no stack a caller has since deleted for long.
_WORKER_STACKS: dict = {}
_WORKER_STACKS_KEPT = 1


def _worker_stack(path: str) -> FrameStack:
    """The stack at ``path``, opened once in this process (``pool`` workers)."""
    st = os.stat(path)
    key = (path, st.st_ino, st.st_size, st.st_mtime_ns)
    stack = _WORKER_STACKS.get(key)
    if stack is None:
        stack = open_frames(path)
        _WORKER_STACKS[key] = stack
        for old in list(_WORKER_STACKS)[:-_WORKER_STACKS_KEPT]:
            _WORKER_STACKS.pop(old).close()
    return stack


class _Piece:
    """A pass's work on one piece of the stack, callable as ``piece(item, tick)``.

    Picklable for the ``pool`` backend's processes: the open stack is left behind
    and reopened there by its path (:func:`_worker_stack`), everything else goes as
    it is.
    """

    def __getstate__(self):
        state = dict(self.__dict__)
        state["stack"] = None
        return state

    @contextlib.contextmanager
    def _frames(self):
        if self.stack is None:
            yield _worker_stack(self.path)
        else:
            with _Reader(self.stack, self.parallel) as st:
                yield st


class _PosePiece(_Piece):
    """The pose of one segment ``(a, b)`` (:func:`_pose_pass`), tracked from its span."""

    def __init__(self, stack, path, n, geom, m_per_px, appearance, background, params,
                 chunk_frames, parallel):
        self.stack, self.path, self.n = stack, path, n
        self.geom, self.m_per_px, self.appearance = geom, m_per_px, appearance
        self.background, self.params = background, params
        self.chunk_frames, self.parallel = chunk_frames, parallel

    def span(self, seg) -> tuple[int, int]:
        a, b = seg
        return max(0, a - POSE_WARMUP_FRAMES), min(self.n, b + POSE_OVERLAP_FRAMES)

    def __call__(self, seg, tick) -> "pose_stage.PoseTrack":
        a, b = seg
        w, e = self.span(seg)
        chunk = self.chunk_frames
        tracker = pose_stage.PoseTracker(self.geom, self.m_per_px, self.appearance,
                                         self.background, **self.params)
        parts = []
        with self._frames() as st:
            for s in range(w, e, chunk):
                k = min(chunk, e - s)
                rows = tracker.rows_needed(s, s + k, st.shape)
                part = None
                if rows is not None:
                    # only the rows around the predicted outline (FrameStack.read_rows);
                    # a chunk that strays from them is tracked again from whole frames
                    before = tracker.state()
                    with ROW_BUFFERS.get(st, chunk) as buf:
                        part = tracker.update(st.read_rows(s, s + k, rows, buf), s)
                    if not tracker.within_rows(part, rows, st.shape):
                        tracker.restore(before)
                        part = None
                if part is None:
                    for _, arr in st.chunks(k, start=s, stop=s + k):
                        part = tracker.update(arr, s)
                parts.append(part)
                tick(max(0, min(b, s + k) - max(a, s)))
        return pose_stage.PoseTrack.concatenate(parts)


class _RegionPiece(_Piece):
    """Forces and cluster sizes of the frames ``[a, b)`` (:func:`_region_pass`)."""

    def __init__(self, stack, path, meas, pose, text_idx, parallel):
        self.stack, self.path, self.meas, self.pose = stack, path, meas, pose
        self.text_idx, self.parallel = text_idx, parallel

    def __call__(self, rng, tick):
        a, b = rng
        meas, pose = self.meas, self.pose
        with self._frames() as st:
            rows = meas.rows_needed(pose[a:b], st.shape)
            if rows is not None:
                # the rows of the chunk's regions alone (FrameStack.read_rows), a few
                # frames at a time so that they are still in the cache when measured
                parts = []
                with ROW_BUFFERS.get(st, REGION_READ_FRAMES) as buf:
                    for j in range(a, b, REGION_READ_FRAMES):
                        k = min(j + REGION_READ_FRAMES, b)
                        parts.append(meas.chunk(st.read_rows(j, k, rows, buf), pose[j:k]))
                res = (np.concatenate([p[0] for p in parts], axis=1),
                       np.concatenate([p[1] for p in parts]),
                       {key: sum(p[2][key] for p in parts) for key in parts[0][2]})
            else:
                for _, frames in st.chunks(b - a, start=a, stop=b):   # one chunk, released
                    res = meas.chunk(frames, pose[a:b])
        if self.text_idx is not None:  # its text too, beside the other worker's pass
            res = res + (join_columns({j: res[0][j] for j in self.text_idx}),)
        tick(b - a)
        return res


def _pose_pass(stack: FrameStack, scene: Scene, geom: IntruderGeometry, background,
               settings: ProcessSettings, workers: int) -> "pose_stage.PoseTrack":
    """Pose of every frame, the stack cut into :func:`pose_segments` run on the cores.

    Each piece is tracked from :data:`POSE_WARMUP_FRAMES` before its start to
    :data:`POSE_OVERLAP_FRAMES` past its end. Where two neighbours disagree on the
    overlap (:func:`_seam_agrees`: one of them lost the intruder or locked onto a
    wrong pose) they are joined into one piece and tracked again, so a bad fresh
    start costs time, never accuracy; the outcome is a function of the frames,
    ``segments`` and ``chunk_frames`` only, not of the workers (the tracker's batches
    end where a chunk ends, and its Gauss-Newton stops within ``SETTLED_STEP_PX``, so
    another chunk size moves the poses by a few thousandths of a pixel).
    """
    n = len(stack)
    params = {"fps": scene.camera.fps, "surface_row": scene.bed.surface_row, **settings.pose}

    piece = _PosePiece(stack, str(stack.path), n, geom, scene.camera.m_per_px,
                       scene.intruder.appearance, background, params, settings.chunk_frames,
                       workers > 1)
    span = piece.span

    costs = None
    if settings.segments > 1 and n >= 2 * MIN_SEGMENT_FRAMES:
        costs = pose_costs(stack, background, scene.intruder.appearance,
                           geom.area_m2 / scene.camera.m_per_px ** 2)
    segs = pose_segments(n, settings.segments, costs)
    if workers > 1 and len(segs) > 1 and settings.backend == "fork":
        # load the tracker's compiled kernels here, once, rather than in every worker
        w0 = span(segs[-1])[0]
        pose_stage.PoseTracker(geom, scene.camera.m_per_px, scene.intruder.appearance,
                               background, **params).update(stack[w0:w0 + WARM_UP_FRAMES], w0)
    tracks: dict = {}
    with _Bar(n, "pose", settings.progress) as bar:
        while True:
            todo = [sg for sg in segs if sg not in tracks]
            base = bar.shown
            got = map_local(piece, todo, workers=min(workers, len(todo)),
                            backend=settings.backend, progress=lambda d: bar(base + d))
            tracks.update(zip(todo, got))
            joined = [segs[0]]
            for sg in segs[1:]:
                prev = joined[-1]
                lo, hi = sg[0], span(prev)[1]
                if _seam_agrees(tracks[prev][lo - span(prev)[0]:hi - span(prev)[0]],
                                tracks[sg][lo - span(sg)[0]:hi - span(sg)[0]]):
                    joined.append(sg)
                else:
                    joined[-1] = (prev[0], sg[1])
            if joined == segs:
                break
            segs = joined
    return pose_stage.PoseTrack.concatenate(
        [tracks[sg][sg[0] - span(sg)[0]:sg[1] - span(sg)[0]] for sg in segs])


def _seam_agrees(a, b) -> bool:
    """True when two trackers' poses of the same frames agree (visibility and pose)."""
    if len(a) != len(b) or not np.array_equal(a.visible, b.visible):
        return False
    v = a.visible
    return bool(np.all(np.abs(a.u_px[v] - b.u_px[v]) <= SEAM_MAX_DIFF_PX)
                and np.all(np.abs(a.r_px[v] - b.r_px[v]) <= SEAM_MAX_DIFF_PX)
                and np.all(np.abs(a.theta_rad[v] - b.theta_rad[v]) <= SEAM_MAX_DIFF_RAD))


def _pre_impact_background(stack: FrameStack, scene: Scene, background, impact_frame: float,
                           settings: ProcessSettings, warn: list, ahead=None):
    """Background and noise floor from frames strictly before impact.

    The first background comes from the opening ``background_frames`` frames,
    before the impact is known. When they all precede it, it is the pre-impact
    background already; otherwise (a recording that starts late) it is estimated
    again from the frames before impact only, since the force and cluster stages
    need the unloaded bed. The camera's noise model comes from the first
    ``noise_frames`` of the same frames (bed rows). ``ahead`` is the floor
    computed in advance on the assumption that the opening frames precede the
    impact (:func:`_noise_floor`), used when they do.
    """
    n_pre = max(0, int(math.floor(impact_frame)))
    n_open = min(len(stack), settings.background_frames)
    if ahead is not None and n_pre >= max(n_open, settings.noise_frames):
        return background, ahead.result()
    if n_pre < n_open:
        n_open = max(n_pre, 1)
        background = _background(stack, scene, np.arange(n_open), warn)
    return background, _noise_floor(stack, scene, background, n_open,
                                    min(n_pre, settings.noise_frames))


def _noise_model(stack: FrameStack, scene: Scene, n_noise: int, quiet: bool = False):
    """The camera's noise model from the first ``n_noise`` frames' bed rows (None below 2).

    ``quiet``: no floating-point warnings (work done in advance, for a stack that may
    yet turn out to have no impact).
    """
    from .stages import g2 as g2_stage
    if n_noise < 2:
        return None
    bed = slice(int(math.ceil(scene.bed.surface_row)) + 2, None)
    with np.errstate(**({"all": "ignore"} if quiet else {})):
        return g2_stage.fit_noise_model(stack[:n_noise][:, bed, ::NOISE_MODEL_COLUMN_STEP])


def _noise_floor(stack: FrameStack, scene: Scene, background, n_background: int,
                 n_noise: int, quiet: bool = False, noise=None):
    """G2 noise floor map from the first ``n_noise`` frames' noise model (None below 2).

    ``noise``: that model when it is already fitted (:func:`_noise_model`, which
    ``quiet`` is passed to otherwise).
    """
    from .stages import g2 as g2_stage
    if noise is None:
        noise = _noise_model(stack, scene, n_noise, quiet)
    if noise is None:
        return None
    return g2_stage.g2_floor_map(background.static, background.illumination, noise,
                                 static_variance_factor=g2_stage.MEDIAN_VARIANCE_FACTOR
                                 / n_background)


class _RegionMeasure:
    """Forces and cluster sizes of the frames of one chunk (everything fixed for the run).

    The default is one compiled pass per chunk and stage
    (:func:`photoimpact.stages.g2.measure_chunk`: regions, flattening, forces,
    bright-pixel counts); with ``g2_precision="float64"`` every frame goes through
    the per-frame stages instead (:meth:`photoimpact.regions.RegionTemplate.place`,
    :func:`~photoimpact.stages.flatten.flatten`, :func:`~photoimpact.stages.g2.region_forces`
    on float64 windows, :func:`~photoimpact.stages.clusters.cluster_size`).
    """

    def __init__(self, scene: Scene, geom: IntruderGeometry, plan: Plan, background, floor,
                 settings: ProcessSettings):
        from .regions import default_force_margin_px, default_margin_px, region_template
        from .stages import clusters as cluster_stage
        from .stages import g2 as g2_stage
        self.g2 = g2_stage
        self.cl = cluster_stage
        self.geom = geom
        self.m_per_px = scene.camera.m_per_px
        self.background = background
        self.floor = floor
        self.forces = plan.runs("forces")
        self.clusters = plan.runs("clusters")
        self.force_names = list(plan.regions)
        self.grain_m = scene.bed.grain_diameter_m
        # the force band keeps to the bed: above the surface there are no chains, only
        # the lit background, whose noise the bed's noise model extrapolates
        self.surface_row = scene.bed.surface_row
        self.scale = settings.region_scale
        appearance = scene.intruder.appearance
        self.margin = (default_margin_px(appearance)
                       if settings.region_margin_px is None else settings.region_margin_px)
        self.force_margin = (default_force_margin_px(appearance)
                             if settings.region_margin_px is None else settings.region_margin_px)
        self.tpl_force = region_template(geom, self.m_per_px, self.grain_m * self.scale,
                                         self.force_margin)
        self.tpl_zone = region_template(geom, self.m_per_px, self.grain_m, self.margin)
        self.conv = g2_stage.G2ToForce(scene.photoelastic) if self.forces else None
        self.min_edge = cluster_stage.min_edge_px(self.grain_m, self.m_per_px)
        self.thr = scene.photoelastic.bright_threshold
        self.fused = settings.g2_precision == "float32"
        # (shape, dtype) -> the compiled passes, prepared once a process (the zones'
        # integer bright levels among their inputs)
        self._passes: dict = {}

    def __getstate__(self):
        state = dict(self.__dict__)
        del state["g2"], state["cl"]         # modules: imported again where unpickled
        state["_passes"] = {}                # made again where used (read-only inputs)
        return state

    def __setstate__(self, state):
        from .stages import clusters as cluster_stage
        from .stages import g2 as g2_stage
        self.__dict__.update(state)
        self.g2, self.cl = g2_stage, cluster_stage

    def chunk(self, frames: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, int, dict]:
        """Measure a chunk; pose (n, 3) NaN where a frame is not measured.

        Returns the (5, n) columns F_left, F_right, F_tip, F_z, cluster size, the
        sections with a patch above the calibrated range in each frame (int, n:
        bit 1 left, 2 right, 4 tip), and the busy seconds of each stage.
        """
        out = np.full((5, len(frames)), np.nan)
        busy = {"forces": 0.0, "clusters": 0.0}
        oor = np.zeros(len(frames), np.int64)
        t0 = time.perf_counter()
        if self.fused:
            u, r, th = pose.T
            forces, zones = self._compiled(frames.shape[1:], frames.dtype)
            if forces is not None:
                m = forces(frames, u, r, th)
                col = self.g2.CHUNK_KEYS.index
                out[:4] = m[:, [col(k) for k in ("F_left_N", "F_right_N", "F_tip_N",
                                                 "F_z_N")]].T
                oor = np.nan_to_num(m[:, col("out_of_range")]).astype(np.int64)
                t1 = time.perf_counter()
                busy["forces"] += t1 - t0
                t0 = t1
            if zones is not None:
                n_cluster, n_edge = zones(frames, u, r, th)
                out[4] = self.cl.sizes_from_counts(n_cluster, n_edge, self.min_edge)
                busy["clusters"] += time.perf_counter() - t0
            return out, oor, busy
        for k in np.flatnonzero(np.isfinite(pose).all(axis=1)):
            p = tuple(float(v) for v in pose[k])
            ta = time.perf_counter()
            if self.forces:
                res = self._forces_of(frames[k], p)
                for j, name in enumerate(("left", "right", "tip")):
                    if name in res:
                        out[j, k] = res[name].force_N
                if res:
                    out[3, k] = sum(v.fz_up_N for v in res.values())
                    oor[k] = sum(1 << j for j, name in enumerate(FORCE_REGIONS)
                                 if name in res and res[name].out_of_range)
            tb = time.perf_counter()
            if self.clusters:
                out[4, k] = self._cluster_of(frames[k], p)
            busy["forces"] += tb - ta
            busy["clusters"] += time.perf_counter() - tb
        return out, oor, busy

    def _compiled(self, shape, dtype):
        """The run's compiled force and zone passes for frames of ``shape`` and ``dtype``
        (:class:`~photoimpact.stages.g2.ChunkForces`, :class:`~photoimpact.stages.clusters.ZoneCounts`;
        None for a stage not run), prepared once a process."""
        key = (tuple(shape), np.dtype(dtype).str)
        got = self._passes.get(key)
        if got is None:
            kw = dict(geom=self.geom, m_per_px=self.m_per_px, background=self.background,
                      surface_row=self.surface_row)
            forces = (self.g2.ChunkForces(shape, grain_diameter_m=self.grain_m * self.scale,
                                          calibration=self.conv, g2_floor=self.floor,
                                          margin_px=self.force_margin, **kw)
                      if self.forces and self.conv is not None else None)
            zones = (self.cl.ZoneCounts(shape, dtype, grain_diameter_m=self.grain_m,
                                        bright_threshold=self.thr, min_edge_px=self.min_edge,
                                        margin_px=self.margin, **kw)
                     if self.clusters else None)
            got = self._passes[key] = (forces, zones)
        return got

    def rows_needed(self, pose: np.ndarray, shape: tuple[int, int]) -> slice | None:
        """Rows that the regions of a chunk's frames (poses (n, 3), NaN: not measured)
        can touch, or None for whole frames.

        The regions of the chunk's middle measured frame are placed
        (:meth:`~photoimpact.regions.RegionTemplate.place`), and their rows widened by
        how far the others' poses move them: the depth's range, the tilt's range times
        the regions' farthest pixel from the centre of mass, and
        :data:`REGION_ROWS_SLACK_PX` for where a shifted outline's pixel centres fall.

        Parameters
        ----------
        pose : ndarray, shape (n, 3)
            The chunk's poses (u, r [px], theta [rad]); NaN rows are not measured.
        shape : tuple (H, W)
            Frame shape.

        Returns
        -------
        slice or None
            The rows, or None when no frame is measured or the rows would be more than
            :data:`~photoimpact.stages.pose.WINDOW_MAX_FRACTION` of the frame's.
        """
        from .regions import union_window
        ok = np.flatnonzero(np.isfinite(pose).all(axis=1))
        if not len(ok):
            return None
        ref = pose[ok[len(ok) // 2]]
        lo, hi, reach = math.inf, -math.inf, 0.0
        # as measured: the force band and the cluster zones keep to the bed
        placed = ([(self.tpl_force, self.force_names, 1, self.surface_row)] if self.forces
                  else []) + ([(self.tpl_zone, ["edge", "cluster"], 0, self.surface_row)]
                              if self.clusters else [])
        for tpl, names, halo, top in placed:
            regs = tpl.place(*ref, shape, names, surface_row=top)
            rows, cols = union_window(regs, shape, halo=halo)
            if rows.stop <= rows.start:
                continue
            lo, hi = min(lo, rows.start), max(hi, rows.stop)
            corners = np.array([[rows.start, cols.start], [rows.start, cols.stop],
                                [rows.stop, cols.start], [rows.stop, cols.stop]], float)
            reach = max(reach, float(np.hypot(corners[:, 0] - ref[1],
                                              corners[:, 1] - ref[0]).max()))
        if not math.isfinite(lo):
            return None
        d_r = pose[ok, 1] - ref[1]
        turn = float(np.abs(pose[ok, 2] - ref[2]).max()) * reach
        r0 = int(math.floor(lo + d_r.min() - turn - REGION_ROWS_SLACK_PX))
        r1 = int(math.ceil(hi + d_r.max() + turn + REGION_ROWS_SLACK_PX))
        r0, r1 = max(r0, 0), min(r1, int(shape[0]))
        if r1 <= r0 or r1 - r0 > pose_stage.WINDOW_MAX_FRACTION * shape[0]:
            return None
        return slice(r0, r1)

    def _forces_of(self, frame: np.ndarray, pose) -> dict:
        from .regions import union_window
        regions = self.tpl_force.place(*pose, frame.shape, self.force_names,
                                       surface_row=self.surface_row)
        rows, cols = union_window(regions, frame.shape, halo=1)
        if rows.stop <= rows.start or cols.stop <= cols.start:
            return {}
        flat = flatten_stage.flatten(frame, self.background, rows, cols).astype(np.float64)
        return self.g2.region_forces(flat, regions, self.conv, origin=(rows.start, cols.start),
                                     g2_floor=0.0 if self.floor is None
                                     else self.floor[rows, cols],
                                     names=self.force_names)

    def _cluster_of(self, frame: np.ndarray, pose) -> float:
        from .regions import union_window
        zones = self.tpl_zone.place(*pose, frame.shape, ["edge", "cluster"],
                                    surface_row=self.surface_row)
        rows, cols = union_window(zones, frame.shape, halo=0)
        if rows.stop <= rows.start or cols.stop <= cols.start:
            return float("nan")
        bright = flatten_stage.bright_mask(frame, self.background, self.thr, rows, cols)
        return self.cl.cluster_size(bright, zones, self.min_edge, (rows.start, cols.start))


def region_pieces(first: int, last: int, chunk_frames: int, workers: int
                  ) -> list[tuple[int, int]]:
    """Frame ranges ``[a, b)`` of the force and cluster pass, in the order they are handed out.

    Pieces of at most a chunk and enough of them that each worker gets about
    :data:`TASKS_PER_WORKER` (at least :data:`MIN_TASK_FRAMES` frames each); once
    fewer than two such pieces per worker are left, each piece takes half a worker's
    share of what remains (at least :data:`MIN_TAIL_FRAMES`), so that the last
    pieces are short and the workers finish together (guided self-scheduling; every
    frame is measured on its own, so the cut changes nothing but the timing).

    Parameters
    ----------
    first, last : int
        Frame range of the pass ``[first, last)``.
    chunk_frames : int
        Longest piece (``ProcessSettings.chunk_frames``).
    workers : int
        Cores the pass runs on (one: pieces of a chunk, no shrinking).

    Returns
    -------
    list of (int, int)
        Consecutive ranges tiling ``[first, last)``, longest first.
    """
    n = max(0, last - first)
    size = max(MIN_TASK_FRAMES, min(chunk_frames, -(-n // (TASKS_PER_WORKER * workers))))
    out = []
    a = first
    while a < last:
        left = last - a
        step = size if left >= 2 * workers * size or workers < 2 else \
            max(MIN_TAIL_FRAMES, -(-left // (2 * workers)))
        out.append((a, min(a + step, last)))
        a += step
    return out


def _region_pass(stack: FrameStack, track, scene: Scene, geom: IntruderGeometry, plan: Plan,
                 background, impact_frame: float, first: int, last: int,
                 settings: ProcessSettings, timer: _Timer, workers: int, ahead=None,
                 text_columns: list[str] | None = None
                 ) -> tuple[dict, list[str], np.ndarray, "JoinedColumns | None"]:
    """G2 forces and cluster sizes on frames ``first`` to ``last`` (exclusive).

    Only the pixels of the regions placed from each frame's pose are flattened
    and differentiated. Columns are NaN on the frames outside the range or
    without a pose. Also returns, per frame, the sections in which a grain patch lay
    above the calibrated G2 range (int: bit ``1 << j`` for ``FORCE_REGIONS[j]``), and
    with ``text_columns`` (names among the columns, in ``trajectory.csv``'s order)
    those columns as a :class:`JoinedColumns`, formatted by the workers piece by
    piece (None with ``region_stride`` > 1, whose interpolation comes after them).
    """
    warn: list[str] = []
    t0 = time.perf_counter()
    background, floor = _pre_impact_background(stack, scene, background, impact_frame,
                                                settings, warn, ahead)
    t0 = timer.add("background", t0)
    meas = _RegionMeasure(scene, geom, plan, background, floor, settings)
    n = len(stack)
    keys = ("F_left_N", "F_right_N", "F_tip_N", "F_z_N", "cluster_size")
    todo = np.zeros(n, bool)
    todo[first:last:settings.region_stride] = True
    todo &= track.visible
    pose = np.stack([track.u_px, track.r_px, track.theta_rad], axis=1)
    pose[~todo] = np.nan
    ranges = region_pieces(first, last, settings.chunk_frames, workers)

    text_idx = ([keys.index(c) for c in text_columns]
                if text_columns is not None and settings.region_stride == 1 else None)

    piece = _RegionPiece(stack, str(stack.path), meas, pose, text_idx, workers > 1)

    if workers > 1 and len(ranges) > 1 and settings.backend == "fork":
        # load the compiled pass here, once, rather than in every worker: on a measured
        # frame, so that the regions' placement and scan conversion load too (on a
        # frame without a pose each worker loaded four kernels, ~60 ms a run)
        measured = np.flatnonzero(np.isfinite(pose).all(axis=1))
        k0 = int(measured[0]) if len(measured) else first
        meas.rows_needed(pose[k0:k0 + 1], stack.shape)
        meas.chunk(stack[k0:k0 + 1], pose[k0:k0 + 1])
    with _Bar(max(0, last - first), "forces", settings.progress) as bar:
        results = map_local(piece, ranges, workers=workers, backend=settings.backend,
                            progress=bar)
    out = {k: np.full(n, np.nan) for k in keys}
    out_of_range = np.zeros(n, np.int64)
    busy = {"forces": 0.0, "clusters": 0.0}
    text = None
    if text_idx is not None:
        text = JoinedColumns(text_columns, [",".join([""] * len(text_idx))] * n)
        for (a, b), res in zip(ranges, results):
            text[a:b] = res[3]
    for (a, b), (vals, oor, bz, *_) in zip(ranges, results):
        for j, k in enumerate(keys):
            out[k][a:b] = vals[j]
        out_of_range[a:b] = oor
        for k in busy:
            busy[k] += bz[k]
    if settings.region_stride > 1 and plan.runs("forces"):
        frames_all = np.arange(n, dtype=float)
        span = np.zeros(n, bool)
        span[first:last] = True
        for k in keys[:4]:
            ok = np.isfinite(out[k])
            if ok.sum() >= 2:
                fill = span & ~ok & track.visible
                out[k][fill] = np.interp(frames_all[fill], frames_all[ok], out[k][ok])
    timer.share(time.perf_counter() - t0,
                {k: v for k, v in busy.items() if plan.runs(k)} or {"forces": 1.0})
    if (out_of_range != 0).any():
        hi = meas.conv.g2_high if meas.conv is not None else float("nan")
        warn.append(f"{int(np.count_nonzero(out_of_range != 0))} frames had a grain patch above "
                    f"the calibrated G2 range (> {hi:.4g}); their forces are extrapolated")
    return out, warn, out_of_range, text


#: Number format of the float columns of trajectory.csv (9 significant digits: the
#: float64 values to ~1e-9 relative, far below any measurement's noise).
CSV_FLOAT_FORMAT = "%.9g"


#: Rows formatted at a time when trajectory.csv is written (memory flat in stack length).
CSV_BLOCK_ROWS = 4096


class FormattedColumn(list):
    """A ``trajectory.csv`` column already formatted (:func:`format_column`), one string a row.

    The pose and kinematics columns are formatted on the side thread while the
    force and cluster pass still runs, so that less text is left for the end.
    """


def format_column(values) -> FormattedColumn:
    """One column as ``trajectory.csv`` writes it: integers as integers, floats in
    :data:`CSV_FLOAT_FORMAT`, NaN as an empty field."""
    arr = np.asarray(values)
    if arr.dtype.kind in "iub":
        return FormattedColumn(str(int(v)) for v in arr.tolist())
    fmt = CSV_FLOAT_FORMAT
    return FormattedColumn(fmt % v if v == v else "" for v in arr.astype(float).tolist())


class JoinedColumns(FormattedColumn):
    """Consecutive ``trajectory.csv`` columns already formatted and joined, one string a
    row (:func:`join_columns`); ``names`` are the columns' names, in order.

    The pose and kinematics columns are joined on the side thread, and the force and
    cluster columns by the workers piece by piece, so that the end of a run only
    joins two strings a row.
    """

    def __init__(self, names, rows=()):
        super().__init__(rows)
        self.names = tuple(names)


def _column_names(table: dict) -> list[str]:
    return [name for k, v in table.items()
            for name in (v.names if isinstance(v, JoinedColumns) else (k,))]


def join_columns(table: dict) -> JoinedColumns:
    """The columns of ``table`` as one :class:`JoinedColumns`.

    Parameters
    ----------
    table : dict
        Column name -> array, :class:`FormattedColumn` or :class:`JoinedColumns` (all
        of one length), in ``trajectory.csv``'s order.

    Returns
    -------
    JoinedColumns
        Each row's fields as :func:`csv_blocks` writes them, joined by commas.
    """
    texts = [v if isinstance(v, FormattedColumn) else format_column(v) for v in table.values()]
    return JoinedColumns(_column_names(table), (",".join(row) for row in zip(*texts)))


def csv_blocks(table: dict):
    """``trajectory.csv`` as text blocks: the header, then rows of :data:`CSV_BLOCK_ROWS` frames.

    Integer columns as integers, float columns in :data:`CSV_FLOAT_FORMAT`, NaN
    as an empty field -- what ``pandas.DataFrame.to_csv(index=False,
    float_format=CSV_FLOAT_FORMAT)`` writes, done here because pandas spends
    ~40 us per row on it (a tenth of a fast run) and holds every row's text.
    Columns given as :class:`FormattedColumn` are written as they are, and a
    :class:`JoinedColumns` stands for its columns (its names in the header).
    """
    arrays = [v if isinstance(v, FormattedColumn) else np.asarray(v) for v in table.values()]
    n = len(arrays[0]) if arrays else 0
    yield ",".join(_column_names(table)) + "\n"
    for a in range(0, n, CSV_BLOCK_ROWS):
        cols = [arr[a:a + CSV_BLOCK_ROWS] if isinstance(arr, FormattedColumn)
                else format_column(arr[a:a + CSV_BLOCK_ROWS]) for arr in arrays]
        yield "".join(",".join(row) + "\n" for row in zip(*cols))


def csv_text(table: dict) -> str:
    """``trajectory.csv`` as one string (:func:`csv_blocks`)."""
    return "".join(csv_blocks(table))


def _write_outputs(out_dir: Path, table: dict, run: dict) -> None:
    """Write both reports into ``out_dir`` together (:class:`photoimpact.outputs.AtomicWriter`:
    temporary files, then both renamed, or neither; a folder it had to create is removed
    again when they cannot be written)."""
    created = not out_dir.exists()
    try:
        with AtomicWriter(out_dir) as writer:
            with open(writer.path_for("trajectory.csv"), "w") as fh:
                fh.writelines(csv_blocks(table))
            with open(writer.path_for("run.json"), "w") as fh:
                json.dump(_finite_or_null(run), fh, indent=2, allow_nan=False)
                fh.write("\n")
    except (OSError, InputError) as exc:
        if created:
            try:
                out_dir.rmdir()
            except OSError:
                pass
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{out_dir}: cannot write the reports ({exc.strerror or exc})") from None


def _finite_or_null(value):
    """JSON-ready copy: numpy scalars to Python, NaN and inf to null."""
    if isinstance(value, dict):
        return {str(k): _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_null(v) for v in value]
    if isinstance(value, np.ndarray):
        return [_finite_or_null(v) for v in value.tolist()]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value
