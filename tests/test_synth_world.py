"""The synthetic world's truth: packing, dynamics, collisions and chains, the synth command.

Small stacks only (128 x 256 px at 10 kHz and 1 mm/px); realistic sizes are in
``benchmarks/``.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import tifffile

from photoimpact import cli
from photoimpact.geometry import (SECTION_LEFT, SECTION_RIGHT, IntruderGeometry,
                                  rotation_matrix)
from photoimpact.model import collisional_load, predict, shape_factor_exact
from photoimpact.scene import load_scene
from photoimpact.synth.bed import (LARGE_DIAMETER_M, SMALL_DIAMETER_M, Packing,
                                   make_packing)
from photoimpact.synth.chains import ChainWorld, run_chain_world
from photoimpact.synth.dynamics import ForceLaw, WorldParameters, simulate

#: Small test set-up: 1 mm/px, 10 kHz (issue 3: "128 x 256 px at 10 kHz").
MPP = 1.0e-3
FPS = 10_000.0
SURFACE_ROW = 30.0
GRAIN_D_M = 0.0052
G = 9.81


def scene_path(repo_root, s):
    return repo_root / "pipelines" / f"triangle_s{s}.toml"


def geom_of(repo_root, s) -> IntruderGeometry:
    return IntruderGeometry(load_scene(scene_path(repo_root, s)).intruder)


def run(geom, v0, seed=0, params=WorldParameters(), **kw):
    return simulate(geom, v0, params, np.random.default_rng(seed), fps=FPS,
                    grain_diameter_m=GRAIN_D_M, **kw)


# ---------------------------------------------------------------------------
# the bed

def test_packing_is_dense_bidisperse_and_connected():
    pk = make_packing(128, 256, SURFACE_ROW, MPP, np.random.default_rng(3))
    r_small, r_large = SMALL_DIAMETER_M / 2 / MPP, LARGE_DIAMETER_M / 2 / MPP
    assert set(np.round(pk.radii_px, 9)) == {round(r_small, 9), round(r_large, 9)}
    frac_large = np.mean(pk.radii_px == r_large)
    assert 0.42 < frac_large < 0.58                           # "about equal numbers"
    phi = pk.packing_fraction((0, 128), (SURFACE_ROW + 10, 250))
    assert 0.78 < phi < 0.86, phi                             # dense random disks
    assert pk.coordination.mean() > 3.3                       # contacts for the chains
    assert np.mean(pk.coordination == 0) < 0.02
    # top grains touch the surface line, none above it
    top = pk.centers_px[:, 1] - pk.radii_px
    assert top.min() >= SURFACE_ROW - 1e-9
    assert np.sum(top < SURFACE_ROW + 0.5) >= 128 / (2 * r_large) / 2
    # overlaps are small (a few % of a radius)
    from scipy.spatial import cKDTree
    pairs = cKDTree(pk.centers_px).query_pairs(2 * r_large, output_type="ndarray")
    d = np.hypot(*(pk.centers_px[pairs[:, 0]] - pk.centers_px[pairs[:, 1]]).T)
    overlap = pk.radii_px[pairs[:, 0]] + pk.radii_px[pairs[:, 1]] - d
    assert overlap.max() < 0.12 * r_small
    # the contact graph is symmetric and holds only touching grains
    for i in range(0, len(pk), 97):
        for j in pk.neighbours(i):
            assert i in pk.neighbours(j)
            gap = np.hypot(*(pk.centers_px[i] - pk.centers_px[j])) - pk.radii_px[[i, j]].sum()
            assert gap < 0.16 * min(pk.radii_px[i], pk.radii_px[j])


def test_packing_reproducible_and_hand_made_packing_gets_contacts():
    a = make_packing(64, 128, 10.0, MPP, np.random.default_rng(5))
    b = make_packing(64, 128, 10.0, MPP, np.random.default_rng(5))
    c = make_packing(64, 128, 10.0, MPP, np.random.default_rng(6))
    assert np.array_equal(a.centers_px, b.centers_px) and np.array_equal(a.radii_px, b.radii_px)
    assert not np.array_equal(a.centers_px, c.centers_px)
    hand = Packing(np.array([[10.0, 10.0], [16.0, 10.0], [40.0, 40.0]]), np.full(3, 3.0))
    assert list(hand.neighbours(0)) == [1] and list(hand.neighbours(2)) == []


# ---------------------------------------------------------------------------
# the truth dynamics

def closed_form_law(geom, params, z):
    """f(z) and h(z) written out by hand for a triangle (independent of the tables)."""
    it = geom.intruder
    s, r, w = it.slope, it.tip_radius_m, it.width_m
    height = geom.nose_height_m
    h_tip = params.tip_a_kg_m * (1 - math.exp(-params.tip_b * s))
    h0 = params.b0_kg_m2 * w / (1 + s * s) + h_tip
    # the sharp apex lies r (sqrt(1 + s^2) - 1) below the rounded tip
    lead = r * (math.sqrt(1 + s * s) - 1)
    h_sub = params.b0_kg_m2 * w / (1 + s * s) * np.clip((z + lead) / height, 0, 1) + h_tip
    amp = params.transient_amplitude * max(0.0, 1 - s / params.transient_crossover_slope)
    length = max(params.transient_min_length_m, params.transient_length_factor * height)
    h = h_sub + amp * h0 * np.exp(-z / length)
    f = (params.f0_N + params.k_N_m * z) * np.clip(z / max(height, GRAIN_D_M), 0, 1)
    return f, h, h0


def test_truth_satisfies_the_equation_of_motion(repo_root):
    geom = geom_of(repo_root, 0.5)              # blunt nose: ramp and impact transient
    params = WorldParameters()
    v0 = 3.55
    tr = run(geom, v0, seed=2)
    fr = tr.frames()
    t, z, vz, az = fr["t_s"], fr["z_m"], fr["vz_m_s"], fr["az_m_s2"]
    m = geom.mass_kg
    # free fall before impact, reaching exactly v0 at t = 0, z = 0
    pre = t < 0
    assert pre.sum() == math.ceil(params.pre_impact_s * FPS)
    assert np.allclose(vz[pre] - G * t[pre], v0, rtol=0, atol=1e-12)
    assert np.allclose(z[pre], v0 * t[pre] + 0.5 * G * t[pre] ** 2, atol=1e-15)
    assert 0 < t[~pre][0] <= 1 / FPS + 1e-12
    # the force law, written independently, at every moving frame after impact
    moving = (t > 0) & (t < tr.t_stop_s)
    f, h, h0 = closed_form_law(geom, params, z[moving])
    expected = G - (f + h * vz[moving] ** 2) / m
    scale = np.abs(az[moving]).max()
    assert np.abs(az[moving] - expected).max() < 2e-3 * scale
    assert tr.law.h0 == pytest.approx(h0, rel=1e-9)
    # the integrated trajectory obeys it: finite differences of z give v and a
    dt = 1 / FPS
    inner = np.flatnonzero(moving)[3:-3]
    az_fd = (z[inner + 1] - 2 * z[inner] + z[inner - 1]) / dt ** 2
    vz_fd = (z[inner + 1] - z[inner - 1]) / (2 * dt)
    assert np.abs(az_fd - az[inner]).max() < 5e-3 * scale
    assert np.abs(vz_fd - vz[inner]).max() < 1e-4 * v0
    # rest: the static force holds it, nothing moves after t_stop
    rest = t >= tr.t_stop_s
    assert rest.sum() >= params.rest_margin_s * FPS - 1
    assert np.ptp(z[rest]) == 0 and np.all(vz[rest] == 0) and np.all(fr["omega_rad_s"][rest] == 0)
    assert tr.law.f(tr.z_stop_m) >= m * G
    assert z[moving].max() <= tr.z_stop_m + 1e-12


def test_submerged_load_is_the_model_load_once_immersed(repo_root):
    geom = geom_of(repo_root, 1.5)
    params = WorldParameters(b0_kg_m2=5.0, tip_a_kg_m=0.3)
    law = ForceLaw(geom, params, G, GRAIN_D_M)
    for theta in (0.0, 0.07, -0.2):
        fx, fz, tq = law.table.at(theta, 1.0)
        ref = collisional_load(geom, theta, b0_kg_m2=5.0, tip=params.tip_law)
        assert fz == pytest.approx(ref.fz_up_kg_m, rel=2e-3)
        assert fx == pytest.approx(ref.fx_kg_m, abs=2e-3 * ref.fz_up_kg_m)
        assert tq == pytest.approx(ref.torque_kg, abs=2e-3 * abs(ref.fz_up_kg_m) * 0.05 + 1e-6)
    # out of the bed nothing; just in, the tip and the bit of the sharp sides that
    # lies below the rounded tip, r (sqrt(1 + s^2) - 1) deep
    assert law.table.at(0.0, 0.0) == (0.0, 0.0, 0.0)
    lead = 0.0015 * (math.sqrt(1 + 1.5 ** 2) - 1)
    sides = 5.0 * shape_factor_exact(geom) * lead / geom.nose_height_m
    assert law.table.at(0.0, 1e-9)[1] == pytest.approx(law.h_tip + sides, rel=2e-3)


@pytest.mark.parametrize("v0", [2.0, 6.0])
def test_stop_depth_and_time_in_the_typical_ranges(repo_root, v0):
    for s in (0, 3):
        tr = run(geom_of(repo_root, s), v0)
        assert 0.05 < tr.z_stop_m < 0.25, (s, v0, tr.z_stop_m)
        assert 0.020 < tr.t_stop_s < 0.150, (s, v0, tr.t_stop_s)


def test_larger_slope_goes_deeper_in_about_the_same_time(repo_root):
    stops = [run(geom_of(repo_root, s), 3.55, seed=1) for s in (0.5, 1.5, 2.5)]
    depths = [tr.z_stop_m for tr in stops]
    times = [tr.t_stop_s for tr in stops]
    assert depths[0] < depths[1] < depths[2]
    assert depths[2] / depths[0] > 1.2
    assert max(times) / min(times) < 1.15


def test_long_noses_tilt_exponentially_in_depth_flat_ones_do_not(repo_root):
    geom = geom_of(repo_root, 2.5)
    lam_model = predict(geom)["lambda_plus_per_m"]
    for seed in range(2):
        tr = run(geom, 5.0, seed=seed)
        fr = tr.frames()
        z, th = fr["z_m"], np.abs(fr["theta_rad"])
        # the exponential part: nose in the bed, before the late slow-down
        sel = (z > geom.nose_height_m + 0.01) & (z < 0.8 * tr.z_stop_m)
        slope, icpt = np.polyfit(z[sel], np.log(th[sel]), 1)
        resid = np.log(th[sel]) - (slope * z[sel] + icpt)
        r2 = 1 - resid.var() / np.log(th[sel]).var()
        assert r2 > 0.98, r2
        assert slope == pytest.approx(lam_model, rel=0.15)
        assert th[-1] / abs(tr.theta_impact_rad) > 5
    flat = geom_of(repo_root, 0)
    for seed in range(1):
        tr = run(flat, 5.0, seed=seed)
        th = np.abs(tr.frames()["theta_rad"])
        assert th.max() < 1.5 * abs(tr.theta_impact_rad) + math.radians(0.2)


# ---------------------------------------------------------------------------
# collisions and chains

def chain_run(geom, tr, packing, params, seed):
    """The chain world's loads along a truth trajectory (no rendering)."""
    com0 = np.array([63.5, SURFACE_ROW - tr.lowest_at_impact_m / MPP])
    return run_chain_world(geom, tr, packing, params, MPP, SURFACE_ROW, GRAIN_D_M,
                           np.random.default_rng(seed), com0)


