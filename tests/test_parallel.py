"""Many cores, one result: one stack on two workers, many stacks on a Dask cluster.

Small synthetic stacks (the tests' camera: 1 mm/px, 10 kHz, 288 x 128 px, cut 25 ms
after impact) keep this module fast; the pose pass's pieces are made short enough
(``MIN_SEGMENT_FRAMES``) that a stack this small is cut in two. Every comparison
between a parallel and a serial run is byte for byte.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import photoimpact.process as proc
from photoimpact.cli import main
from photoimpact.parallel import map_local, run_jobs
from photoimpact.scene import load_calibration, load_scene

M_PER_PX, FPS, SURFACE_ROW = 1.0e-3, 10000.0, 60.0
HEIGHT_PX, WIDTH_PX = 288, 128
#: Rendered time after impact [s]: the fast part of the penetration, ~270 frames.
DURATION_S = 0.025
#: Pose pieces this short cut the test stacks in two.
SHORT_SEGMENT_FRAMES = 100


@pytest.fixture(scope="module")
def stacks(tmp_path_factory, repo_root, render_calibrated):
    root = tmp_path_factory.mktemp("par_stacks")
    scene_file = repo_root / "pipelines" / "triangle_s1.5.toml"
    return [render_calibrated(root / f"v{v0}_s{seed}", scene_file, v0, seed, fps=FPS,
                              m_per_px=M_PER_PX, surface_row=SURFACE_ROW,
                              height_px=HEIGHT_PX, width_px=WIDTH_PX, duration_s=DURATION_S)
            for v0, seed in ((4.0, 21), (3.0, 22))]


@pytest.fixture()
def short_segments(monkeypatch):
    monkeypatch.setattr(proc, "MIN_SEGMENT_FRAMES", SHORT_SEGMENT_FRAMES)


def _run(stack: Path, out: Path, **settings) -> tuple[bytes, dict]:
    scene = load_calibration(stack / "calibration.toml", load_scene(stack / "scene.toml"))
    run = proc.process_stack(stack / "frames.tif", scene, out,
                             settings=proc.ProcessSettings(progress=False, **settings))
    return (out / "trajectory.csv").read_bytes(), run


# --------------------------------------------------------------------------- helpers

def test_map_local_keeps_the_order_reports_progress_and_raises():
    seen = []

    def work(i, tick):
        tick(10)
        return i * i
    for backend in ("thread", "fork"):
        assert map_local(work, range(7), workers=2, backend=backend,
                         progress=seen.append) == [i * i for i in range(7)]
        assert max(seen) == 70

    def bad(i, tick):
        if i == 3:
            raise ValueError("piece 3")
        return i
    for backend in ("thread", "fork"):
        with pytest.raises(ValueError, match="piece 3"):
            map_local(bad, range(6), workers=2, backend=backend)


def _square(i, tick):
    tick(10)
    return i * i, os.getpid()


def _busy(i, tick):
    t0 = time.process_time()
    while time.process_time() - t0 < 0.05:      # CPU time the workers must report
        pass
    return i


def _fails_at_3(i, tick):
    if i == 3:
        raise ValueError("piece 3")
    return i


def test_kept_processes_keep_the_order_report_progress_raise_and_stay():
    """The ``pool`` backend: picklable pieces in processes forked once and kept."""
    from photoimpact.parallel import close_pool, pool_usage
    seen = []
    out = map_local(_square, range(7), workers=2, backend="pool", progress=seen.append)
    assert [v for v, _ in out] == [i * i for i in range(7)] and max(seen) == 70
    from photoimpact import parallel
    kept = set(parallel._POOL.pool._processes)
    assert len(kept) == 2 and {p for _, p in out} <= kept and os.getpid() not in kept
    again = map_local(_square, range(7), workers=2, backend="pool")
    assert {p for _, p in again} <= kept == set(parallel._POOL.pool._processes)
    cpu0, _ = pool_usage()
    assert map_local(_busy, range(4), workers=2, backend="pool") == [0, 1, 2, 3]
    cpu_s, rss_mb = pool_usage()
    assert cpu_s - cpu0 >= 0.15 and rss_mb > 0.0      # 4 x 0.05 s, tick-rounded
    with pytest.raises(ValueError, match="piece 3"):
        map_local(_fails_at_3, range(6), workers=2, backend="pool")
    assert [v for v, _ in map_local(_square, range(3), workers=2, backend="pool")] == [0, 1, 4]
    close_pool()
    assert pool_usage() == (0.0, 0.0)


def test_pose_segments_depend_on_the_length_only():
    assert proc.pose_segments(5000, 2) == [(0, 2500), (2500, 5000)]
    assert proc.pose_segments(1500, 2) == [(0, 1500)]          # pieces >= MIN_SEGMENT_FRAMES
    assert proc.pose_segments(10, 4) == [(0, 10)]
    for n in (1, 999, 4097, 20000):
        segs = proc.pose_segments(n, 3)
        assert segs[0][0] == 0 and segs[-1][1] == n
        assert all(a[1] == b[0] for a, b in zip(segs, segs[1:]))


# --------------------------------------------------------------------------- one stack

def test_one_stack_on_two_workers_writes_what_one_core_writes(stacks, tmp_path,
                                                              short_segments):
    """Threads, forked processes and kept ones, byte for byte; the cut pose stays on the
    truth."""
    stack = stacks[0]
    serial, run1 = _run(stack, tmp_path / "serial", workers=1)
    assert proc.pose_segments(run1["frames"], 2) != [(0, run1["frames"])]   # really cut
    for backend in ("thread", "fork", "pool", "pool"):
        par, run2 = _run(stack, tmp_path / backend, workers=2, backend=backend)
        assert par == serial, backend
        assert run2["workers"] == 2
    traj = pd.read_csv(tmp_path / "serial" / "trajectory.csv")
    truth = pd.read_csv(stack / "truth.csv")
    moving = (truth.t_s >= 0) & (truth.at_rest == 0)
    assert np.isfinite(traj.z_m[moving]).all()
    z_rms_px = np.sqrt(np.mean((traj.z_m - truth.z_m)[moving] ** 2)) / M_PER_PX
    th_rms_deg = np.degrees(np.sqrt(np.mean((traj.theta_rad - truth.theta_rad)[moving] ** 2)))
    assert z_rms_px < 0.1 and th_rms_deg < 0.05       # issue 4 targets, across the seam


def test_kept_processes_are_forked_at_a_process_second_run(stacks, tmp_path, monkeypatch,
                                                         short_segments):
    """A process's first run with ``backend="pool"`` goes on threads and forks nothing
    (a command that processes one stack is not slower for it); the workers are forked at
    the start of its second run, which they then run, writing the same bytes."""
    from photoimpact.parallel import close_pool, pool_running
    close_pool()
    monkeypatch.setattr(proc, "_RUNS_DONE", [0])          # as in a fresh process
    first, _ = _run(stacks[0], tmp_path / "first", workers=2, backend="pool")
    assert not pool_running(2)
    assert proc.ROW_BUFFERS.free                         # the threads' buffers, kept
    second, _ = _run(stacks[0], tmp_path / "second", workers=2, backend="pool")
    assert pool_running(2) and second == first
    # the workers read for the parent from then on: it keeps no buffer of its own
    assert not proc.ROW_BUFFERS.free


def test_process_command_runs_one_stack_on_kept_processes(stacks, tmp_path, short_segments):
    """``process --backend pool --workers 2`` writes what one core writes."""
    common = [str(stacks[0] / "frames.tif"), "--scene", str(stacks[0] / "scene.toml"),
              "--calibration", str(stacks[0] / "calibration.toml"), "--quiet"]
    assert main(["process", *common, "--out", str(tmp_path / "one"), "--workers", "1"]) == 0
    assert main(["process", *common, "--out", str(tmp_path / "kept"), "--workers", "2",
                 "--backend", "pool"]) == 0
    assert ((tmp_path / "kept" / "trajectory.csv").read_bytes()
            == (tmp_path / "one" / "trajectory.csv").read_bytes())
    assert json.loads((tmp_path / "kept" / "run.json").read_text())["workers"] == 2


def test_pieces_that_disagree_at_the_seam_are_tracked_as_one(stacks, tmp_path, monkeypatch,
                                                             short_segments):
    """A seam check that always fails leaves exactly the one-piece tracking."""
    stack = stacks[1]
    whole, _ = _run(stack, tmp_path / "whole", workers=1, segments=1)
    cut, _ = _run(stack, tmp_path / "cut", workers=2, segments=2)
    assert cut != whole                                 # two trackers, one seam
    monkeypatch.setattr(proc, "SEAM_MAX_DIFF_PX", -1.0)
    rejoined, _ = _run(stack, tmp_path / "rejoined", workers=2, segments=2)
    assert rejoined == whole
    # the two pieces' poses agree with the whole track within the pose targets
    a = pd.read_csv(tmp_path / "whole" / "trajectory.csv")
    b = pd.read_csv(tmp_path / "cut" / "trajectory.csv")
    assert np.nanmax(np.abs(a.z_m - b.z_m)) / M_PER_PX < 0.1
    assert np.nanmax(np.abs(a.theta_rad - b.theta_rad)) < np.radians(0.05)


def test_compiled_chunk_pass_gives_the_per_frame_stages_answer(stacks, tmp_path):
    """Forces and cluster sizes of the fused float32 pass against the per-frame float64 one
    (which also builds the cluster zone on every frame: the shortcut changes nothing)."""
    fused, _ = _run(stacks[0], tmp_path / "fused", workers=1)
    _run(stacks[0], tmp_path / "frames", workers=1, g2_precision="float64")
    a = pd.read_csv(tmp_path / "fused" / "trajectory.csv")
    b = pd.read_csv(tmp_path / "frames" / "trajectory.csv")
    np.testing.assert_array_equal(a.cluster_size.values, b.cluster_size.values)
    assert np.isfinite(a.cluster_size).sum() > 20
    for col in ("F_left_N", "F_right_N", "F_tip_N", "F_z_N"):
        np.testing.assert_allclose(a[col].values, b[col].values, rtol=1e-4, atol=1e-6)
    assert np.nanmax(a.F_z_N) > 1.0


# --------------------------------------------------------------------------- many stacks

def test_dask_cluster_matches_the_serial_run(stacks, tmp_path, capsys):
    """A LocalCluster on loopback: byte-identical reports, one bad stack reported while
    the others finish, a re-run skips what is up to date."""
    distributed = pytest.importorskip("dask.distributed")
    copy = tmp_path / "copy"
    shutil.copytree(stacks[1], copy)
    broken = tmp_path / "broken.tif"
    broken.write_bytes(b"II*\x00 not really a tiff")
    frames = [str(stacks[0] / "frames.tif"), str(copy / "frames.tif"), str(broken)]
    common = ["--scene", str(stacks[0] / "scene.toml"), "--calibration",
              str(stacks[0] / "calibration.toml"), "--quiet"]
    assert main(["process", *frames[:2], "--out", str(tmp_path / "serial"), "--workers", "1",
                 *common]) == 0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  protocol="tcp", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        capsys.readouterr()
        code = main(["process", *frames, "--out", str(tmp_path / "dask"),
                     "--scheduler", address, *common])
        err = capsys.readouterr().err
        assert code == 2
        assert "broken.tif" in err and err.count("warning: stack") == 1
        serial = sorted((tmp_path / "serial").glob("*/trajectory.csv"))
        dask_out = sorted((tmp_path / "dask").glob("*/trajectory.csv"))
        assert [p.parent.name for p in dask_out] == [p.parent.name for p in serial]
        assert len(serial) == 2
        assert [p.read_bytes() for p in dask_out] == [p.read_bytes() for p in serial]
        assert not list((tmp_path / "dask").glob("*broken*/trajectory.csv"))
        stamps = [p.stat().st_mtime_ns for p in dask_out]
        assert main(["process", *frames[:2], "--out", str(tmp_path / "dask"),
                     "--scheduler", address, *common]) == 0
        assert [p.stat().st_mtime_ns for p in dask_out] == stamps      # up to date: skipped
        # a changed input makes its stack stale again
        os.utime(copy / "frames.tif")
        assert main(["process", *frames[:2], "--out", str(tmp_path / "dask"),
                     "--scheduler", address, *common]) == 0
        new = [p.stat().st_mtime_ns for p in dask_out]
        assert new[0] == stamps[0] and new[1] > stamps[1]


def test_run_jobs_reports_a_failure_and_keeps_the_order():
    results = run_jobs(math.sqrt, [1.0, -4.0, 9.0], workers=2)
    assert [r.ok for r in results] == [True, False, True]
    assert [r.value for r in results] == [1.0, None, 3.0]
    assert "math domain error" in results[1].error


def test_run_json_records_the_workers_and_settings(stacks, tmp_path):
    _, run = _run(stacks[1], tmp_path / "r", workers=1)
    saved = json.loads((tmp_path / "r" / "run.json").read_text())
    assert saved["workers"] == 1
    assert saved["settings"]["segments"] == proc.DEFAULT_SEGMENTS
    assert set(saved["timings_s"]) >= {"background", "pose", "kinematics", "forces",
                                       "clusters"}


def test_a_report_that_is_not_ours_is_not_up_to_date(stacks, tmp_path):
    """A run.json holding something else than a report (a list) makes its stack stale,
    not the command fail (it ended in an AttributeError traceback)."""
    from photoimpact.commands.process import StackJob, up_to_date
    out = tmp_path / "o"
    out.mkdir()
    (out / "trajectory.csv").write_text("frame\n")
    (out / "run.json").write_text("[]")
    job = StackJob(frames=str(stacks[0] / "frames.tif"), out_dir=str(out),
                   scene_path=str(stacks[0] / "scene.toml"), calibration=None)
    assert up_to_date(job) is False
