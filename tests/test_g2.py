"""G^2 stencil, forces per grain-sized patch, noise floor, and F_z against the synthetic truth."""

import math

import numpy as np
import pandas as pd
import pytest
import tifffile
from scipy import signal

from photoimpact.calibration import fit_calibration
from photoimpact.geometry import IntruderGeometry
from photoimpact.regions import regions_for_frame, union_window
from photoimpact.scene import Photoelastic, load_scene
from photoimpact.stages.flatten import estimate_background
from photoimpact.stages.g2 import (G2_SUM_VAR_PER_FLOOR2, MEDIAN_VARIANCE_FACTOR, G2ToForce,
                                   NoiseModel, fit_noise_model, frame_forces, g2_floor_map,
                                   g2_image, patch_bounds, region_forces, region_g2_profile,
                                   vertical_force)

M_PER_PX = 5.0e-4
GRAIN_M = 0.0052


# ---------------------------------------------------------------------------- stencil

def test_stencil_on_analytic_images():
    rr, cc = np.mgrid[0:20, 0:30].astype(float)
    a, b = 0.7, -1.3
    # a plane: every direction's derivative is exact, G2 = 2 (a^2 + b^2)
    assert np.allclose(g2_image(a * cc + b * rr + 5.0), 2 * (a * a + b * b), rtol=1e-14)
    # u^2: dh = d1 = -d2 = 4u, G2 = 16u^2/4 + 2 * 16u^2/8 = 8u^2
    assert np.allclose(g2_image(cc ** 2), 8 * cc[1:-1, 1:-1] ** 2, rtol=1e-14)
    # a single bright pixel: its four neighbours across get 1/4, the diagonals 1/8
    img = np.zeros((5, 5))
    img[2, 2] = 2.0
    g = g2_image(img)
    assert g[0, 1] == 1.0 and g[1, 0] == 1.0 and g[0, 0] == 0.5 and g[1, 1] == 0.0