def column(loads, name):
    return np.array([getattr(ld, name) for ld in loads])


TRUTH_FORCES = ("F_left_N", "F_right_N", "F_tip_N", "F_z_N", "F_tail_N")


def test_truth_forces_are_what_the_intruder_feels_not_what_can_be_seen(repo_root):
    """Every collision counts in the truth; chains are drawn only where grains are seen."""
    geom = geom_of(repo_root, 1.5)
    params = WorldParameters(collisions_per_diameter=1.0, tip_active_collisions=4.0)
    tr = simulate(geom, 5.0, params, np.random.default_rng(3), fps=4000.0,
                  grain_diameter_m=GRAIN_D_M)          # default tilt: tail walls lead too
    rows = int(SURFACE_ROW + 20 + (tr.z_stop_m + geom.lowest_depth_m(0.0)) / MPP)
    full = make_packing(128, rows, SURFACE_ROW, MPP, np.random.default_rng(3))
    bottom_row = SURFACE_ROW + 80.0                     # a frame 8 cm deep: the nose leaves it
    cut = full.centers_px[:, 1] < bottom_row
    short = Packing(full.centers_px[cut], full.radii_px[cut])
    empty = Packing(np.zeros((0, 2)), np.zeros(0))
    runs = {name: chain_run(geom, tr, pk, params, seed=8)
            for name, pk in (("full", full), ("short", short), ("empty", empty))}
    # the collisions (arrival, place, strength, lifetime) do not depend on the packing
    for name in TRUTH_FORCES:
        assert np.array_equal(column(runs["full"], name), column(runs["short"], name)), name
        assert np.array_equal(column(runs["full"], name), column(runs["empty"], name)), name
    f_z = column(runs["full"], "F_z_N")
    assert f_z.sum() > 0 and column(runs["full"], "F_tail_N").sum() > 0
    # what the camera cannot see: nothing in a bed that fills the frame, the nose's
    # collisions once it is below the frame's bottom, everything without grains
    assert column(runs["full"], "F_z_unseen_N").sum() < 1e-3 * f_z.sum()
    unseen = column(runs["short"], "F_z_unseen_N")
    lowest_row = SURFACE_ROW + (tr.frames()["z_m"] + geom.lowest_depth_m(0.0)
                                - tr.lowest_at_impact_m) / MPP
    inside = lowest_row < bottom_row - 10
    assert unseen[inside].sum() < 1e-3 * f_z[inside].sum()
    assert unseen[~inside].sum() > 0.3 * f_z[~inside].sum()
    assert np.array_equal(column(runs["empty"], "F_z_unseen_N"), f_z)
    assert all(len(ld.grain_idx) == 0 for ld in runs["empty"])
    assert all(np.all(ld.grain_idx < len(short)) for ld in runs["short"])
    assert np.all(np.isnan(column(runs["empty"], "cluster_size")))
    # left and right share the sides' normal force; chains of about ten grains
    loads = runs["full"]
    moving = tr.frames()["vz_m_s"] > 0.5
    left, right = column(loads, "F_left_N")[moving], column(loads, "F_right_N")[moving]
    assert left.sum() / (left + right).sum() == pytest.approx(0.5, abs=0.05)
    size = column(loads, "cluster_size")[moving]
    assert 4.0 < np.nanmean(size) <= params.chain_mean_length
    assert np.mean(column(loads, "n_chains")[moving]) > 5


