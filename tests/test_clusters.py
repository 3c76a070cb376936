"""Cluster size: the paper's bright-pixel ratio, exact on constructed masks, near the truth."""

import numpy as np
import pandas as pd
import pytest
import tifffile

from photoimpact.geometry import IntruderGeometry
from photoimpact.regions import regions_for_frame, union_window
from photoimpact.scene import load_scene
from photoimpact.stages.clusters import (PAPER_MIN_EDGE_PX, cluster_size, frame_cluster_sizes,
                                         mean_cluster_size, min_edge_px)
from photoimpact.stages.flatten import estimate_background

M_PER_PX = 5.0e-4
GRAIN_M = 0.0052
FRAME = (584, 256)


def test_min_edge_pixels_scale_with_the_grain_area():
    assert min_edge_px(0.005, 5e-4) == pytest.approx(PAPER_MIN_EDGE_PX)    # 10 px per grain
    assert min_edge_px(0.005, 2.5e-4) == pytest.approx(4 * PAPER_MIN_EDGE_PX)
    assert min_edge_px(0.0052, 5e-4) == pytest.approx(50 * 1.04 ** 2)


def test_ratio_on_a_constructed_bright_mask(paper_triangle):
    geom = paper_triangle(1.5)
    regs = regions_for_frame(geom, 127.3, 200.4, 0.03, M_PER_PX, GRAIN_M, FRAME)
    rows, cols = union_window(regs, FRAME, halo=0)
    edge, cluster = regs["edge"], regs["cluster"]
    bright = np.zeros((rows.stop - rows.start, cols.stop - cols.start), bool)
    # 100 bright pixels in the edge zone, 500 more in the cluster zone beyond it
    er, ec = np.nonzero(edge.mask)
    pick = np.random.default_rng(0).choice(len(er), 100, replace=False)
    bright[er[pick] + edge.rows.start - rows.start, ec[pick] + edge.cols.start - cols.start] = True
    full_edge = np.zeros(FRAME, bool)
    full_edge[edge.rows, edge.cols] = edge.mask
    cr, cc = np.nonzero(cluster.mask)
    fr, fc = cr + cluster.rows.start, cc + cluster.cols.start
    beyond = np.flatnonzero(~full_edge[fr, fc])[::7][:500]
    bright[fr[beyond] - rows.start, fc[beyond] - cols.start] = True
    # bright pixels outside both zones do not count
    full_cluster = np.zeros(FRAME, bool)
    full_cluster[cluster.rows, cluster.cols] = cluster.mask
    win_cluster = full_cluster[rows, cols]
    other = np.flatnonzero(~win_cluster.ravel())[::5]
    assert len(other) > 1000
    bright.ravel()[other] = True
    origin = (rows.start, cols.start)
    assert cluster_size(bright, regs, 50, origin) == pytest.approx(600 / 100)
    assert np.isnan(cluster_size(bright, regs, 101, origin))
    assert np.isnan(cluster_size(bright, {"edge": edge}, 50, origin))
    assert mean_cluster_size([np.nan, 2.0, 4.0]) == 3.0 and np.isnan(mean_cluster_size([np.nan]))


def _synth(out, chain_mean_length):
    from photoimpact.synth.driver import scene_with_overrides, synthesize
    from photoimpact.synth.dynamics import WorldParameters

    scene = scene_with_overrides(load_scene("pipelines/triangle_s1.toml"), fps=20000.0,
                                 surface_row=40.0)
    synthesize(scene, 4.5, 7, out, duration_s=0.012, height_px=400, width_px=256,
               world=WorldParameters(chain_mean_length=chain_mean_length), progress=False)
    return out


def _measure(d):
    scene = load_scene(d / "scene.toml")
    truth = pd.read_csv(d / "truth.csv")
    frames = tifffile.imread(d / "frames.tif")
    impact = int(np.argmax(truth.t_s.to_numpy() >= 0))
    bg = estimate_background(frames[:impact - 1], surface_row=scene.bed.surface_row)
    sel = slice(impact, len(truth))
    sizes = frame_cluster_sizes(
        frames[sel], truth.u_com_px.to_numpy()[sel], truth.r_com_px.to_numpy()[sel],
        truth.theta_rad.to_numpy()[sel], geom=IntruderGeometry(scene.intruder),
        m_per_px=scene.camera.m_per_px, grain_diameter_m=scene.bed.grain_diameter_m,
        background=bg, bright_threshold=scene.photoelastic.bright_threshold,
        surface_row=scene.bed.surface_row)
    _check_counts_against_the_bright_mask(scene, frames[sel][::9], truth[sel][::9], bg)
    return sizes, truth[sel]


def _check_counts_against_the_bright_mask(scene, frames, truth, bg):
    """count_zones counts what bright_mask and the placed zones count, pixel for pixel."""
    from photoimpact.stages.clusters import count_zones
    from photoimpact.stages.flatten import bright_mask

    geom = IntruderGeometry(scene.intruder)
    pose = [truth[c].to_numpy() for c in ("u_com_px", "r_com_px", "theta_rad")]
    kw = dict(geom=geom, m_per_px=scene.camera.m_per_px,
              grain_diameter_m=scene.bed.grain_diameter_m, background=bg,
              bright_threshold=scene.photoelastic.bright_threshold,
              surface_row=scene.bed.surface_row)
    counts = count_zones(frames, *pose, **kw)                      # integer levels
    assert frames.dtype == np.uint16
    assert all(np.array_equal(a, b) for a, b in
               zip(counts, count_zones(frames.astype(np.float32), *pose, **kw)))
    for k in range(len(frames)):
        regs = regions_for_frame(geom, pose[0][k], pose[1][k], pose[2][k],
                                 scene.camera.m_per_px, scene.bed.grain_diameter_m,
                                 frames.shape[1:], names=["edge", "cluster"],
                                 surface_row=scene.bed.surface_row)
        rows, cols = union_window(regs, frames.shape[1:], halo=0)
        bright = bright_mask(frames[k], bg, scene.photoelastic.bright_threshold, rows, cols)
        origin = (rows.start, cols.start)
        assert counts[0][k] == regs["cluster"].count(bright, origin)
        assert counts[1][k] == regs["edge"].count(bright, origin)


@pytest.mark.parametrize("chain_mean_length", [6.0, 14.0])
def test_mean_cluster_size_against_the_truths_chain_length(tmp_path, chain_mean_length):
    """A small impact (s = 1, 4.5 m/s, 400 x 256 px at 20 kHz, 12 ms).

    Short chains (drawn with mean 6 grains) and the synthetic world's default
    (drawn with mean 14, about ten realised: the zone is 1.5 half-widths, ~14 grain
    diameters, deep): the estimate is within 15 % of the truth's mean chain length
    (measured 0.96 for the default here; benchmarks/bench_g2.py on 584 x 256 stacks)."""
    sizes, truth = _measure(_synth(tmp_path / "impact", chain_mean_length))
    qualifying = np.isfinite(sizes)
    assert qualifying.mean() > 0.5
    true_mean = np.nanmean(truth.cluster_size.to_numpy())
    ratio = mean_cluster_size(sizes) / true_mean
    assert ratio == pytest.approx(1.0, abs=0.15)
    # frames without chains at the nose do not qualify
    quiet = truth.n_chains.to_numpy() == 0
    assert not qualifying[quiet].any()