@pytest.mark.parametrize("dtype,top", [(np.uint16, 65535), (np.uint8, 255), (np.uint16, 4095)])
def test_stencil_is_exact_on_saturated_integer_frames(dtype, top):
    """A saturated edge: 0.5 top^2, which wraps around in the frame's own integer type."""
    img = np.zeros((6, 8), dtype)
    img[:, 4:] = top
    g = g2_image(img)
    expect = 0.25 * top ** 2 + 2 * 0.125 * top ** 2
    assert g.dtype == np.float64
    assert np.array_equal(g[:, 2], np.full(4, expect)) and np.array_equal(g[:, 3], g[:, 2])
    assert np.array_equal(g[:, [0, 1, 4, 5]], np.zeros((4, 4)))
    naive = ((img[1:-1, 2:] - img[1:-1, :-2]) ** 2 // 4)        # what integer codes do
    assert naive[0, 2] != 0.25 * top ** 2                         # wrapped
    assert np.allclose(g2_image(img.astype(np.float32)), expect * (g > 0), rtol=1e-7)


def test_float32_and_float64_agree():
    rng = np.random.default_rng(0)
    img = rng.normal(0, 1, (64, 64))
    g64, g32 = g2_image(img), g2_image(img.astype(np.float32))
    assert g32.dtype == np.float32
    assert np.allclose(g32, g64, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("clip", [False, True])
def test_region_sum_equals_image_sum_on_the_mask(paper_triangle, clip):
    """Only region pixels are computed, and they match the whole-image stencil."""
    geom = paper_triangle(1.5)
    rng = np.random.default_rng(1)
    flat = rng.normal(0, 1, (584, 256)).astype(np.float32)
    regs = regions_for_frame(geom, 127.3, 150.2, 0.05, M_PER_PX, GRAIN_M, flat.shape)
    full = np.zeros(flat.shape)
    full[1:-1, 1:-1] = g2_image(np.maximum(flat, 0) if clip else flat)
    rows, cols = union_window({n: regs[n] for n in ("left", "right", "tip")}, flat.shape)
    for name in ("left", "right", "tip"):
        reg = regs[name]
        prof, flo, flo2, total = region_g2_profile(flat[rows, cols], reg,
                                                   (rows.start, cols.start), g2_floor=0.5,
                                                   clip_negative=clip)
        expect = full[reg.rows, reg.cols][reg.mask].sum()
        assert total == pytest.approx(expect, rel=1e-6) and prof.sum() == pytest.approx(total)
        assert flo.sum() == pytest.approx(0.5 * reg.n_px) and flo2.sum() == pytest.approx(
            0.25 * reg.n_px)
    reg = regs["left"]
    with pytest.raises(ValueError):          # a window without the halo
        region_g2_profile(flat[reg.rows, reg.cols], reg, (reg.rows.start, reg.cols.start))


# ---------------------------------------------------------------------------- patches

def test_patches_keep_each_grain_whole():
    """Bumps one grain wide land in one patch each; empty stretches are cut ~1 grain long."""
    x = np.arange(170) + 0.5
    patch = 10.4
    prof = sum(h * np.exp(-0.5 * ((x - c) / 3.0) ** 2) for c, h in ((40, 5.0), (52, 1.0),
                                                                     (120, 30.0)))
    b = patch_bounds(prof, patch)
    assert b[0] == 0 and b[-1] == len(prof) and np.all(np.diff(b) > 0)
    which = np.searchsorted(b, [40, 52, 120], side="right") - 1
    for c, k, half in zip((40, 52, 120), which, (3, 3, 6)):
        lo, hi = b[k], b[k + 1]
        assert lo <= c - half and c + half <= hi      # the bump's core is inside
    assert len(set(which)) == 3                       # 12 px apart: two grains, two patches
    assert np.diff(b).max() <= 2.0 * patch + 1
    tiles = patch_bounds(prof, patch, "tiles")
    assert np.ptp(np.diff(tiles)) <= 1 and len(tiles) - 1 == round(170 / patch)
    assert patch_bounds(prof, patch, "region").tolist() == [0, 170]


def test_inverse_calibration_curve():
    g = np.array([0.05, 0.4, 2.3, 12.0, 50.0, 140.0])
    f = np.array([0.3, 0.48, 0.75, 1.2, 1.9, 3.0])
    conv = G2ToForce(Photoelastic(newton_per_g2=0.02, curve_g2=tuple(g), curve_force_N=tuple(f),
                                  g2_range=(0.05, 140.0), patch_px=10.4))
    assert np.allclose(conv.force(g), f, rtol=1e-12)
    grid = np.linspace(0, 200, 2001)
    out = conv.force(grid)
    assert np.all(np.diff(out) > 0) and out[0] == 0.0
    assert np.allclose(conv.force(-grid), -out)                     # odd: noise averages out
    slope = (f[-1] - f[-2]) / (g[-1] - g[-2])
    assert conv.force(180.0) == pytest.approx(3.0 + 40.0 * slope)   # along the last secant
    lin = G2ToForce(Photoelastic(newton_per_g2=0.02))
    assert lin.force(50.0) == pytest.approx(1.0) and not lin.has_curve


# ---------------------------------------------------------------------------- noise

def test_noise_model_of_nearly_noise_free_frames():
    """Frames whose noise is below the counts' step (a noise-free render, quantised): most
    level bins have a median absolute difference of 0; the model is fitted to the others
    (it raised a linear-algebra error on their infinite weights) and stays at about the
    quantisation's variance."""
    rng = np.random.default_rng(2)
    base = np.linspace(100.0, 3000.0, 64 * 64).reshape(64, 64)
    sigma = 0.2                                              # counts, below the step of 1
    model = fit_noise_model(np.round(base + rng.normal(0.0, sigma, (3, 64, 64))))
    quantised = sigma ** 2 + 1.0 / 12.0                      # + the rounding's variance
    assert model.gain == pytest.approx(0.0, abs=1e-3)
    assert 0.5 * quantised < model.variance(base).mean() < 1.5 * quantised
    exact = fit_noise_model(np.repeat(base[None], 3, axis=0))   # no noise at all
    assert (exact.read_var, exact.gain) == (0.0, 0.0)



def test_noise_model_of_noise_free_frames_with_a_moving_intruder():
    """Noise-free frames of a falling dark disk: every level bin has a median absolute
    difference of 0, and the disk's edge differs by hundreds of counts from frame to
    frame. The model is the small differences' variance (0 here), not the disk's
    (the plain variance of all differences gave ~200 counts^2 on a synthetic stack)."""
    rr, cc = np.mgrid[0:96, 0:96]
    frames = []
    for k in range(6):
        img = np.full((96, 96), 2000.0)
        img[np.hypot(rr - (20.0 + 7.0 * k), cc - 48.0) < 12.0] = 100.0
        frames.append(np.round(img).astype(np.uint16))
    model = fit_noise_model(np.stack(frames))
    assert model.gain == 0.0
    assert model.read_var == pytest.approx(0.0, abs=1.0 / 12.0)

def test_noise_model_and_floor_map():
    """Poisson-Gaussian frames: the model, the floor map and the patch-sum variance."""
    rng = np.random.default_rng(4)
    h, w = 120, 160
    rr, cc = np.mgrid[0:h, 0:w]
    illum = 400.0 * (1 + 0.25 * np.cos(cc / 50.0) * np.sin(rr / 40.0))
    scene = 100.0 + illum * (0.4 + 0.6 * (np.sin(cc / 3.1) * np.cos(rr / 2.7) > 0))
    gain, read = 0.25, 6.0           # variance = read^2 + gain (counts - offset)

    def frames(n):
        var = read ** 2 + gain * (scene - 100.0)
        return scene + rng.normal(0, 1, (n, h, w)) * np.sqrt(var)

    model = fit_noise_model(frames(12))
    assert model.gain == pytest.approx(gain, rel=0.05)
    assert model.variance(scene).mean() == pytest.approx((read ** 2 + gain * (scene - 100)).mean(),
                                                         rel=0.03)
    static = np.median(frames(31), axis=0)
    floor = g2_floor_map(static, illum, model, static_variance_factor=MEDIAN_VARIANCE_FACTOR / 31,
                         clip_negative=False)
    sums, g2s = [], []
    for f in frames(20):
        g = g2_image((f - static) / illum)
        g2s.append(g.mean())
        sums.append(g[20:32, 20:32].sum())
    assert np.mean(g2s) == pytest.approx(floor[1:-1, 1:-1].mean(), rel=0.03)
    # the patch sum's noise: at most the large-patch formula, within edge effects
    pred = math.sqrt(G2_SUM_VAR_PER_FLOOR2 * (floor[21:33, 21:33] ** 2).sum())
    assert 0.6 * pred < np.std(sums) < 1.2 * pred
    clipped = g2_floor_map(static, illum, model, static_variance_factor=MEDIAN_VARIANCE_FACTOR / 31,
                           clip_negative=True)
    f = frames(1)[0]
    meas = g2_image(np.maximum((f - static) / illum, 0)).mean()
    assert meas == pytest.approx(clipped[1:-1, 1:-1].mean(), rel=0.05)
    assert NoiseModel(4.0, 0.5).variance([-100.0, 10.0]).tolist() == [0.0, 9.0]


# ---------------------------------------------------------------------------- F_z

def test_vertical_force_uses_each_sides_normal(paper_triangle, paper_ellipse):
    s = 1.5
    geom = paper_triangle(s)
    assert vertical_force(1.0, 0.0, 0.0, 0.0, geom) == pytest.approx(1 / math.sqrt(1 + s * s))
    th = 0.1
    left = (s * math.sin(th) + math.cos(th)) / math.sqrt(1 + s * s)
    right = (-s * math.sin(th) + math.cos(th)) / math.sqrt(1 + s * s)
    fz = vertical_force([2.0, 0.0], [0.0, 3.0], [0.5, np.nan], [th, th], geom)
    assert fz == pytest.approx([2 * left + 0.5, 3 * right])
    # a half-circle nose: cos^2-weighted normal of a quarter circle, 8/(3 pi)
    circle = paper_ellipse(0.0965 / 2)
    assert vertical_force(1.0, 0.0, 0.0, 0.0, circle) == pytest.approx(8 / (3 * math.pi),
                                                                        rel=1e-3)


@pytest.fixture(scope="module")
def synth_stack(tmp_path_factory):
    """A small synthetic impact (s = 1.5, 4 m/s) with its calibration: 300 x 256, 20 kHz."""
    from photoimpact.synth.driver import scene_with_overrides, synthesize

    out = tmp_path_factory.mktemp("impact")
    scene = scene_with_overrides(load_scene("pipelines/triangle_s1.5.toml"), fps=20000.0,
                                 surface_row=40.0)
    synthesize(scene, 4.0, 3, out, duration_s=0.02, height_px=300, width_px=256, progress=False)
    return out


def _measure(d, calibration_kind):
    scene = load_scene(d / "scene.toml")
    geom = IntruderGeometry(scene.intruder)
    truth = pd.read_csv(d / "truth.csv")
    cal = tifffile.imread(d / "calibration.tif")
    loads = pd.read_csv(d / "calibration.csv").force_N.to_numpy()
    photo, _ = fit_calibration(cal, loads, grain_diameter_m=scene.bed.grain_diameter_m,
                               m_per_px=scene.camera.m_per_px, surface_row=scene.bed.surface_row)
    if calibration_kind == "linear":
        photo = Photoelastic(newton_per_g2=photo.newton_per_g2)
    frames = tifffile.imread(d / "frames.tif")
    impact = int(np.argmax(truth.t_s.to_numpy() >= 0))
    pre = frames[:impact - 1]
    bg = estimate_background(pre, surface_row=scene.bed.surface_row)
    floor = g2_floor_map(bg.static, bg.illumination, fit_noise_model(pre),
                         static_variance_factor=MEDIAN_VARIANCE_FACTOR / len(pre))
    sel = slice(impact, len(truth))
    # a test of the force stage: the true pose places the regions
    ff = frame_forces(frames[sel], truth.u_com_px.to_numpy()[sel],
                      truth.r_com_px.to_numpy()[sel], truth.theta_rad.to_numpy()[sel],
                      geom=geom, m_per_px=scene.camera.m_per_px,
                      grain_diameter_m=scene.bed.grain_diameter_m, background=bg,
                      calibration=photo, g2_floor=floor, surface_row=scene.bed.surface_row)
    return scene, truth[sel], ff


def _lowpassed_slope(fps, measured, true, fast):
    sos = signal.butter(4, 250.0, fs=fps, output="sos")
    lm, lt = signal.sosfiltfilt(sos, measured), signal.sosfiltfilt(sos, true)
    return float((lm[fast] * lt[fast]).sum() / (lt[fast] ** 2).sum()), np.corrcoef(lm, lt)[0, 1]


def test_fz_from_g2_matches_the_truth(synth_stack):
    """Low-passed F_z for v > 2.5 m/s (the paper's photoelastic drag): slope 1 +- 8 %.

    Measured on this stack: 1.05 with the curve per patch, 0.71 with a single
    newton_per_g2 (benchmarks/bench_g2.py measures it on 584 x 256, 40 kHz stacks).
    """
    scene, truth, ff = _measure(synth_stack, "curve")
    fast = truth.vz_m_s.to_numpy() > 2.5
    assert fast.sum() > 200
    slope, corr = _lowpassed_slope(scene.camera.fps, ff.F_z_N, truth.F_z_N.to_numpy(), fast)
    assert slope == pytest.approx(1.0, abs=0.08)
    assert corr > 0.85
    # each section follows its own truth
    for name in ("left", "right", "tip"):
        meas = getattr(ff, f"F_{name}_N")
        true = truth[f"F_{name}_N"].to_numpy()
        assert np.corrcoef(meas, true)[0, 1] > 0.75, name
        assert meas[fast].mean() == pytest.approx(true[fast].mean(), rel=0.2), name
    assert np.allclose(vertical_force(ff.F_left_N, ff.F_right_N, ff.F_tip_N,
                                      truth.theta_rad.to_numpy(),
                                      IntruderGeometry(scene.intruder)), ff.F_z_N, atol=1e-6)
    # one linear factor for every region misreads the force badly
    _, _, ff_lin = _measure(synth_stack, "linear")
    slope_lin, _ = _lowpassed_slope(scene.camera.fps, ff_lin.F_z_N, truth.F_z_N.to_numpy(), fast)
    assert slope_lin < 0.8 and abs(slope_lin - 1) > 3 * abs(slope - 1)


def test_each_section_follows_its_truth(synth_stack):
    """Low-passed section forces against v^2 for v > 2.5 m/s: measured/true slopes.

    The regions are placed from the true pose (a test of the force stage). Measured on
    this stack (s = 1.5, 4 m/s, 0.5 mm/px): left 1.02, right 1.00, tip 1.09, F_z 1.05;
    correlations 0.998, 0.986, 0.962, 0.957 (the same whether a patch is placed at its
    peak or at its G^2-weighted centre; earlier, with the patches below the dead zone
    dropped instead of read on the secant: 0.95, 0.92, 0.99, 0.96). With the former tip
    disk measured apart from the side bands the tip's and F_z's correlations were 0.907
    and 0.903 (the disk took side chains near the tip, the bands the tip's).
    """
    scene, truth, ff = _measure(synth_stack, "curve")
    v = truth.vz_m_s.to_numpy()
    fast = v > 2.5
    sos = signal.butter(4, 250.0, fs=scene.camera.fps, output="sos")
    for name, corr_min in (("left", 0.97), ("right", 0.97), ("tip", 0.93), ("z", 0.92)):
        meas = signal.sosfiltfilt(sos, getattr(ff, f"F_{name}_N"))
        true = signal.sosfiltfilt(sos, truth[f"F_{name}_N"].to_numpy()
                                  - (truth.F_z_unseen_N.to_numpy() if name == "z" else 0.0))
        x = v[fast] ** 2
        ratio = float((x * meas[fast]).sum() / (x * true[fast]).sum())
        assert ratio == pytest.approx(1.0, abs=0.12), name
        assert np.corrcoef(meas, true)[0, 1] > corr_min, name


def test_nose_band_splits_chains_without_counting_them_twice(paper_triangle):
    """One band along the nose: each grain's G^2 goes to one section, by where it lies.

    Grain-sized blobs of G^2 outside a blunt nose (s = 0.5): under the tip, on the
    left side two grains from the apex, on the right side 0.8 grain from it (where a
    tip disk one grain in radius would cut it); each lands in its own section, and the
    forces of all three together are those of each alone.
    """
    geom = paper_triangle(0.5)
    shape = (300, 256)
    u, r, th = 127.3, 120.4, 0.0
    d_px = GRAIN_M / M_PER_PX
    regs = regions_for_frame(geom, u, r, th, M_PER_PX, GRAIN_M, shape)
    assert set(regs) >= {"left", "right", "tip", "nose"}
    tip = geom.tip_point(th, (u * M_PER_PX, r * M_PER_PX)) / M_PER_PX
    s = 0.5
    side_dir = np.array([1.0, -s]) / math.hypot(1.0, s)         # along the right side, upwards
    out_right = np.array([s, 1.0]) / math.hypot(1.0, s)         # its outward normal
    mirror = np.array([-1.0, 1.0])
    centres = {"tip": tip + np.array([0.0, 0.5 * d_px + 2.0]),
               "left": tip + mirror * (2.0 * d_px * side_dir + 0.5 * d_px * out_right),
               "right": tip + 0.8 * d_px * side_dir + 0.5 * d_px * out_right}
    rr, cc = np.mgrid[0:shape[0], 0:shape[1]]
    blob = {k: np.exp(-0.5 * ((cc - c[0]) ** 2 + (rr - c[1]) ** 2) / (0.22 * d_px) ** 2)
            for k, c in centres.items()}
    photo = Photoelastic(newton_per_g2=0.02, curve_g2=(0.05, 0.4, 2.3, 12.0, 50.0),
                         curve_force_N=(0.3, 0.48, 0.75, 1.2, 1.9), g2_range=(0.05, 50.0),
                         patch_px=d_px)

    def forces(img):
        res = region_forces(img.astype(np.float32), regs, photo)
        return {k: res[k].force_N for k in ("left", "right", "tip")}

    alone = {k: forces(b) for k, b in blob.items()}
    for k, f in alone.items():
        assert f[k] > 0.5
        assert all(abs(f[o]) < 1e-6 for o in f if o != k), (k, f)
    together = forces(sum(blob.values()))
    for k in together:
        # within 1 %: the patch boundaries between neighbouring grains move a little
        assert together[k] == pytest.approx(alone[k][k], rel=0.01)


def test_a_merged_patch_goes_where_its_loaded_grain_is(paper_triangle):
    """A loaded side grain 0.6 grain from a blunt apex (s = 0.5) and a weaker tip grain
    merge into one patch (closer than the peaks' separation). Its G^2-weighted centre
    lies inside the half-grain tip window, its peak (the loaded grain) outside: the
    patch is the side's. (With the centre the tip took its side chains' patches next to
    the apex: the paper-scale s = 0.5 tip read +19.9 % of its truth.)
    """
    geom = paper_triangle(0.5)
    shape = (300, 256)
    u, r, th = 127.3, 120.4, 0.0
    d_px = GRAIN_M / M_PER_PX
    regs = regions_for_frame(geom, u, r, th, M_PER_PX, GRAIN_M, shape)
    tip = geom.tip_point(th, (u * M_PER_PX, r * M_PER_PX)) / M_PER_PX
    s = 0.5
    side_dir = np.array([1.0, -s]) / math.hypot(1.0, s)
    out_right = np.array([s, 1.0]) / math.hypot(1.0, s)
    rr, cc = np.mgrid[0:shape[0], 0:shape[1]]

    def blob(c, amp):
        return amp * np.exp(-0.5 * ((cc - c[0]) ** 2 + (rr - c[1]) ** 2) / (0.22 * d_px) ** 2)

    side = blob(tip + 0.6 * d_px * side_dir + 0.5 * d_px * out_right, 1.0)
    weak_tip = blob(tip + np.array([0.0, 0.5 * d_px + 2.0]), 0.6)
    photo = Photoelastic(newton_per_g2=0.02, curve_g2=(0.05, 0.4, 2.3, 12.0, 50.0),
                         curve_force_N=(0.3, 0.48, 0.75, 1.2, 1.9), g2_range=(0.05, 50.0),
                         patch_px=d_px)
    res = region_forces((side + weak_tip).astype(np.float32), regs, photo)
    alone = region_forces(side.astype(np.float32), regs, photo)["right"].force_N
    # measured: right 1.014 N (the side grain alone 0.935), tip 0.028 N (the weak tip
    # grain's tail beyond the merged patch); by the centre the tip took 1.042 N
    assert res["right"].force_N > alone and res["tip"].force_N < 0.05 * res["right"].force_N
    assert res["left"].force_N < 1e-6


def test_region_forces_of_an_unloaded_frame_are_zero(synth_stack):
    """Pre-impact bed: noise only. Patches below the dead zone dropped: no force; read on
    the secant (the default): zero-mean noise, ~0.35 N per frame here (5 px per grain is
    coarse), its mean within its error (measured: +0.01 +- 0.08 N over 18 frames)."""
    scene = load_scene(synth_stack / "scene.toml")
    geom = IntruderGeometry(scene.intruder)
    frames = tifffile.imread(synth_stack / "frames.tif", key=range(0, 48))   # impact: 50
    bg = estimate_background(frames[:30], surface_row=scene.bed.surface_row)
    floor = g2_floor_map(bg.static, bg.illumination, fit_noise_model(frames[:30]),
                         static_variance_factor=MEDIAN_VARIANCE_FACTOR / 30)
    photo = Photoelastic(newton_per_g2=0.02, curve_g2=(0.05, 0.4, 2.3, 12.0),
                         curve_force_N=(0.3, 0.48, 0.75, 1.2), g2_range=(0.05, 12.0),
                         patch_px=10.4)
    # an imaginary intruder deep in the unloaded bed
    n = 18
    kw = dict(geom=geom, m_per_px=M_PER_PX, grain_diameter_m=GRAIN_M, background=bg,
              calibration=photo, g2_floor=floor)
    pose = (np.full(n, 127.0), np.full(n, 120.0), np.zeros(n))
    ff = frame_forces(frames[30:48], *pose, low_end="zero", **kw)
    assert np.abs(ff.F_z_N).max() < 0.35 and abs(ff.F_z_N.mean()) < 0.05
    ff = frame_forces(frames[30:48], *pose, **kw)
    sd = float(ff.F_z_N.std())
    assert 0.0 < sd < 0.5 and abs(ff.F_z_N.mean()) < 3.0 * sd / math.sqrt(n)
    res = region_forces(np.zeros((600, 300), np.float32),
                        regions_for_frame(geom, 127.0, 120.0, 0.0, M_PER_PX, GRAIN_M, (584, 256)),
                        photo)
    assert all(r.force_N == 0.0 and r.n_patches >= 1 for r in res.values())


@pytest.fixture(scope="module", params=["triangle_s0", "circle"])
def other_nose_stack(request, tmp_path_factory):
    """A short impact of a blunt or a round nose (the force band's arms meet differently)."""
    from photoimpact.synth.driver import scene_with_overrides, synthesize

    out = tmp_path_factory.mktemp(request.param)
    scene = scene_with_overrides(load_scene(f"pipelines/{request.param}.toml"), fps=20000.0,
                                 surface_row=40.0)
    synthesize(scene, 4.0, 5, out, duration_s=0.012, height_px=300, width_px=256,
               progress=False)
    return out


def test_fused_chunk_pass_equals_the_per_frame_stages(synth_stack):
    """measure_chunk gives exactly what regions + flatten + region_forces + counts give."""
    _check_fused_chunk(synth_stack, np.arange(80, 160, 8))


def test_fused_chunk_pass_equals_the_per_frame_stages_for_other_noses(other_nose_stack):
    """The same for a flat and a round nose: the force kernel flattens only the pixels its
    stencil reads, one run per arm of the band a row."""
    n = len(pd.read_csv(other_nose_stack / "truth.csv"))
    _check_fused_chunk(other_nose_stack, np.arange(n // 3, n, max(1, n // 15)))


def _check_fused_chunk(synth_stack, ks):
    from photoimpact.regions import default_force_margin_px
    from photoimpact.stages.flatten import bright_mask, flatten
    from photoimpact.stages.g2 import measure_chunk

    scene = load_scene(synth_stack / "scene.toml")
    geom = IntruderGeometry(scene.intruder)
    truth = pd.read_csv(synth_stack / "truth.csv")
    frames = tifffile.imread(synth_stack / "frames.tif")
    pre = frames[:max(10, int(np.argmax(truth.t_s.to_numpy() >= 0)) - 1)]
    bg = estimate_background(pre, surface_row=scene.bed.surface_row)
    floor = g2_floor_map(bg.static, bg.illumination, fit_noise_model(pre))
    photo = Photoelastic(newton_per_g2=0.02, curve_g2=(0.05, 0.4, 2.3, 12.0, 50.0),
                         curve_force_N=(0.3, 0.48, 0.75, 1.2, 1.9), g2_range=(0.05, 50.0),
                         patch_px=10.4)
    u, r, th = (truth[c].to_numpy()[ks] for c in ("u_com_px", "r_com_px", "theta_rad"))
    m = measure_chunk(frames[ks], u, r, th, geom=geom, m_per_px=M_PER_PX,
                      grain_diameter_m=GRAIN_M, background=bg, calibration=photo,
                      g2_floor=floor, bright_threshold=0.1, surface_row=scene.bed.surface_row)
    for j, k in enumerate(ks):
        regs = regions_for_frame(geom, u[j], r[j], th[j], M_PER_PX, GRAIN_M, frames.shape[1:],
                                 surface_row=scene.bed.surface_row)
        force_regs = regions_for_frame(geom, u[j], r[j], th[j], M_PER_PX, GRAIN_M,
                                       frames.shape[1:], surface_row=scene.bed.surface_row,
                                       margin_px=default_force_margin_px("dark"),
                                       names=("left", "right", "tip"))
        rows, cols = union_window(force_regs, frames.shape[1:])
        flat = flatten(frames[k], bg, rows, cols)
        res = region_forces(flat, force_regs, photo, origin=(rows.start, cols.start),
                            g2_floor=floor[rows, cols])
        assert ("tip" in res) == geom.has_tip
        for name in res:
            assert m[f"F_{name}_N"][j] == pytest.approx(res[name].force_N, abs=1e-12)
            assert m[f"g2_{name}"][j] == pytest.approx(res[name].g2_sum, rel=1e-12)
        assert m["F_z_N"][j] == pytest.approx(sum(x.fz_up_N for x in res.values()), abs=1e-12)
        zr, zc = union_window({n: regs[n] for n in ("edge", "cluster")}, frames.shape[1:], 0)
        bright = bright_mask(frames[k], bg, 0.1, zr, zc)
        assert m["n_bright_cluster"][j] == regs["cluster"].count(bright, (zr.start, zc.start))
        assert m["n_bright_edge"][j] == regs["edge"].count(bright, (zr.start, zc.start))
    assert m["F_z_N"].max() > 1.0          # the chunk does hold loaded frames
    # the same forces from a read-only chunk (as a memory map is), and the force kernel
    # compiled once per frame dtype whatever the chunk's flags (a cold compile is ~20 s)
    from photoimpact.stages.g2 import _chunk_kernel
    ro = frames[ks]
    ro.flags.writeable = False
    kw = dict(geom=geom, m_per_px=M_PER_PX, grain_diameter_m=GRAIN_M, background=bg,
              calibration=photo, g2_floor=floor, surface_row=scene.bed.surface_row)
    m2 = measure_chunk(ro, u, r, th, **kw)
    for key in ("F_left_N", "F_right_N", "F_tip_N", "F_z_N", "g2_left", "g2_right"):
        assert np.array_equal(m2[key], m[key], equal_nan=True)
    dtypes = [sig[0].dtype for sig in _chunk_kernel.signatures]
    assert len(dtypes) == len(set(dtypes))


def test_stencils_reading_the_dark_intruder_are_left_out(paper_triangle):
    """A G^2 stencil that reads the dark intruder (clipped to zero, no noise) is left
    out with its floor, which takes every pixel as bed; the bed's own noise does not
    trip the test (4 sigma: ~3e-5 of its pixels)."""
    from photoimpact.stages.g2 import (DARK_NOISE_SIGMAS, G2_PER_NOISE_VARIANCE_CLIPPED,
                                       dark_threshold_map)
    geom = paper_triangle(1.5)
    regs = regions_for_frame(geom, 127.3, 150.2, 0.05, M_PER_PX, GRAIN_M, (584, 256))
    reg = regs["left"]
    rows, cols = union_window({"left": reg}, (584, 256))
    floor = 0.5
    sigma = math.sqrt(floor / G2_PER_NOISE_VARIANCE_CLIPPED)
    assert dark_threshold_map(np.full((2, 2), floor))[0, 0] == pytest.approx(
        -DARK_NOISE_SIGMAS * sigma, rel=1e-6)
    rng = np.random.default_rng(3)
    bed = rng.normal(0.0, sigma, (584, 256))
    _, flo, _, _ = region_g2_profile(bed[rows, cols], reg, (rows.start, cols.start),
                                     g2_floor=floor)
    # noise: next to nothing out (a pixel past 4 sigma takes out the eight stencils
    # around it; one or two such pixels here)
    assert flo.sum() == pytest.approx(floor * reg.n_px, rel=0.01)
    c_mid = int(np.median(np.nonzero(reg.mask)[1])) + reg.cols.start
    dark = bed.copy()
    dark[:, :c_mid] = -50.0 * sigma                                 # the intruder, left half
    _, flo_d, _, _ = region_g2_profile(dark[rows, cols], reg, (rows.start, cols.start),
                                       g2_floor=floor)
    mask_cols = np.nonzero(reg.mask)[1] + reg.cols.start
    reads_dark = int(np.count_nonzero(mask_cols - 1 < c_mid))      # a read left of it is dark
    assert flo_d.sum() == pytest.approx(floor * (reg.n_px - reads_dark))


def test_noise_model_counted_medians_are_numpys():
    """Integer frames take the histogram medians: the same model as np.median's on the
    same values as floats, bit for bit (odd and even counts, skewed levels)."""
    from photoimpact.stages.g2 import fit_noise_model
    rng = np.random.default_rng(11)
    for n_frames, shape in ((2, (40, 50)), (5, (60, 33)), (16, (90, 64))):
        level = rng.uniform(50, 3000, shape)
        frames = rng.poisson(level, (n_frames, *shape)).astype(np.uint16)
        a = fit_noise_model(frames)
        b = fit_noise_model(frames.astype(np.float64))
        assert a == b
        assert a.gain == pytest.approx(1.0, rel=0.1)     # Poisson: variance = counts


def test_noise_model_of_constant_frames():
    """No level bin at all (every pixel alike): the plain variance, nothing counted."""
    from photoimpact.stages.g2 import fit_noise_model
    model = fit_noise_model(np.full((4, 20, 30), 1000, np.uint16))
    assert model.read_var == 0.0 and model.gain == 0.0