@pytest.mark.parametrize("slope,v0", [(1.5, 5.0), (0.5, 4.0)])
def test_chain_forces_are_unbiased_at_every_depth_and_speed(repo_root, slope, v0):
    """The mean collision forces are the force law's, from the nose's entry to rest.

    Upright intruders (no tilt, so the expected F_z is exactly h(z) v^2), every frame
    from impact to rest (the entry of the nose and the transient of the blunt one
    included), frame rates from 1 to 5 kHz (pulses from a fraction of a frame to a few
    frames), no packing (the previous test shows that the truth does not depend on it).
    The tolerances are the issue's (2 % for F_z and B0, 5 % for the tip; 4 % for F_z
    while the nose enters, a shorter sample); the statistical error of each mean, from
    the scatter of the six runs, is checked to be below a third of it. With beta = 60
    and 200 tip collisions (~5 10^5 side and 9 10^4 tip collisions in all) it is
    0.2-0.35 % for F_z, 0.1-0.25 % for B0, 0.65-0.8 % for the tip and 0.5 % for the
    entry.
    """
    geom = geom_of(repo_root, slope)
    params = WorldParameters(collisions_per_diameter=60.0, tip_active_collisions=200.0,
                             initial_tilt_rad=0.0, torque_noise_kg=0.0)
    empty = Packing(np.zeros((0, 2)), np.zeros(0))
    i_m = shape_factor_exact(geom)
    ratios = {"F_z": [], "tip": [], "B0": [], "entry": []}
    for k, fps in enumerate((1000.0, 2000.0, 5000.0)):
        tr = simulate(geom, v0, params, np.random.default_rng(k), fps=fps,
                      grain_diameter_m=GRAIN_D_M)
        fr = tr.frames()
        assert np.abs(fr["theta_rad"]).max() < 1e-12
        moving = (fr["z_m"] > 0) & (fr["vz_m_s"] > 0)
        z, v2 = fr["z_m"][moving], fr["vz_m_s"][moving] ** 2
        h = np.array([tr.law.h(q) for q in z])
        scale = np.array([tr.law.scale(q) for q in z])        # S = h / h_sub (transient)
        entry = z < geom.nose_height_m
        x = (scale * v2)[~entry]
        for seed in range(2):
            loads = chain_run(geom, tr, empty, params, seed=10 * k + seed)
            f_z, f_tip = column(loads, "F_z_N")[moving], column(loads, "F_tip_N")[moving]
            ratios["F_z"].append(f_z.sum() / (h * v2).sum())
            ratios["tip"].append(f_tip.sum() / (tr.law.h_tip * scale * v2).sum())
            ratios["entry"].append(f_z[entry].sum() / (h * v2)[entry].sum())
            # B0 as the fit measures it: the sides' F_z through the origin against
            # S(z) v^2 (v^2 once the transient has decayed), once the nose is in
            ratios["B0"].append(((f_z - f_tip)[~entry] * x).sum() / (x * x).sum() / i_m
                                / params.b0_kg_m2)
    for name, tol in (("F_z", 0.02), ("B0", 0.02), ("tip", 0.05), ("entry", 0.04)):
        r = np.array(ratios[name])
        mean, sem = r.mean(), r.std(ddof=1) / math.sqrt(len(r))
        assert 3 * sem < tol, (name, sem)                      # the test can see a bias
        assert mean == pytest.approx(1.0, abs=tol), (name, mean, sem)


