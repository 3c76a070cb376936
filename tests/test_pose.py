"""Pose tracking, impact and stop (stage 3) against the synthetic world's truth.

Accuracy is measured on stacks from ``photoimpact.synth`` (the synth driver's
``truth.csv`` for whole impacts; the renderer itself for poses chosen by the test:
strong tilts, bright intruders, frames where the intruder leaves the view or is
absent). Small stacks (128 x 256 px at 1 mm/px, 10 kHz) keep the module fast; the
realistic 256 x 584 px, 40 kHz figures come from ``benchmarks/bench_pose.py``.
At 1 mm/px a grain is only 4-6 px across, so the bed's texture next to the
intruder's edge is harder than at the paper's 0.5 mm/px.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pandas as pd
import pytest

from photoimpact.errors import InputError
from photoimpact.frames import open_frames
from photoimpact.geometry import IntruderGeometry
from photoimpact.scene import load_scene
from photoimpact.stages.flatten import estimate_background
from photoimpact.stages.pose import (THETA_HOLD_DEFAULT_RAD, THETA_HOLD_SIGMA_RAD, PoseTrack,
                                     PoseTracker, find_impact, find_stop, fit_impact,
                                     outline_probes, track_pose)
from photoimpact.synth.bed import make_packing
from photoimpact.synth.driver import scene_with_overrides, synthesize
from photoimpact.synth.render import Optics, Renderer

M_PER_PX = 1.0e-3
FPS = 1.0e4
HEIGHT, WIDTH = 256, 128
SURFACE_ROW = 60.0

#: Stated tolerances on the small stacks (the issue's targets are 0.1 px and 0.05 deg
#: at 0.5 mm/px; the benchmark shows them there).
RMS_PX = 0.05
RMS_THETA_DEG = 0.03
MAX_PX = 0.3
POSES_RMS_PX = 0.1
POSES_RMS_THETA_DEG = 0.05


def _scene(repo_root, name="triangle_s1.5", appearance=None):
    sc = scene_with_overrides(load_scene(repo_root / "pipelines" / f"{name}.toml"), fps=FPS,
                              m_per_px=M_PER_PX, surface_row=SURFACE_ROW)
    if appearance is not None:
        sc = dataclasses.replace(sc, intruder=dataclasses.replace(sc.intruder,
                                                                  appearance=appearance))
    return sc


def _synth(tmp_path_factory, repo_root, name, appearance=None, v0=3.0, duration_s=None,
           seed=1):
    sc = _scene(repo_root, name, appearance)
    out = tmp_path_factory.mktemp(f"synth_{name}_{appearance}")
    synthesize(sc, v0, seed, out, height_px=HEIGHT, width_px=WIDTH, duration_s=duration_s,
               progress=False)
    scene = load_scene(out / "scene.toml")
    truth = pd.read_csv(out / "truth.csv")
    world = json.loads((out / "world.json").read_text())
    frames = open_frames(out / "frames.tif")[:]
    pre = int((truth.t_s < 0).sum())
    bg = estimate_background(frames[:pre], surface_row=scene.bed.surface_row,
                             appearance=scene.intruder.appearance)
    return dict(scene=scene, truth=truth, world=world, frames=frames, background=bg,
                geom=IntruderGeometry(scene.intruder), path=out)


@pytest.fixture(scope="module")
def dark_run(tmp_path_factory, repo_root):
    """A whole impact of the paper's s = 1.5 intruder at 3 m/s, tracked with the
    pre-impact background."""
    run = _synth(tmp_path_factory, repo_root, "triangle_s1.5")
    sc = run["scene"]
    run["track"] = track_pose(open_frames(run["path"] / "frames.tif"), run["geom"],
                              sc.camera.m_per_px, sc.intruder.appearance,
                              background=run["background"], fps=sc.camera.fps)
    return run


def _errors(track: PoseTrack, truth: pd.DataFrame):
    eu = track.u_px - truth.u_com_px.to_numpy()
    er = track.r_px - truth.r_com_px.to_numpy()
    et = np.degrees(track.theta_rad - truth.theta_rad.to_numpy())
    return eu, er, et


def _rms(a):
    return float(np.sqrt(np.nanmean(np.square(a))))


def _out_of_frame(geom, u, r, theta):
    """True where part of the outline at the true pose lies outside the frame."""
    out = []
    for uk, rk, tk in zip(u, r, theta):
        v = geom.outline(tk, (uk * M_PER_PX, rk * M_PER_PX)) / M_PER_PX
        out.append(v[:, 0].min() < -0.5 or v[:, 0].max() > WIDTH - 0.5
                   or v[:, 1].min() < -0.5 or v[:, 1].max() > HEIGHT - 0.5)
    return np.array(out)


# ---------------------------------------------------------------------------
# whole synthetic impacts

def test_dark_intruder_subpixel_over_the_whole_impact(dark_run):
    track, truth = dark_run["track"], dark_run["truth"]
    assert track.visible.all()
    eu, er, et = _errors(track, truth)
    assert _rms(eu) <= RMS_PX and _rms(er) <= RMS_PX, (_rms(eu), _rms(er))
    assert _rms(et) <= RMS_THETA_DEG, _rms(et)
    assert np.nanmax(np.abs(eu)) <= MAX_PX and np.nanmax(np.abs(er)) <= MAX_PX
    # the tail's top is above the frame until the intruder is ~60 px deep: flagged
    out = _out_of_frame(dark_run["geom"], truth.u_com_px, truth.r_com_px, truth.theta_rad)
    assert out.any() and (~out).any()
    assert np.mean(track.partly_out == out) > 0.99   # (a corner within ~0.01 px of the edge)
    # the fit's own error estimate is of the right size (texture makes it optimistic)
    assert np.nanmedian(track.sigma_r_px) < 0.05 and np.nanmedian(track.residual) < 0.2


def test_tracking_without_background_normalises_locally(dark_run):
    sc = dark_run["scene"]
    track = track_pose(dark_run["frames"][::3], dark_run["geom"], sc.camera.m_per_px,
                       sc.intruder.appearance, fps=sc.camera.fps / 3)
    eu, er, et = _errors(track, dark_run["truth"].iloc[::3].reset_index(drop=True))
    assert track.visible.all()
    assert _rms(eu) <= 2 * RMS_PX and _rms(er) <= 2 * RMS_PX, (_rms(eu), _rms(er))
    assert _rms(et) <= 2 * RMS_THETA_DEG


def test_chunked_streaming_gives_the_same_track(dark_run):
    sc = dark_run["scene"]
    frames = dark_run["frames"][:300]
    whole = dark_run["track"][:300]
    tracker = PoseTracker(dark_run["geom"], sc.camera.m_per_px, sc.intruder.appearance,
                          background=dark_run["background"], fps=sc.camera.fps)
    parts = [tracker.update(frames[s:s + 97], s) for s in range(0, 300, 97)]
    streamed = PoseTrack.concatenate(parts)
    # the fit converges to a few thousandths of a pixel from any starting point
    np.testing.assert_allclose(streamed.r_px, whole.r_px, atol=0.01)
    np.testing.assert_allclose(streamed.u_px, whole.u_px, atol=0.01)
    np.testing.assert_array_equal(streamed.visible, whole.visible)


def test_impact_instant_and_speed_from_the_free_fall(dark_run):
    sc, truth = dark_run["scene"], dark_run["truth"]
    fit = fit_impact(dark_run["track"], dark_run["geom"], sc.camera.m_per_px,
                     sc.bed.surface_row, sc.camera.fps, gravity_m_s2=sc.bed.gravity_m_s2)
    true_frame = float(np.interp(0.0, truth.t_s, truth.frame))
    assert abs(fit.frame - true_frame) <= 0.2          # a small fraction of a frame
    v0 = fit.v0_px_per_frame * sc.camera.m_per_px * sc.camera.fps
    assert v0 == pytest.approx(dark_run["world"]["v0_m_s"], rel=0.005)
    frame, t_s = find_impact(dark_run["track"], dark_run["geom"], sc.camera.m_per_px,
                             sc.bed.surface_row, sc.camera.fps)
    assert frame == fit.frame
    np.testing.assert_allclose(t_s, truth.t_s, atol=0.2 / sc.camera.fps)


def test_stop_when_the_intruder_comes_to_rest(dark_run):
    sc = dark_run["scene"]
    frame, _ = find_impact(dark_run["track"], dark_run["geom"], sc.camera.m_per_px,
                           sc.bed.surface_row, sc.camera.fps)
    stop_frame, t_stop = find_stop(dark_run["track"], frame, sc.camera.fps)
    true_stop = dark_run["world"]["trajectory"]["t_stop_s"]
    assert t_stop == pytest.approx(true_stop, abs=0.5e-3)
    assert stop_frame == pytest.approx(frame + t_stop * sc.camera.fps)
    # cut the recording before the rest: no stop
    cut = int(frame + (true_stop - 2e-3) * sc.camera.fps)
    assert all(math.isnan(v) for v in find_stop(dark_run["track"][:cut], frame, sc.camera.fps))


def test_bright_intruder(tmp_path_factory, repo_root):
    run = _synth(tmp_path_factory, repo_root, "triangle_s1.5", appearance="bright",
                 v0=2.5, duration_s=0.012, seed=3)
    sc = run["scene"]
    track = track_pose(run["frames"], run["geom"], sc.camera.m_per_px, "bright",
                       background=run["background"], fps=sc.camera.fps)
    assert track.visible.all()
    eu, er, et = _errors(track, run["truth"])
    assert _rms(eu) <= POSES_RMS_PX and _rms(er) <= POSES_RMS_PX, (_rms(eu), _rms(er))
    assert _rms(et) <= POSES_RMS_THETA_DEG
    frame, _ = find_impact(track, run["geom"], sc.camera.m_per_px, sc.bed.surface_row,
                           sc.camera.fps)
    assert frame == pytest.approx(float(np.interp(0.0, run["truth"].t_s, run["truth"].frame)),
                                  abs=0.3)


# ---------------------------------------------------------------------------
# the bed surface line at the study's camera (1 mm/px, 20 kHz)

STUDY_M_PER_PX = 1.0e-3
STUDY_FPS = 2.0e4
STUDY_WIDTH = 128


def _rendered_run(out, sc, v0, seed, *, height, width, duration_s, n_background):
    """Render an impact of scene ``sc`` into ``out``, estimate its background from the
    opening ``n_background`` frames (as the driver does) and track it: the scene as
    rendered, the truth, the geometry, the track and the impact fit."""
    synthesize(sc, v0, seed, out, height_px=height, width_px=width, duration_s=duration_s,
               progress=False)
    scene = load_scene(out / "scene.toml")
    truth = pd.read_csv(out / "truth.csv")
    frames = open_frames(out / "frames.tif")[:]
    bg = estimate_background(frames[:n_background], surface_row=scene.bed.surface_row,
                             appearance=scene.intruder.appearance)
    geom = IntruderGeometry(scene.intruder)
    mpp, fps = scene.camera.m_per_px, scene.camera.fps
    track = track_pose(frames, geom, mpp, scene.intruder.appearance, background=bg, fps=fps,
                       surface_row=scene.bed.surface_row)
    fit = fit_impact(track, geom, mpp, scene.bed.surface_row, fps,
                     gravity_m_s2=scene.bed.gravity_m_s2)
    return dict(scene=scene, truth=truth, geom=geom, track=track, fit=fit, v0=v0,
                n_frames=len(frames))


def _study_run(tmp_path_factory, repo_root, name, v0, surface_row, height, duration_s):
    """A short impact at the study's camera, its background estimated the way the
    driver does it: from the opening frames, which here run well past the impact (so
    the static scene shows the intruder just above and below the surface)."""
    sc = scene_with_overrides(load_scene(repo_root / "pipelines" / f"{name}.toml"),
                              fps=STUDY_FPS, m_per_px=STUDY_M_PER_PX, surface_row=surface_row)
    return _rendered_run(tmp_path_factory.mktemp(f"study_{name}"), sc, v0, 1, height=height,
                         width=STUDY_WIDTH, duration_s=duration_s, n_background=201)


def test_flat_bottom_through_the_bed_surface_line(tmp_path_factory, repo_root):
    """The s = 0 nose's flat bottom crosses the surface line, an edge parallel to it:
    a pose on every frame, sub-pixel, and the impact and speed from the free fall."""
    run = _study_run(tmp_path_factory, repo_root, "triangle_s0", 3.0, 110.0, 200, 0.005)
    track, truth, sc = run["track"], run["truth"], run["scene"]
    eu, er, et = _errors(track, truth)
    assert (~track.visible).sum() <= 2                 # (before: ~20 frames lost)
    assert _rms(er) <= 0.05 and np.nanmax(np.abs(er)) <= 0.15, (_rms(er), np.nanmax(np.abs(er)))
    assert _rms(eu) <= 0.05 and _rms(et) <= 0.05
    # while the bottom lies on the line its depth is held at the prediction, with an
    # uncertainty that covers the error
    held = track.r_held
    assert held.any() and not held[:30].any()
    assert np.all(np.abs(er[held]) <= 3.0 * track.sigma_r_px[held])
    true_frame = float(np.interp(0.0, truth.t_s, truth.frame))
    assert run["fit"].frame == pytest.approx(true_frame, abs=0.1)   # (before: 3 frames late)
    v0 = run["fit"].v0_px_per_frame * STUDY_M_PER_PX * STUDY_FPS
    assert v0 == pytest.approx(run["v0"], rel=0.005)
    assert track.partly_out[:50].all()                 # the tail's top is above the frame


def test_round_nose_with_only_its_arc_in_view(tmp_path_factory, repo_root):
    """With the surface near the top of the frame only the circular nose's arc shows
    before impact: its tilt is held, u and r follow from the arc, and the impact fit
    gets its free-fall frames."""
    run = _study_run(tmp_path_factory, repo_root, "circle", 6.0, 50.0, 200, 0.003)
    track, truth, geom = run["track"], run["truth"], run["geom"]
    eu, er, et = _errors(track, truth)
    pre = truth.t_s.to_numpy() < 0
    assert track.visible[pre].sum() >= pre.sum() - 2   # (before: none until the bed)
    held = track.theta_held & track.visible
    assert held[pre].sum() >= 0.5 * pre.sum() and track.partly_out[held].all()
    np.testing.assert_allclose(track.theta_rad[held][:5], THETA_HOLD_DEFAULT_RAD)
    np.testing.assert_allclose(track.sigma_theta_rad[held], THETA_HOLD_SIGMA_RAD)
    # the arc fixes the circle's centre: r to a small fraction of a pixel, u within
    # its stated uncertainty (the lever from the centre to the centre of mass times
    # the tilt's)
    assert _rms(er[held]) <= 0.05
    lever_px = abs(geom.junction_body[1]) / STUDY_M_PER_PX
    np.testing.assert_allclose(track.sigma_u_px[held], lever_px * THETA_HOLD_SIGMA_RAD,
                               rtol=0.1)
    assert np.all(np.abs(eu[held]) <= 2.0 * track.sigma_u_px[held])
    # frames with the tail's sides in view measure the tilt again
    seen = track.visible & ~track.theta_held
    assert seen.any() and _rms(et[seen]) <= 0.1
    true_frame = float(np.interp(0.0, truth.t_s, truth.frame))
    assert run["fit"].frame == pytest.approx(true_frame, abs=0.1)
    assert run["fit"].n_fit >= 20
    v0 = run["fit"].v0_px_per_frame * STUDY_M_PER_PX * STUDY_FPS
    assert v0 == pytest.approx(run["v0"], rel=0.005)


def test_held_tilt_keeps_no_trend(tmp_path, repo_root):
    """A circular nose entering the paper's camera (256 x 584 px, 0.5 mm/px, 40 kHz)
    with its tail above the frame: its first detection holds the tilt at
    THETA_HOLD_DEFAULT_RAD, the next frames measure it. A prediction that drew its
    line through the held tilt turned the held tilt on by 0.6 deg a frame (65 deg at
    frame 100; the run's v0 read 7.04 m/s for 2.5 and every depth was 19 px off, the
    paper-scale study's circle f(z) 12-45 % high near the surface). A held tilt must
    stay within twice its stated uncertainty, a measured one within 0.5 deg, and the
    impact speed within 0.5 %."""
    v0 = 2.5
    run = _rendered_run(tmp_path, load_scene(repo_root / "pipelines" / "circle.toml"), v0, 1071,
                        height=584, width=256, duration_s=0.003, n_background=201)
    track, truth, sc = run["track"], run["truth"], run["scene"]
    eu, er, et = _errors(track, truth)
    assert track.visible.sum() >= run["n_frames"] - 2
    assert track.partly_out[:50].all()
    vis = track.visible
    held = vis & track.theta_held
    assert np.all(np.abs(np.radians(et[held])) <= 2.0 * track.sigma_theta_rad[held])
    seen = vis & ~track.theta_held
    # measured: 0.34 deg worst, 0.10 deg RMS (the old prediction: 65 deg worst)
    assert np.abs(et[seen]).max() <= 0.5
    assert seen.sum() >= 0.9 * vis.sum() and _rms(et[seen]) <= 0.2
    assert _rms(er[vis]) <= 0.1 and _rms(eu[vis]) <= 0.2
    assert run["fit"].v0_px_per_frame * sc.camera.m_per_px * sc.camera.fps == \
        pytest.approx(v0, rel=0.005)


def test_flat_bottom_entering_over_loaded_grains(tmp_path, repo_root):
    """A flat nose 1.5-3 px into the bed (frames 10-19 after impact, paper's camera):
    its bottom's probes alone fix the depth, and the grains under it are loaded. A
    two-level estimate next to a bright loaded grain used to weigh as its apparent
    contrast (up to ~15x a clean probe's), so that two such probes carried the depth
    0.77 px deep with a stated 0.013 px (the knot fit at impact then read vz 3.26 m/s
    for 3.00). Capped at the unloaded scene's contrast, the depth stayed within 0.2 px
    (0.13 px, 3.5 of its stated errors): the loaded grains' fringes ramp up across the
    profile's outer samples (~200 counts a pixel), which the two-level estimate takes
    for the level at the edge (+0.3-0.5 px a probe). With that ramp's bias in each
    such probe's variance (pose.OUTSIDE_RAMP_BIAS) the depth must stay within 0.08 px
    and 3 of its stated errors (measured: 0.055 px, 2.65)."""
    run = _rendered_run(tmp_path, load_scene(repo_root / "pipelines" / "triangle_s0.toml"),
                        3.0, 1002, height=584, width=256, duration_s=0.006, n_background=32)
    track = run["track"]
    world = json.loads((tmp_path / "world.json").read_text())
    _, er, _ = _errors(track, run["truth"])
    k = int(world["frame"]["impact_frame"])
    entry = slice(k, k + 40)
    assert track.visible[entry].all()
    assert np.abs(er[entry]).max() <= 0.08
    assert np.all(np.abs(er[entry]) <= 3.0 * track.sigma_r_px[entry])


def test_flat_bottom_through_the_grain_layers(tmp_path, repo_root):
    """A flat nose 3-50 px into the bed at the default study's camera (0.75 mm/px, ~7 px
    a grain): beyond its bottom the bed changes within the blur at every grain edge,
    and the packing is layered under the flat surface, so the bias of a model that
    takes the scene as constant across the edge came back with every layer. The
    static model's first-order term in the scene's slope takes it out: on the default
    study's four flat-nose runs the depth error's RMS about its mean went from
    0.020-0.023 to 0.013-0.014 px; this run must stay below 0.017 px. Its first 3 px
    (the bottom just under the surface line, whose top layer of curved grain tops and
    gaps is darker than the bed below it) must stay within 0.07 px: the line model
    took one level for the whole bed beyond the edge (measured: 0.104 px; with each
    sample's own level from the static scene, and probes whose trial edge is on the
    line left out, 0.044 px)."""
    sc = scene_with_overrides(load_scene(repo_root / "pipelines" / "triangle_s0.toml"),
                              fps=2.0e4, m_per_px=7.5e-4, surface_row=100.0)
    run = _rendered_run(tmp_path, sc, 4.0, 2, height=420, width=176, duration_s=0.02,
                        n_background=201)
    _, er, _ = _errors(run["track"], run["truth"])
    depth_px = run["truth"].z_m.to_numpy() / 7.5e-4
    deep = (depth_px > 3.0) & (depth_px < 50.0)
    assert deep.sum() > 100
    spread = float(np.sqrt(np.nanmean((er[deep] - np.nanmean(er[deep])) ** 2)))
    assert spread <= 0.017, spread
    entry = (depth_px > 0.0) & (depth_px < 3.0)
    assert entry.sum() >= 5 and np.nanmax(np.abs(er[entry])) <= 0.07


# ---------------------------------------------------------------------------
# poses chosen by the test, drawn by the synthetic renderer

def _render(geom, poses, appearance, *, seed=0, velocity_px=(0.0, 0.3), chains=6,
            absent=()):
    """Frames of the synthetic camera with the intruder at ``poses`` (u, r, theta),
    motion-blurred over a frame by ``velocity_px``, with ``chains`` loaded grains
    touching the nose and no intruder in the frames listed in ``absent``."""
    rng = np.random.default_rng(seed)
    packing = make_packing(WIDTH, HEIGHT, SURFACE_ROW, M_PER_PX, rng)
    renderer = Renderer(HEIGHT, WIDTH, packing, SURFACE_ROW, Optics.for_scale(M_PER_PX),
                        appearance, seed=seed)
    dense = outline_probes(geom, M_PER_PX, point_spacing_px=1.0)
    frames = []
    for k, (u, r, th) in enumerate(poses):
        if k in absent:
            frames.append(renderer.render([], np.zeros(0, int), np.zeros(0), np.zeros(0), rng))
            continue
        subs = [geom.outline(th, ((u + d * velocity_px[0]) * M_PER_PX,
                                  (r + d * velocity_px[1]) * M_PER_PX)) / M_PER_PX
                for d in (-0.375, -0.125, 0.125, 0.375)]
        c, s = math.cos(th), math.sin(th)
        pts = dense.points @ np.array([[c, -s], [s, c]]) + (u, r)
        gap = np.min(np.hypot(*(packing.centers_px[:, None, :] - pts[None]).transpose(2, 0, 1)),
                     axis=1) - packing.radii_px
        from matplotlib.path import Path
        inside = Path(subs[1]).contains_points(packing.centers_px)
        touching = np.flatnonzero(~inside & (gap < 1.0) & (packing.centers_px[:, 1] > SURFACE_ROW))
        idx = rng.choice(touching, size=min(chains, len(touching)), replace=False)
        angle = np.arctan2(packing.centers_px[idx, 1] - r, packing.centers_px[idx, 0] - u)
        frames.append(renderer.render(subs, idx, rng.uniform(0.5, 4.0, len(idx)), angle, rng))
    return np.array(frames), renderer


def _background_of(renderer, frames_pre):
    return estimate_background(frames_pre, surface_row=SURFACE_ROW)


@pytest.mark.parametrize("appearance,theta_deg", [("dark", 30.0), ("bright", -30.0),
                                                  ("dark", -12.0)])
def test_tilted_intruders(paper_triangle, appearance, theta_deg):
    geom = paper_triangle(1.5)
    n = 16
    th = np.radians(theta_deg) * np.linspace(0.9, 1.0, n)
    low = np.array([geom.lowest_depth_m(t) for t in th]) / M_PER_PX
    # nose from 10 px above to 40 px into the bed
    r = SURFACE_ROW - low + np.linspace(-10, 40, n)
    u = 64.2 + np.linspace(0, 2, n)
    poses = np.stack([u, r, th], axis=1)
    frames, rend = _render(geom, poses, appearance, seed=int(abs(theta_deg)),
                           velocity_px=(0.13, 3.3))
    empty, _ = _render(geom, poses[:6], appearance, seed=int(abs(theta_deg)), absent=range(6))
    track = track_pose(frames, geom, M_PER_PX, appearance,
                       background=_background_of(rend, empty), fps=FPS / 10)
    assert track.visible.all()
    assert _rms(track.u_px - u) <= POSES_RMS_PX and _rms(track.r_px - r) <= POSES_RMS_PX
    assert _rms(np.degrees(track.theta_rad - th)) <= POSES_RMS_THETA_DEG


def test_partly_out_flagged_and_absent_frames_nan(paper_triangle):
    geom = paper_triangle(1.0)
    n = 24
    w2 = 0.5 * geom.width_m / M_PER_PX
    # frames 0-3 absent; then the intruder deep in the bed drifts out to the right
    # edge; the frame is tall enough for the whole intruder at r = 140
    u = np.concatenate([np.full(4, 64.0), np.linspace(64.0, 128 - w2 + 25, n - 4)])
    r = np.full(n, 140.0)
    th = np.full(n, 0.05)
    poses = np.stack([u, r, th], axis=1)
    frames, rend = _render(geom, poses, "dark", seed=5, velocity_px=(1.4, 0.0),
                           absent=range(4))
    bg = _background_of(rend, frames[:4])
    track = track_pose(frames, geom, M_PER_PX, "dark", background=bg, fps=FPS / 10)
    assert not track.visible[:4].any() and np.isnan(track.u_px[:4]).all()
    assert np.isnan(track.theta_rad[:4]).all() and not track.partly_out[:4].any()
    seen = np.arange(4, n)
    out_true = _out_of_frame(geom, u[seen], r[seen], th[seen])
    assert out_true.any() and (~out_true).any()
    np.testing.assert_array_equal(track.partly_out[seen], out_true)
    ok = track.visible[seen]
    assert ok.sum() >= len(seen) - 2          # fixed from the visible part of the outline
    assert _rms((track.u_px - u)[seen][ok]) <= POSES_RMS_PX
    assert _rms((track.r_px - r)[seen][ok]) <= POSES_RMS_PX


def test_elliptical_nose(paper_ellipse):
    geom = paper_ellipse(0.0965)
    n = 12
    th = np.full(n, math.radians(8.0))
    r = SURFACE_ROW - geom.lowest_depth_m(th[0]) / M_PER_PX + np.linspace(5, 40, n)
    u = np.full(n, 63.7)
    frames, rend = _render(geom, np.stack([u, r, th], 1), "dark", seed=7,
                           velocity_px=(0.0, 3.0))
    empty, _ = _render(geom, np.zeros((5, 3)), "dark", seed=7, absent=range(5))
    track = track_pose(frames, geom, M_PER_PX, "dark", background=_background_of(rend, empty),
                       fps=FPS / 10)
    assert track.visible.all()
    assert _rms(track.u_px - u) <= POSES_RMS_PX and _rms(track.r_px - r) <= POSES_RMS_PX
    assert _rms(np.degrees(track.theta_rad - th)) <= POSES_RMS_THETA_DEG


# ---------------------------------------------------------------------------
# impact and stop on tracks of known motion

def _track_of(r, u=None, theta=None):
    n = len(r)
    t = PoseTrack.empty(n)
    t.r_px[:] = r
    t.u_px[:] = 64.0 if u is None else u
    t.theta_rad[:] = 0.0 if theta is None else theta
    t.visible[:] = np.isfinite(t.r_px)
    return t


def test_impact_interpolated_between_frames(paper_triangle):
    geom = paper_triangle(1.5)
    low = geom.lowest_depth_m(0.0) / M_PER_PX
    g_px = 9.81 / (M_PER_PX * FPS ** 2)
    rng = np.random.default_rng(0)
    for true_frame in (20.0, 20.37, 20.81):
        k = np.arange(60.0)
        # free fall at 0.3 px/frame, then a hard stop of the lowest point in the bed
        lowest = SURFACE_ROW + 0.3 * (k - true_frame) + 0.5 * g_px * (k - true_frame) ** 2
        lowest = np.where(k > true_frame, SURFACE_ROW + 0.1 * (k - true_frame), lowest)
        track = _track_of(lowest - low + rng.normal(0, 0.01, len(k)))
        frame, t_s = find_impact(track, geom, M_PER_PX, SURFACE_ROW, FPS)
        assert frame == pytest.approx(true_frame, abs=0.1)
        np.testing.assert_allclose(t_s, (k - frame) / FPS)


def test_stop_of_a_constant_deceleration_track():
    fps = 4.0e4
    k = np.arange(3000.0)
    stop = 1733.4
    a = 2.0e-5                                     # px/frame^2
    r = np.where(k < stop, -0.5 * a * (stop - k) ** 2, 0.0) + 200.0
    rng = np.random.default_rng(1)
    track = _track_of(r + rng.normal(0, 0.005, len(k)), u=64 + rng.normal(0, 0.005, len(k)))
    stop_frame, t_stop = find_stop(track, 100.0, fps)
    assert stop_frame == pytest.approx(stop, abs=15)            # 0.4 ms at 40 kHz
    assert t_stop == pytest.approx((stop - 100.0) / fps, abs=15 / fps)
    moving = _track_of(200.0 + 0.01 * k)
    assert all(math.isnan(v) for v in find_stop(moving, 100.0, fps))


def test_bad_stacks_raise_input_error(paper_triangle):
    geom = paper_triangle(1.5)
    low = geom.lowest_depth_m(0.0) / M_PER_PX
    with pytest.raises(InputError, match="not found in any frame"):
        find_impact(PoseTrack.empty(50), geom, M_PER_PX, SURFACE_ROW, FPS)
    above = _track_of(SURFACE_ROW - low - 20 + 0.1 * np.arange(50))
    with pytest.raises(InputError, match="never reaches the bed"):
        find_impact(above, geom, M_PER_PX, SURFACE_ROW, FPS)
    inside = _track_of(SURFACE_ROW - low + 5 + 0.1 * np.arange(50))
    with pytest.raises(InputError, match="already in the bed"):
        find_impact(inside, geom, M_PER_PX, SURFACE_ROW, FPS)
    for exc in (InputError,):
        try:
            find_impact(above, geom, M_PER_PX, SURFACE_ROW, FPS, source="x.tif")
        except exc as e:
            assert "\n" not in str(e) and str(e).startswith("x.tif: ")


def test_stack_where_the_intruder_never_appears(paper_triangle):
    geom = paper_triangle(1.5)
    frames, _ = _render(geom, np.zeros((8, 3)), "dark", seed=2, absent=range(8))
    track = track_pose(frames, geom, M_PER_PX, "dark", fps=FPS)
    assert not track.visible.any() and np.isnan(track.r_px).all()
    with pytest.raises(InputError, match="not found"):
        find_impact(track, geom, M_PER_PX, SURFACE_ROW, FPS, source="empty.tif")


def test_the_step_kernel_compiles_once_whatever_the_frames_layout(dark_run):
    # a writable array, a read-only one and a strided window are handed to the compiled
    # kernel as the same array type: a fresh install compiles it once per frame dtype
    from photoimpact.stages import pose as pose_mod
    sc = dark_run["scene"]
    frames = np.array(dark_run["frames"][:60])
    read_only = frames.view()
    read_only.flags.writeable = False
    tracks = [track_pose(f, dark_run["geom"], sc.camera.m_per_px, sc.intruder.appearance,
                         background=dark_run["background"], fps=sc.camera.fps)
              for f in (frames, read_only, frames[::2], np.asfortranarray(frames))]
    np.testing.assert_array_equal(tracks[0].u_px, tracks[1].u_px)
    np.testing.assert_array_equal(tracks[0].u_px, tracks[3].u_px)
    assert tracks[2].visible.sum() >= 25
    from numba import from_dtype
    mine = [sig[0] for sig in pose_mod._step_kernel.signatures
            if sig[0].dtype == from_dtype(frames.dtype)]
    assert len(mine) == 1 and mine[0].layout == "C" and not mine[0].mutable, mine


def test_pose_pieces_cut_at_equal_estimated_cost():
    # the pose pass's pieces (photoimpact.process): a stack whose second half costs
    # twice the first is cut so that both pieces, warm-up, overlap and detection
    # included, cost the same to within a frame
    from photoimpact import process as proc
    n = 6000
    costs = np.where(np.arange(n) < n // 2, 1.0, 2.0)
    (a0, b0), (a1, b1) = proc.pose_segments(n, 2, costs)
    assert a0 == 0 and b0 == a1 and b1 == n and b0 > n // 2
    c0 = costs[:b0 + proc.POSE_OVERLAP_FRAMES].sum()
    c1 = costs[a1 - proc.POSE_WARMUP_FRAMES:].sum() + proc.POSE_DETECT_COST_FRAMES * costs.mean()
    assert abs(c0 - c1) <= 2.0, (c0, c1)
    # four pieces of a uniform cost: equal lengths but for the first one's missing
    # warm-up and detection and the last one's missing overlap
    segs = proc.pose_segments(20000, 4, np.ones(20000))
    lengths = np.diff([s[0] for s in segs] + [20000])
    assert lengths[0] > lengths[1] and np.ptp(lengths[1:-1]) <= 1 and lengths[-1] > lengths[1]
    # without costs, equal lengths (a function of the length only)
    assert proc.pose_segments(5000, 2) == [(0, 2500), (2500, 5000)]


def test_singular_normal_equations_do_not_raise():
    """A 3 x 3 system with determinant exactly 0 (every ICP match on one straight
    edge, e.g. a noise-free frame) gives NaN and determinant 0, not ZeroDivisionError."""
    from photoimpact.stages.pose import _solve3
    a = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    out = np.zeros(3)
    assert _solve3(a.copy(), np.ones(3), out) == 0.0 and np.isnan(out).all()
    good = np.diag([2.0, 4.0, 8.0])
    assert _solve3(good.copy(), np.ones(3), out) == pytest.approx(64.0)
    np.testing.assert_allclose(out, [0.5, 0.25, 0.125])
