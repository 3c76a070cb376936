"""``photoimpact process`` end to end on small synthetic stacks, against their truth.

The stacks are rendered once per session by the synthetic world (``photoimpact synth``)
at a small size (1 mm/px, 10 kHz); the realistic-size figures (256 x 584 px, 40 kHz)
are measured by ``benchmarks/bench_process.py``. The pipeline never sees truth.csv:
the tests read it to judge the reports.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tifffile

from photoimpact.cli import main
from photoimpact.scene import dumps_scene, load_scene

#: Test stacks: 1 mm/px (5 px per grain), 10 kHz, 128 x 288 px, bed surface at row 60.
M_PER_PX = 1.0e-3
FPS = 10000.0
HEIGHT_PX, WIDTH_PX = 288, 128
SURFACE_ROW = 60.0

SPEC_POSE = ["frame", "t_s", "x_m", "z_m", "theta_rad"]
SPEC_KIN = ["vx_m_s", "vz_m_s", "az_m_s2", "omega_rad_s"]
RUN_KEYS = {"frames", "impact_frame", "v0_m_s", "t_stop_s", "z_stop_m", "stages", "timings_s",
            "scene", "version"}


@pytest.fixture(scope="session")
def stacks(tmp_path_factory, repo_root, render_calibrated):
    """Rendered stacks: a pointed nose (s = 1.5) and a round one (circle)."""
    root = tmp_path_factory.mktemp("stacks")
    camera = dict(fps=FPS, m_per_px=M_PER_PX, surface_row=SURFACE_ROW, height_px=HEIGHT_PX,
                  width_px=WIDTH_PX)
    made = {}
    for name, scene, v0, seed in (("triangle", "triangle_s1.5.toml", 4.0, 3),
                                  ("circle", "circle.toml", 3.5, 4)):
        scene_file = repo_root / "pipelines" / scene
        made[name] = render_calibrated(root / f"{scene_file.stem}_v{v0}_s{seed}", scene_file,
                                       v0, seed, **camera)
    return made


def _process(stack: Path, out: Path, *extra) -> int:
    return main(["process", str(stack / "frames.tif"), "--scene", str(stack / "scene.toml"),
                 "--calibration", str(stack / "calibration.toml"), "--out", str(out),
                 "--quiet", *extra])


@pytest.fixture(scope="session")
def triangle_run(stacks, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "triangle"
    assert _process(stacks["triangle"], out) == 0
    return (pd.read_csv(out / "trajectory.csv"), json.loads((out / "run.json").read_text()),
            pd.read_csv(stacks["triangle"] / "truth.csv"))


def test_reports_follow_spec(triangle_run):
    traj, run, _ = triangle_run
    assert list(traj.columns) == SPEC_POSE + SPEC_KIN + ["F_left_N", "F_right_N", "F_tip_N",
                                                          "F_z_N", "cluster_size"]
    assert RUN_KEYS <= set(run)
    assert all(v == "ran" for v in run["stages"].values())
    assert run["frames"] == len(traj)
    assert (traj.frame.values == np.arange(len(traj))).all()
    # a pointed nose fixes its tilt and depth in every frame: none held
    assert run["theta_held_frames"] == 0 and run["r_held_frames"] == 0
    assert run["no_pose_frames"] == [] and traj.z_m.notna().all()


def test_float_frames_at_unit_full_scale_give_the_same_run(stacks, triangle_run, tmp_path):
    """float32 frames scaled to a full scale of 1.0 (SPEC.md) are the same recording: the
    pose fit's least noise follows the frames' type (its floor in counts, 0.29, once kept
    every edge of 0-1 frames below its contrast threshold: no intruder found)."""
    src = stacks["triangle"]
    frames = tifffile.imread(src / "frames.tif")
    stack = tmp_path / "float"
    stack.mkdir()
    tifffile.imwrite(stack / "frames.tif", (frames / 4095.0).astype(np.float32))
    for name in ("scene.toml", "calibration.toml"):
        shutil.copy(src / name, stack / name)
    out = tmp_path / "out"
    assert _process(stack, out) == 0
    traj = pd.read_csv(out / "trajectory.csv")
    ref, ref_run, _ = triangle_run
    run = json.loads((out / "run.json").read_text())
    assert run["v0_m_s"] == pytest.approx(ref_run["v0_m_s"], rel=1e-3)
    for col, tol in (("z_m", 0.02 * M_PER_PX), ("theta_rad", 2e-4), ("F_z_N", 0.05)):
        d = (traj[col] - ref[col]).to_numpy()
        assert np.sqrt(np.nanmean(d ** 2)) < tol, col


def test_frames_without_a_pose_are_listed(stacks, tmp_path):
    """Frames in which no intruder shows (here three blanked ones) have empty columns,
    and run.json lists them (``no_pose_frames``) with a warning that counts them."""
    src = stacks["triangle"]
    frames = tifffile.imread(src / "frames.tif")
    blank = [5, 6, 7]
    frames[blank] = np.median(frames[0])
    stack = tmp_path / "blanked"
    stack.mkdir()
    tifffile.imwrite(stack / "frames.tif", frames)
    for name in ("scene.toml", "calibration.toml"):
        shutil.copy(src / name, stack / name)
    out = tmp_path / "out"
    assert _process(stack, out) == 0
    traj = pd.read_csv(out / "trajectory.csv")
    run = json.loads((out / "run.json").read_text())
    assert run["no_pose_frames"] == [[5, 8]]
    assert traj.loc[blank, ["x_m", "z_m", "theta_rad", "vz_m_s"]].isna().all().all()
    assert traj.drop(index=blank).z_m.notna().all()
    assert any(w.startswith("3 frames without a pose") for w in run["warnings"])


def test_out_of_range_frames_are_listed(triangle_run):
    """run.json lists the frames whose force is extrapolated, as the warning counts them."""
    import re
    traj, run, _ = triangle_run
    sections = run["force_out_of_range_frames"]
    assert sorted(sections) == sorted(run["regions"])
    any_flag = np.zeros(run["frames"], bool)
    for ranges in sections.values():
        assert all(0 <= a < b <= run["frames"] for a, b in ranges)
        assert all(b0 < a1 for (_, b0), (a1, _) in zip(ranges, ranges[1:]))  # sorted, disjoint
        for a, b in ranges:
            any_flag[a:b] = True
    said = [w for w in run["warnings"] if "above the calibrated G2 range" in w]
    assert (int(re.match(r"(\d+) frames", said[0]).group(1)) if said else 0) == any_flag.sum()
    assert np.isfinite(traj.F_z_N.values[any_flag]).all()   # only measured frames are flagged


def test_frame_ranges():
    from photoimpact.process import frame_ranges
    assert frame_ranges(np.array([0, 1, 1, 0, 1], bool)) == [[1, 3], [4, 5]]
    assert frame_ranges(np.ones(3, bool)) == [[0, 3]]
    assert frame_ranges(np.zeros(4, bool)) == []


def test_pose_and_kinematics_against_truth(triangle_run):
    """Sub-pixel pose, v0 and vz on a noisy, unevenly lit stack (tolerances stated)."""
    traj, run, truth = triangle_run
    seen = (truth.t_s >= 0) & np.isfinite(traj.z_m)
    assert seen.sum() == (truth.t_s >= 0).sum()     # found in every frame after impact
    moving = seen & (truth.at_rest == 0)
    z_rms_px = np.sqrt(np.mean((traj.z_m - truth.z_m)[moving] ** 2)) / M_PER_PX
    x_rms_px = np.sqrt(np.mean((traj.x_m - truth.x_m)[moving] ** 2)) / M_PER_PX
    th_rms_deg = np.degrees(np.sqrt(np.mean((traj.theta_rad - truth.theta_rad)[moving] ** 2)))
    assert z_rms_px < 0.1 and x_rms_px < 0.1      # issue 4 target: 0.1 px
    assert th_rms_deg < 0.05                      # issue 4 target: 0.05 deg
    assert run["v0_m_s"] == pytest.approx(4.0, rel=5e-3)
    vz_rms = np.sqrt(np.mean((traj.vz_m_s - truth.vz_m_s)[moving] ** 2))
    assert vz_rms < 0.01 * 4.0
    t_stop_true = truth.t_s[moving].max()
    assert run["t_stop_s"] == pytest.approx(t_stop_true, abs=3.0 / FPS)
    assert run["z_stop_m"] == pytest.approx(truth.z_m[moving].max(), abs=0.5 * M_PER_PX)
    # t = 0 at impact: the truth's impact time on the same frame clock
    assert traj.t_s.values == pytest.approx(truth.t_s.values, abs=0.2 / FPS)


def test_photoelastic_force_follows_the_truth(triangle_run):
    """Low-passed F_z against the truth's chain forces while v > 2.5 m/s.

    At the tests' 1 mm/px (5 px per grain) the tolerance is 25 %; the benchmark
    measures the slope on realistic 0.5 mm/px stacks (0.91 there: the fastest
    chains saturate the grains' G^2, README *Accuracy*).
    """
    from scipy.signal import butter, sosfiltfilt
    traj, run, truth = triangle_run
    fast = (truth.vz_m_s > 2.5) & (truth.t_s > 0)
    sos = butter(2, 100.0, fs=FPS, output="sos")
    meas = sosfiltfilt(sos, np.nan_to_num(traj.F_z_N.values))[fast]
    true = sosfiltfilt(sos, truth.F_z_N.values)[fast]
    slope = np.sum(meas * true) / np.sum(true * true)
    assert slope == pytest.approx(1.0, abs=0.25)
    # the weak patches' reading is zero-mean noise frame by frame (negative values too),
    # not a negative force once low-passed
    left = traj.F_left_N.values
    ok = np.isfinite(left)
    assert np.min(sosfiltfilt(sos, left[ok])) > -0.25


def test_cluster_size_near_the_truth(triangle_run):
    """Mean cluster size against the truth's mean chain length.

    At the tests' 5 px per grain a loaded grain's bright pixels are few and the
    ratio reads high (+40 % here); the issue's 15 % target holds at the paper's
    10 px per grain, where the benchmark (`photoimpact bench`) measures +11 %. This
    test pins the estimate to the right order (within a factor 1.6).
    """
    traj, _, truth = triangle_run
    assert np.isfinite(traj.cluster_size).sum() > 10
    ratio = np.nanmean(traj.cluster_size) / np.nanmean(truth.cluster_size)
    assert 1 / 1.6 < ratio < 1.6


def test_force_band_and_cluster_zones_keep_to_the_bed(stacks, tmp_path, monkeypatch):
    """Light above the bed surface, where there are no grains, changes neither the
    forces nor the cluster size: every chunk of the force and cluster pass is measured
    again with +1,000 counts on its rows above the surface (up to 2 rows above it), at
    the same poses, and must give the same columns. While ``process`` did not clip the
    cluster zones to the bed (the stage's own tests clipped them) such light counted: on
    the bench stacks the lit background beside the nose put the mean cluster size 6.7
    and 15.1 % off the truth, against 4.7 and 2.4 % without it."""
    from photoimpact import process as process_mod

    top = int(SURFACE_ROW) - 1
    measure = process_mod._RegionMeasure.chunk
    checked = []

    def twice(self, frames, pose):
        got = measure(self, frames, pose)
        lit = np.array(frames, copy=True)
        lit[:, :top] = np.minimum(lit[:, :top].astype(np.int32) + 1000, 4095)
        again = measure(self, lit, pose)
        checked.append((int(np.isfinite(got[0][4]).sum()),
                        bool(np.array_equal(got[0], again[0], equal_nan=True)),
                        bool(np.array_equal(got[1], again[1]))))
        return got

    monkeypatch.setattr(process_mod._RegionMeasure, "chunk", twice)
    assert _process(stacks["triangle"], tmp_path / "run") == 0
    assert sum(n for n, _, _ in checked) > 10          # cluster sizes were measured
    assert all(same and oor for _, same, oor in checked)


@pytest.mark.parametrize("clip", ["backlight", "intruder"])
def test_clipped_levels_are_tracked(stacks, tmp_path, clip):
    """Levels that read one count throughout (a saturated backlight above the bed, or an
    intruder at the camera's black clip) are tracked as well as the unclipped frames:
    every frame, the depth within half a pixel. (The profiles' noise floor,
    ``pose.QUANTIZATION_NOISE_DN``, was added after saturated light painted above the
    bed stopped a run with a division by zero in the kernel; these clips do not reach
    that division, and pass without the floor too.)"""
    src = stacks["triangle"]
    out = tmp_path / "clipped"
    shutil.copytree(src, out)
    frames = tifffile.imread(src / "frames.tif")
    truth = pd.read_csv(src / "truth.csv")
    above = frames[0][:int(SURFACE_ROW) - 5]
    if clip == "backlight":   # the lit background saturates
        frames = np.minimum(frames, np.uint16(np.percentile(above, 80)))
    else:                     # the dark intruder at the black clip
        frames = np.maximum(frames, np.uint16(np.percentile(frames[0], 3)))
    tifffile.imwrite(out / "frames.tif", frames)
    assert _process(out, tmp_path / "run", "--only", "pose,kinematics") == 0
    traj = pd.read_csv(tmp_path / "run" / "trajectory.csv")
    z_true = truth.z_m.to_numpy() - np.interp(0.0, truth.t_s, truth.z_m)
    assert np.isfinite(traj.z_m).mean() > 0.95
    assert np.nanmax(np.abs(traj.z_m.to_numpy() - z_true)) < 0.5 * M_PER_PX


def test_round_nose_has_no_tip_region(stacks, tmp_path):
    out = tmp_path / "circle"
    assert _process(stacks["circle"], out) == 0
    traj = pd.read_csv(out / "trajectory.csv")
    run = json.loads((out / "run.json").read_text())
    assert "F_tip_N" not in traj.columns and "F_z_N" in traj.columns
    assert run["regions"] == ["left", "right"]
    assert any("no tip region" in n for n in run["notes"])
    # where only the round nose's arc is in view, nothing fixes the tilt: it is held
    assert 0 < run["theta_held_frames"] <= np.isfinite(traj.theta_rad).sum()
    # ... and a held tilt is no motion: those frames are left out of the tilt's and the
    # horizontal position's derivatives (empty there), so that the step to the first
    # measured tilt does not read as a spin. Measured on this stack, against the truth:
    # before the impact |omega| 6.43 -> 2.45 rad/s and |vx| 0.106 -> 0.028 m/s at most,
    # over the first 5 ms after it 5.13 -> 0.16 rad/s and 0.085 -> 0.002 m/s
    # (and so are the measured stretches between held frames shorter than the low-pass's
    # period, which have no derivative of their own); the warning counts them
    import re
    said = [w for w in run["warnings"] if "tilt held" in w]
    assert len(said) == 1 and said[0].startswith(f"{run['theta_held_frames']} frames")
    n_out = int(re.search(r"empty on (\d+) frames", said[0]).group(1))
    assert run["theta_held_frames"] <= n_out < 0.2 * len(traj)
    tracked = np.isfinite(traj.theta_rad)
    for col in ("omega_rad_s", "vx_m_s"):
        assert int((tracked & traj[col].isna()).sum()) == n_out, col
    truth = pd.read_csv(stacks["circle"] / "truth.csv")
    for window, omega_max, vx_max in (((-1.0, 0.0), 4.0, 0.05), ((0.0, 0.005), 1.0, 0.01)):
        m = (traj.t_s >= window[0]) & (traj.t_s < window[1]) & traj.omega_rad_s.notna()
        assert np.abs(traj.omega_rad_s[m] - truth.omega_rad_s[m]).max() < omega_max, window
        assert np.abs(traj.vx_m_s[m] - truth.vx_m_s[m]).max() < vx_max, window


def test_only_kinematics_skips_the_image_stages(stacks, tmp_path):
    out = tmp_path / "kin"
    assert _process(stacks["triangle"], out, "--only", "kinematics") == 0
    traj = pd.read_csv(out / "trajectory.csv")
    run = json.loads((out / "run.json").read_text())
    assert list(traj.columns) == SPEC_POSE + SPEC_KIN
    assert run["stages"]["forces"].startswith("skipped: not requested")
    assert run["stages"]["clusters"].startswith("skipped: not requested")
    assert run["stages"]["flatten"].startswith("skipped")
    assert "forces" not in run["timings_s"]


def test_no_calibration_skips_forces_with_the_reason(stacks, tmp_path):
    out = tmp_path / "nocal"
    s = stacks["triangle"]
    assert main(["process", str(s / "frames.tif"), "--scene", str(s / "scene.toml"),
                 "--out", str(out), "--quiet"]) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["stages"]["forces"].startswith("skipped: no calibration")
    assert run["stages"]["clusters"] == "ran"


# --------------------------------------------------------------------------- bad input

def _bad(capsys, argv, out: Path, *, where: str):
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("error: ") and where in err[0]
    assert "Traceback" not in err[0]
    assert not (out / "trajectory.csv").exists() and not (out / "run.json").exists()


def _args(frames, scene, out):
    return ["process", str(frames), "--scene", str(scene), "--out", str(out), "--quiet"]


def test_truncated_tiff(stacks, tmp_path, capsys):
    src = stacks["triangle"] / "frames.tif"
    bad = tmp_path / "truncated.tif"
    with open(src, "rb") as fh:
        bad.write_bytes(fh.read(os.path.getsize(src) // 3))
    _bad(capsys, _args(bad, stacks["triangle"] / "scene.toml", tmp_path / "o"), tmp_path / "o",
         where="truncated.tif")


def test_reports_are_readable_by_others_and_never_half_a_pair(triangle_run, stacks, tmp_path,
                                                              capsys):
    """trajectory.csv and run.json get the user's usual mode (they were 0600), and when one
    of them cannot be written (a folder in its place) neither is replaced."""
    import stat
    from photoimpact.outputs import UMASK
    s = stacks["triangle"]
    out = tmp_path / "o"
    assert _process(s, out, "--only", "kinematics") == 0
    for name in ("trajectory.csv", "run.json"):
        assert stat.S_IMODE(os.stat(out / name).st_mode) == 0o666 & ~UMASK
    before = (out / "trajectory.csv").read_bytes()
    (out / "run.json").unlink()
    (out / "run.json").mkdir()
    code = main(_args(s / "frames.tif", s / "scene.toml", out) + ["--only", "pose"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "run.json" in err[0] and "folder" in err[0]
    assert (out / "trajectory.csv").read_bytes() == before
    assert sorted(p.name for p in out.iterdir()) == ["run.json", "trajectory.csv"]


@pytest.mark.parametrize("cutoff", ["2e9", "1e-9", "inf"])
def test_cutoff_outside_what_the_frame_rate_allows(stacks, tmp_path, capsys, cutoff):
    """At or above half the frame rate, or too low for a well-conditioned design: one
    line naming the option and the scene (it used to end in a traceback)."""
    s = stacks["triangle"]
    _bad(capsys, _args(s / "frames.tif", s / "scene.toml", tmp_path / "o") +
         ["--cutoff-hz", cutoff], tmp_path / "o", where="--cutoff-hz")


def test_folder_of_frames_of_different_sizes(stacks, tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    tifffile.imwrite(folder / "f000.tif", np.zeros((64, 64), np.uint16))
    tifffile.imwrite(folder / "f001.tif", np.zeros((64, 80), np.uint16))
    _bad(capsys, _args(folder, stacks["triangle"] / "scene.toml", tmp_path / "o"),
         tmp_path / "o", where="frames")


@pytest.mark.parametrize("kind", ["nan", "constant", "saturated", "empty_bed"])
def test_frames_without_an_intruder(stacks, tmp_path, capsys, kind):
    """NaN, constant, saturated frames, and a bed the intruder never enters."""
    n = 40
    if kind == "nan":
        frames = np.full((n, HEIGHT_PX, WIDTH_PX), np.nan, np.float32)
    elif kind == "constant":
        frames = np.full((n, HEIGHT_PX, WIDTH_PX), 1000, np.uint16)
    elif kind == "saturated":
        frames = np.full((n, HEIGHT_PX, WIDTH_PX), 4095, np.uint16)
    else:
        first = tifffile.imread(stacks["triangle"] / "frames.tif", key=0)
        frames = np.repeat(first[None], n, axis=0)
        frames[:, : int(SURFACE_ROW) - 2] = np.median(first[: int(SURFACE_ROW) - 2])
    path = tmp_path / f"{kind}.tif"
    tifffile.imwrite(path, frames)
    _bad(capsys, _args(path, stacks["triangle"] / "scene.toml", tmp_path / "o"), tmp_path / "o",
         where=f"{kind}.tif")


def test_intruder_never_reaches_the_bed(stacks, tmp_path, capsys):
    """The first frames only (the intruder still above the surface)."""
    src = stacks["triangle"] / "frames.tif"
    frames = tifffile.imread(src, key=range(0, 8))
    path = tmp_path / "early.tif"
    tifffile.imwrite(path, frames)
    _bad(capsys, _args(path, stacks["triangle"] / "scene.toml", tmp_path / "o"), tmp_path / "o",
         where="early.tif")


def test_scene_that_does_not_fit_the_stack(stacks, tmp_path, capsys):
    scene = load_scene(stacks["triangle"] / "scene.toml")
    d = scene.to_dict()
    d["camera"]["m_per_px"] = 2.0e-4          # the intruder would be 480 px wide
    wide = tmp_path / "wide.toml"
    from photoimpact.scene import scene_from_dict
    wide.write_text(dumps_scene(scene_from_dict(d)))
    _bad(capsys, _args(stacks["triangle"] / "frames.tif", wide, tmp_path / "o"),
         tmp_path / "o", where="wide.toml")
    d = scene.to_dict()
    d["bed"]["surface_row"] = 5000.0
    low = tmp_path / "low.toml"
    low.write_text(dumps_scene(scene_from_dict(d)))
    _bad(capsys, _args(stacks["triangle"] / "frames.tif", low, tmp_path / "o"), tmp_path / "o",
         where="low.toml")


def test_output_folder_that_cannot_be_written(stacks, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    out = blocker / "out"
    _bad(capsys, _args(stacks["triangle"] / "frames.tif", stacks["triangle"] / "scene.toml",
                       out), out, where=str(blocker))


def test_windows_of_rows_change_nothing(stacks, tmp_path, monkeypatch):
    """Frames read as windows of rows around the intruder (``FrameStack.read_rows``) give
    the report of whole frames byte for byte, and so does a chunk tracked again from whole
    frames after its poses left the window."""
    from photoimpact import frames as frames_mod
    from photoimpact import process as process_mod
    from photoimpact.stages import pose as pose_stage

    windows = []
    read_rows = frames_mod._MappedStack.read_rows

    def counted(self, start, stop, rows, out):
        windows.append(rows.stop - rows.start)
        return read_rows(self, start, stop, rows, out)

    monkeypatch.setattr(frames_mod._MappedStack, "read_rows", counted)
    a = stacks["triangle"]
    assert _process(a, tmp_path / "windows") == 0
    # both passes read windows, and a window leaves out a good part of the frame
    assert len(windows) >= 4 and max(windows) < 0.8 * HEIGHT_PX
    monkeypatch.setattr(pose_stage.PoseTracker, "within_rows", lambda *a: False)
    assert _process(a, tmp_path / "strayed") == 0
    monkeypatch.setattr(pose_stage.PoseTracker, "rows_needed", lambda *a: None)
    monkeypatch.setattr(process_mod._RegionMeasure, "rows_needed", lambda *a: None)
    n_windows = len(windows)
    assert _process(a, tmp_path / "whole") == 0
    assert len(windows) == n_windows
    whole = (tmp_path / "whole" / "trajectory.csv").read_bytes()
    assert (tmp_path / "windows" / "trajectory.csv").read_bytes() == whole
    assert (tmp_path / "strayed" / "trajectory.csv").read_bytes() == whole


def test_many_stacks_on_a_pool_match_the_serial_run(stacks, tmp_path):
    """Two stacks with two workers give byte-identical reports to one-by-one runs; a re-run
    skips both; a failing stack does not stop the other."""
    a, b = stacks["triangle"], stacks["triangle"]
    copy = tmp_path / "copy"
    shutil.copytree(b, copy)
    args = ["process", str(a / "frames.tif"), str(copy / "frames.tif"), "--scene",
            str(a / "scene.toml"), "--calibration", str(a / "calibration.toml"), "--quiet"]
    assert main(args + ["--out", str(tmp_path / "pool"), "--workers", "2"]) == 0
    assert main(args + ["--out", str(tmp_path / "serial"), "--workers", "1"]) == 0
    pool = sorted((tmp_path / "pool").glob("*/trajectory.csv"))
    serial = sorted((tmp_path / "serial").glob("*/trajectory.csv"))
    assert len(pool) == 2 and [p.read_bytes() for p in pool] == [s.read_bytes() for s in serial]
    stamp = [p.stat().st_mtime_ns for p in pool]
    assert main(args + ["--out", str(tmp_path / "pool")]) == 0
    assert [p.stat().st_mtime_ns for p in pool] == stamp        # up to date: skipped
    broken = tmp_path / "broken.tif"
    broken.write_bytes(b"not a tiff")
    code = main(["process", str(broken), str(a / "frames.tif"), "--scene", str(a / "scene.toml"),
                 "--calibration", str(a / "calibration.toml"), "--out", str(tmp_path / "mixed"),
                 "--quiet", "--workers", "1"])
    assert code == 2
    assert (tmp_path / "mixed" / "frames" / "trajectory.csv").exists()


@pytest.mark.parametrize("first,last,workers", [(0, 10, 2), (100, 2780, 2), (7, 5000, 3),
                                                (100, 2780, 1), (5, 5, 2)])
def test_region_pieces_cover_the_range_and_shrink_at_the_end(first, last, workers):
    """The force pass's pieces tile [first, last) in order, none longer than a chunk, and
    with several workers the last ones shrink (to no fewer than MIN_TAIL_FRAMES but the
    very last)."""
    from photoimpact.process import MIN_TAIL_FRAMES, region_pieces
    pieces = region_pieces(first, last, 256, workers)
    assert [a for a, _ in pieces] == ([first] if pieces else []) + [b for _, b in pieces[:-1]]
    assert (pieces[-1][1] if pieces else first) == last and bool(pieces) == (last > first)
    sizes = [b - a for a, b in pieces]
    assert all(0 < s <= 256 for s in sizes)
    assert all(s >= MIN_TAIL_FRAMES for s in sizes[:-1])
    assert sizes == sorted(sizes, reverse=True)
    if workers > 1 and last - first > 1000:
        assert sizes[-2] < sizes[0] / 2


def test_help_states_the_default_chunk():
    """The CLI keeps numpy and the kernels out of ``--help``, so its help text states the
    default chunk as a literal: it must be the driver's."""
    import argparse

    from photoimpact.commands.process import add_arguments
    from photoimpact.process import DEFAULT_CHUNK_FRAMES

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    text = next(a.help for a in parser._actions if "--chunk-frames" in a.option_strings)
    assert f"(default {DEFAULT_CHUNK_FRAMES})" in text


def test_console_script_writes_what_main_writes_and_exits_with_its_status(stacks, tmp_path):
    """The console script (``cli.console_main``: ``main``, then the objects left alive
    frozen for a quick exit) writes the same report as ``main`` and passes its exit
    status on: 0 for a run, 2 with one line for bad input."""
    import subprocess
    import sys

    stack = stacks["circle"]
    args = [str(stack / "frames.tif"), "--scene", str(stack / "scene.toml"), "--calibration",
            str(stack / "calibration.toml"), "--quiet"]
    assert main(["process", *args, "--out", str(tmp_path / "main")]) == 0
    script = [sys.executable, "-c", "import sys; from photoimpact.cli import console_main; "
              "sys.exit(console_main())", "process"]
    done = subprocess.run(script + args + ["--out", str(tmp_path / "script")],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert ((tmp_path / "script" / "trajectory.csv").read_bytes()
            == (tmp_path / "main" / "trajectory.csv").read_bytes())
    bad = subprocess.run(script + [str(tmp_path / "missing.tif"), "--scene",
                                   str(stack / "scene.toml"), "--out", str(tmp_path / "bad")],
                         capture_output=True, text=True)
    assert bad.returncode == 2
    assert len(bad.stderr.strip().splitlines()) == 1 and "missing.tif" in bad.stderr