def test_chains_carry_the_dynamics_drag_and_start_at_the_intruder(repo_root):
    geom = geom_of(repo_root, 0)                # flat nose: strong impact transient
    params = WorldParameters(collisions_per_diameter=2.0)
    tr = run(geom, 5.0, seed=4, params=params)
    pk = make_packing(128, 300, SURFACE_ROW, MPP, np.random.default_rng(4))
    com0 = np.array([63.5, SURFACE_ROW - tr.lowest_at_impact_m / MPP])
    loads = run_chain_world(geom, tr, pk, params, MPP, SURFACE_ROW, GRAIN_D_M,
                            np.random.default_rng(5), com0)
    fr = tr.frames()
    z, vz = fr["z_m"], fr["vz_m_s"]
    after = (z > 0.002) & (vz > 0.5)
    expected = np.array([tr.law.h(zz) for zz in z[after]]) * vz[after] ** 2
    got = np.array([ld.F_z_N for ld in loads])[after]
    assert got.sum() / expected.sum() == pytest.approx(1.0, rel=0.08)
    early = after & (z < 0.01)                   # the transient, h ~ 1.5-2.5 h0
    assert got[early[after]].sum() / expected[early[after]].sum() == pytest.approx(1.0, rel=0.25)
    # loaded grains are visible, and each chain leads away from the bottom
    body = geom.outline_body / MPP
    from matplotlib.path import Path as PolygonPath
    for k in np.flatnonzero(after)[::40]:
        com = com0 + np.array([fr["x_m"][k], fr["z_m"][k]]) / MPP
        ld = loads[k]
        if len(ld.grain_idx) == 0:
            continue
        outline = body @ rotation_matrix(fr["theta_rad"][k]).T + com
        inside = PolygonPath(outline).contains_points(pk.centers_px[ld.grain_idx])
        assert not inside.any()
        bottom = com[1] + geom.lowest_depth_m(0) / MPP
        assert pk.centers_px[ld.grain_idx, 1].min() - bottom < 2 * LARGE_DIAMETER_M / MPP
        assert np.all(ld.force_N > 0) and np.all((0 <= ld.load_angle_rad) &
                                                  (ld.load_angle_rad < math.pi))
        # chains under a flat bottom run downwards: load axes mostly steep
        assert np.median(np.abs(np.sin(ld.load_angle_rad))) > 0.6


# ---------------------------------------------------------------------------
# the synth command

def synth(tmp_path, name, seed, *extra, scene="1.5", repo_root=None):
    out = tmp_path / name
    argv = ["synth", "--scene", str(scene_path(repo_root, scene)), "--v0", "3.55",
            "--seed", str(seed), "--out", str(out), "--height", "256", "--width", "128",
            "--fps", str(FPS), "--m-per-px", str(MPP), "--surface-row", str(SURFACE_ROW),
            *extra]
    assert cli.main(argv) == 0
    return out


def test_synth_same_seed_same_bytes_and_12_bit_frames(tmp_path, repo_root, capsys):
    a = synth(tmp_path, "a", 7, "--duration-s", "0.012", repo_root=repo_root)
    b = synth(tmp_path, "b", 7, "--duration-s", "0.012", repo_root=repo_root)
    c = synth(tmp_path, "c", 8, "--duration-s", "0.012", repo_root=repo_root)
    for name in ("frames.tif", "truth.csv", "calibration.tif", "calibration.csv", "scene.toml"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert (a / "frames.tif").read_bytes() != (c / "frames.tif").read_bytes()
    assert (a / "truth.csv").read_bytes() != (c / "truth.csv").read_bytes()
    frames = tifffile.imread(a / "frames.tif")
    truth = np.genfromtxt(a / "truth.csv", delimiter=",", names=True)
    assert frames.dtype == np.uint16 and frames.shape == (len(truth), 256, 128)
    assert frames.max() <= 4095 and frames.min() >= 0
    assert np.array_equal(truth["frame"], np.arange(len(truth)))
    t = truth["t_s"]
    n_pre = math.ceil(WorldParameters().pre_impact_s * FPS)
    assert np.sum(t < 0) == n_pre and 0.012 - 1 / FPS <= t[-1] <= 0.012 + 1e-12
    assert np.allclose(np.diff(t), 1 / FPS)
    cal = tifffile.imread(a / "calibration.tif")
    cal_csv = np.genfromtxt(a / "calibration.csv", delimiter=",", names=True)
    assert cal.shape[0] == len(cal_csv) and cal.dtype == np.uint16 and cal.max() <= 4095
    assert cal_csv["force_N"][0] == 0 and np.all(np.diff(cal_csv["force_N"][1:]) > 0)
    world = json.loads((a / "world.json").read_text())
    assert world["parameters"]["b0_kg_m2"] == 7.6 and world["seed"] == 7
    scene = load_scene(a / "scene.toml")
    assert scene.camera.fps == FPS and scene.camera.m_per_px == MPP
    assert scene.bed.surface_row == SURFACE_ROW
    # the truth's pixel position is the pose: impact puts the lowest point on the surface
    com_r = truth["r_com_px"] - truth["z_m"] / MPP
    assert np.ptp(com_r) < 1e-9
    assert com_r[0] + world["trajectory"]["lowest_below_com_at_impact_m"] / MPP == \
        pytest.approx(SURFACE_ROW, abs=1e-9)
    assert "synth:" in capsys.readouterr().out


def test_synth_until_rest_writes_the_truth_of_the_world(tmp_path, repo_root):
    out = synth(tmp_path, "rest", 3, "--no-noise", "--fps", "4000", "--world", "k_N_m=130",
                scene="2.5", repo_root=repo_root)
    truth = np.genfromtxt(out / "truth.csv", delimiter=",", names=True)
    world = json.loads((out / "world.json").read_text())
    assert world["parameters"]["k_N_m"] == 130.0
    t_stop = world["trajectory"]["t_stop_s"]
    rest = truth["at_rest"] == 1
    assert rest.sum() >= WorldParameters().rest_margin_s * 4000 - 1
    assert np.all(truth["t_s"][rest] >= t_stop) and np.all(truth["t_s"][~rest] < t_stop)
    assert np.all(truth["vz_m_s"][rest] == 0) and np.all(truth["F_z_N"][rest] == 0)
    assert world["derived"]["h0_kg_m"] == pytest.approx(
        7.6 * 0.0965 / (1 + 2.5 ** 2) + 0.2 * (1 - math.exp(-5.0)), rel=1e-9)
    # F_z is the sides' upward part plus the tip: each side pushes along its inward
    # normal at the frame's tilt, n_z = cos(phi -+ theta) (cos(phi) untilted)
    surf = IntruderGeometry(load_scene(scene_path(repo_root, 2.5)).intruder).surface(
        0.0, leading_only=False)
    th = truth["theta_rad"]
    cos_phi = 1 / math.sqrt(1 + 2.5 ** 2)
    up = {}
    for code in (SECTION_LEFT, SECTION_RIGHT):
        n = surf.normals[surf.section == code][0]
        assert n[1] == pytest.approx(cos_phi, rel=1e-9)
        up[code] = -np.sin(th) * n[0] + np.cos(th) * n[1]      # (R(theta) n)_z
    assert np.allclose(truth["F_z_N"], truth["F_left_N"] * up[SECTION_LEFT]
                       + truth["F_right_N"] * up[SECTION_RIGHT] + truth["F_tip_N"],
                       rtol=1e-9, atol=1e-12)
    sides = truth["F_left_N"] + truth["F_right_N"]
    assert truth["F_z_N"].sum() == pytest.approx((sides * cos_phi + truth["F_tip_N"]).sum(),
                                                 rel=0.03)
    # the cluster size is a chain length where chains are active, empty elsewhere
    active = truth["n_chains"] > 0
    assert np.all(np.isnan(truth["cluster_size"][~active]))
    assert np.all(truth["cluster_size"][active] >= 1)
    frames = tifffile.imread(out / "frames.tif")
    assert frames.shape[0] == len(truth) and frames.max() <= 4095


@pytest.mark.parametrize("change,needle", [
    ({"--v0": "0"}, "--v0"),
    ({"--v0": "-2"}, "--v0"),
    ({"--v0": "1e6"}, "--v0"),
    ({"--scene": "missing.toml"}, "missing.toml"),
    ({"--surface-row": "400"}, "surface_row"),
    ({"--width": "64"}, "wider than the frame"),
    ({"--fps": "0"}, "--fps"),
    ({"--seed": "-1"}, "--seed"),
    ({"--world": "b0=3"}, "unknown world parameter"),
    ({"--world": "b0_kg_m2=-3"}, "b0_kg_m2"),
    ({"--duration-s": "-0.1"}, "--duration-s"),
])
def test_synth_bad_input_exits_2_with_one_line(tmp_path, repo_root, capsys, change, needle):
    args = {"--scene": str(scene_path(repo_root, 1.5)), "--v0": "3.55", "--seed": "1",
            "--out": str(tmp_path / "out"), "--height": "256", "--width": "128",
            "--fps": str(FPS), "--m-per-px": str(MPP), "--surface-row": str(SURFACE_ROW),
            "--duration-s": "0.005"}
    args.update(change)
    if change.get("--scene") == "missing.toml":
        args["--scene"] = str(tmp_path / "missing.toml")
    argv = ["synth"] + [x for kv in args.items() for x in kv]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and needle in err
    assert list(tmp_path.iterdir()) == []              # nothing written


def test_synth_bad_scene_and_unwritable_out_leave_nothing(tmp_path, repo_root, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(scene_path(repo_root, 1.5).read_text().replace("mass_kg = 0.219",
                                                                 "mass_kg = -1.0"))
    common = ["--v0", "3", "--height", "256", "--width", "128", "--fps", str(FPS),
              "--m-per-px", str(MPP), "--surface-row", "30", "--duration-s", "0.005"]
    assert cli.main(["synth", "--scene", str(bad), "--out", str(tmp_path / "o"), *common]) == 2
    assert "mass_kg" in capsys.readouterr().err
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    out = blocker / "sub"
    assert cli.main(["synth", "--scene", str(scene_path(repo_root, 1.5)), "--out", str(out),
                     *common]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "cannot write" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml", "file"]


def test_synth_failure_midway_leaves_no_partial_output(tmp_path, repo_root, monkeypatch):
    from photoimpact.synth import render
    calls = {"n": 0}
    original = render.Renderer.render

    def failing(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 5:
            raise RuntimeError("disk on fire")
        return original(self, *args, **kwargs)

    monkeypatch.setattr(render.Renderer, "render", failing)
    with pytest.raises(RuntimeError):
        synth(tmp_path, "broken", 1, "--duration-s", "0.005", repo_root=repo_root)
    assert list(tmp_path.iterdir()) == []
