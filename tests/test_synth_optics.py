"""Tests of the synthetic camera: photoelastic field, G^2 curve, intruder, light, noise, TIFF."""

from __future__ import annotations

import math

import numpy as np
import pytest
import tifffile

from photoimpact.geometry import IntruderGeometry, _polygon_mass_properties, rotation_matrix
from photoimpact.scene import Intruder
from photoimpact.synth.bed import Packing, make_packing
from photoimpact.synth.photoelastic import (F_SIGMA_N, SPRITE_ANGLE_STEPS, FringeSprites,
                                            add_loaded_grains, f_sigma_for_scale,
                                            fringe_intensity, g2_image, grain_g2_curve,
                                            pixel_average_intensity, stress_difference)
from photoimpact.synth.render import (Optics, Renderer, illumination_field, polygon_coverage,
                                      write_tiff_stack)

M_PER_PX = 5.0e-4
EMPTY = Packing(np.zeros((0, 2)), np.zeros(0))
NO_GRAINS = (np.zeros(0, np.int64), np.zeros(0), np.zeros(0))


def _frocht(x, y, radius):
    """Textbook Cartesian stresses of a disk loaded along y (Frocht; Timoshenko &
    Goodier, Sec. 41), times t / F: independent of the Flamant-sum implementation."""
    r1 = x ** 2 + (radius - y) ** 2
    r2 = x ** 2 + (radius + y) ** 2
    c = 2.0 / math.pi
    sx = -c * ((radius - y) * x ** 2 / r1 ** 2 + (radius + y) * x ** 2 / r2 ** 2 - 0.5 / radius)
    sy = -c * ((radius - y) ** 3 / r1 ** 2 + (radius + y) ** 3 / r2 ** 2 - 0.5 / radius)
    txy = c * ((radius - y) ** 2 * x / r1 ** 2 - (radius + y) ** 2 * x / r2 ** 2)
    return np.sqrt((sx - sy) ** 2 + 4 * txy ** 2)


def _disk_points(radius, n=400, seed=0):
    p = np.random.default_rng(seed).uniform(-radius, radius, (n, 2))
    return p[np.hypot(*p.T) < 0.95 * radius]


# ---------------------------------------------------------------------------
# the stress field

def test_stress_difference_matches_frocht_and_centre_value():
    radius = 5.0
    p = _disk_points(radius)
    s = stress_difference(p[:, 0], p[:, 1], radius, math.pi / 2)
    np.testing.assert_allclose(s, _frocht(p[:, 0], p[:, 1], radius), rtol=1e-9)
    # 8 F / (pi t D) at the centre
    assert stress_difference(0.0, 0.0, radius) == pytest.approx(4 / (math.pi * radius), rel=1e-12)


def test_stress_difference_symmetric_and_scales_as_one_over_r():
    radius = 4.3
    p = _disk_points(radius, seed=1)
    x, y = p[:, 0], p[:, 1]
    s = stress_difference(x, y, radius, 0.0)
    # mirror symmetric about the load axis and about the perpendicular diameter
    np.testing.assert_allclose(stress_difference(x, -y, radius, 0.0), s, rtol=1e-10)
    np.testing.assert_allclose(stress_difference(-x, y, radius, 0.0), s, rtol=1e-10)
    # rotating the load axis rotates the field
    a = 0.7
    xr, yr = x * math.cos(a) - y * math.sin(a), x * math.sin(a) + y * math.cos(a)
    np.testing.assert_allclose(stress_difference(xr, yr, radius, a), s, rtol=1e-9)
    # S(lx, ly; l R) = S(x, y; R) / l
    for lam in (0.5, 2.0, 3.7):
        np.testing.assert_allclose(stress_difference(lam * x, lam * y, lam * radius, 0.0),
                                   s / lam, rtol=1e-10)
    # moving the disk moves the field
    np.testing.assert_allclose(stress_difference(x + 3.2, y - 1.1, radius, 0.0,
                                                 center=(3.2, -1.1)), s, rtol=1e-9)


def test_intensity_bounded_and_pixel_average_close_to_sensor():
    radius, angle, centre = 5.0, 0.3, (0.2, -0.3)
    for force in (0.0, 0.3, 3.0, 30.0, 300.0):
        img = pixel_average_intensity(radius, force, angle, centre, shape=(15, 15),
                                      origin=(-7, -7))
        assert img.min() >= 0.0 and img.max() <= 1.0
        p = _disk_points(radius, seed=2)
        i_pt = fringe_intensity(force, stress_difference(p[:, 0], p[:, 1], radius))
        assert i_pt.min() >= 0.0 and i_pt.max() <= 1.0
    # against a 32 x 32 supersampled sensor: far closer than point sampling
    force = 10.0 * F_SIGMA_N  # fringes finer than a pixel over much of the disk
    n = 32
    sub = (np.arange(n) + 0.5) / n - 0.5
    exact = np.zeros((15, 15))
    point = np.zeros((15, 15))
    for i in range(15):
        for j in range(15):
            uu, rr = np.meshgrid(j - 7 + sub, i - 7 + sub)
            s = stress_difference(uu, rr, radius, angle, center=centre)
            inside = np.hypot(uu - centre[0], rr - centre[1]) < radius
            exact[i, j] = (fringe_intensity(force, s) * inside).mean()
            s0 = stress_difference(j - 7.0, i - 7.0, radius, angle, center=centre)
            point[i, j] = fringe_intensity(force, s0) * inside.mean()
    ours = pixel_average_intensity(radius, force, angle, centre, shape=(15, 15), origin=(-7, -7))
    err = np.abs(ours - exact).mean()
    assert err < 0.015
    assert err < 0.25 * np.abs(point - exact).mean()
    assert ours.sum() == pytest.approx(exact.sum(), rel=0.05)


def test_loads_on_one_grain_superpose():
    centers = np.array([[10.3, 9.8]])
    radii = np.array([5.0])
    one = np.zeros((21, 21), np.float32)
    two = np.zeros((21, 21), np.float32)
    add_loaded_grains(one, 0, 0, centers, radii, [3.0], [0.4], [0], F_SIGMA_N, 1.0)
    # the same axis (either direction) twice: the stresses add up to one load of the sum
    add_loaded_grains(two, 0, 0, centers, radii, [1.0, 2.0], [0.4, 0.4 + math.pi], [0, 0],
                      F_SIGMA_N, 1.0)
    np.testing.assert_allclose(two, one, atol=1e-6)
    # two crossed loads: bounded, and not the sum of two separate pictures
    cross = np.zeros((21, 21), np.float32)
    add_loaded_grains(cross, 0, 0, centers, radii, [5.0, 5.0], [0.0, math.pi / 2], [0, 0],
                      F_SIGMA_N, 1.0)
    assert cross.max() <= 1.0


def test_cached_sprites_draw_what_the_direct_kernel_draws():
    packing = make_packing(120, 80, 10.0, M_PER_PX, np.random.default_rng(3))
    rng = np.random.default_rng(4)
    sprites = FringeSprites(packing.centers_px, packing.radii_px, F_SIGMA_N, slots=40)
    frames = [np.arange(0, 30), np.arange(20, 50), np.arange(0, 30)]  # 2nd frame overflows
    for k, grains in enumerate(frames):
        idx = np.concatenate([grains, grains[:3]])  # three grains under two loads
        steps = rng.integers(0, SPRITE_ANGLE_STEPS, len(idx))
        # on the cache's angle grid, either way along the axis
        angles = steps * math.pi / SPRITE_ANGLE_STEPS + math.pi * rng.integers(0, 2, len(idx))
        forces = rng.uniform(0.1, 8.0, len(idx))
        direct = np.zeros((80, 120), np.float32)
        add_loaded_grains(direct, 0, 0, packing.centers_px, packing.radii_px, forces, angles,
                          idx, F_SIGMA_N, 1000.0)
        img = np.zeros((80, 120), np.float32)
        sprites.draw(img, forces, angles, idx, 1000.0)
        np.testing.assert_allclose(img, direct, atol=0.05)
        assert direct.max() > 500.0
    assert len(sprites._slot) <= 40


def test_bad_loads_are_refused():
    renderer, packing = _small_renderer()
    n = len(packing)
    with pytest.raises(ValueError):
        renderer.render([], np.array([n]), np.array([1.0]), np.array([0.0]),
                        np.random.default_rng(0))
    with pytest.raises(ValueError):
        renderer.render([], np.array([0]), np.array([1.0]), np.array([np.nan]),
                        np.random.default_rng(0))
    with pytest.raises(ValueError):
        renderer.render([], np.array([0, 1]), np.array([1.0]), np.array([0.0]),
                        np.random.default_rng(0))


def test_f_sigma_scales_with_pixel_size():
    assert f_sigma_for_scale(F_SIGMA_N, 2.5e-4) == pytest.approx(F_SIGMA_N / 2)
    assert Optics.for_scale(1.0e-3).f_sigma_N == pytest.approx(2 * F_SIGMA_N)


# ---------------------------------------------------------------------------
# G^2

def test_g2_stencil_on_a_ramp_and_a_step():
    u = np.arange(12, dtype=float)
    ramp = np.tile(0.5 * u, (10, 1))  # slope 0.5 per px along u
    g2 = g2_image(ramp)
    # dh = 1, dv = 0, both diagonals = 1: 1/4 + 1/8 + 1/8
    np.testing.assert_allclose(g2, 0.5)
    step = np.zeros((9, 9))
    step[:, 5:] = 1.0
    g = g2_image(step)
    assert g.shape == (7, 7)
    np.testing.assert_allclose(g[:, 3], 0.5)   # column 4 sees the step from both sides
    np.testing.assert_allclose(g[:, [0, 1, 2, 5, 6]], 0.0)
    assert g2_image(np.full((5, 5), 4000, np.uint16)).max() == 0.0  # no integer overflow
    big = np.zeros((5, 5), np.uint16)
    big[:, 3:] = 4095
    assert g2_image(big).max() == pytest.approx(0.5 * 4095 ** 2)


@pytest.mark.parametrize("radius_px", [4.3, 6.0])  # 4.3 mm and 6 mm grains at 0.5 mm/px
def test_grain_g2_rises_over_impact_range_then_saturates(radius_px):
    optics = Optics()
    rising = np.geomspace(0.05, 5.0, 12)  # the impact's chain forces [N]
    high = np.array([10.0, 20.0, 40.0, 100.0])
    g = grain_g2_curve(optics, radius_px, np.concatenate([[0.0], rising, high]),
                       subtract_unloaded=True)
    g0, g_rise, g_high = g[0], g[1:1 + len(rising)], g[1 + len(rising):]
    assert abs(g0) < 1e-12
    # rises at every step of x1.52 in force by at least x1.4 (log-slope > 0.8)
    assert np.all(g_rise[1:] / g_rise[:-1] > 1.4)
    assert g_rise[-1] > 5.0  # (lit level)^2 per grain: well above camera noise (~0.01)
    # saturated above: log-slope below 0.5 between 10, 20, 40 and 100 N, and at 100 N
    # no more than at 10 N
    slopes = np.log(g_high[1:] / g_high[:-1]) / np.log(high[1:] / high[:-1])
    assert np.all(slopes < 0.5)
    assert g_high[-1] < g_high[0]
    assert g_high.max() < 2.0 * g_rise[-1]


# ---------------------------------------------------------------------------
# the intruder

def _geom(**kw):
    base = dict(shape="triangle", width_m=0.0965, area_m2=0.0107, mass_kg=0.219,
                slope=1.5, tip_radius_m=0.0015)
    base.update(kw)
    return IntruderGeometry(Intruder(**base))


def _outline_px(geom, theta, com_px):
    return geom.outline_body / M_PER_PX @ rotation_matrix(theta).T + np.asarray(com_px)


def test_polygon_coverage_is_exact():
    square = np.array([[1.3, 2.2], [7.7, 2.2], [7.7, 5.9], [1.3, 5.9]])
    cov = polygon_coverage(square, (10, 10))
    assert cov.sum() == pytest.approx(6.4 * 3.7, rel=1e-12)
    assert cov[3, 3] == 1.0 and cov[3, 1] == pytest.approx(0.2) and cov[2, 4] == pytest.approx(0.3)
    # partly outside the frame: only the visible part counts
    off = np.array([[-3.3, 2.2], [7.7, 2.2], [7.7, 15.9], [-3.3, 15.9]])
    assert polygon_coverage(off, (10, 10)).sum() == pytest.approx(8.2 * 7.3, rel=1e-12)
    top_right = np.array([[-3.0, -4.0], [14.0, -4.0], [14.0, 5.0], [-3.0, 5.0]])
    assert polygon_coverage(top_right, (10, 10)).sum() == pytest.approx(10.0 * 5.5, rel=1e-12)
    assert polygon_coverage(square + [50.0, 0.0], (10, 10)).sum() == 0.0
    # orientation does not matter; averaging two polygons halves the coverage
    np.testing.assert_allclose(polygon_coverage(square[::-1], (10, 10)), cov)
    far = square + [100.0, 0.0]
    np.testing.assert_allclose(polygon_coverage([square, far], (10, 10)), 0.5 * cov)


@pytest.mark.parametrize("shape", [dict(), dict(shape="ellipse", slope=None, tip_radius_m=None,
                                                nose_length_m=0.03)])
def test_rendered_intruder_centroid_and_area(shape):
    geom = _geom(**shape)
    optics = Optics(illumination_variation=0.0, noise=False)
    renderer = Renderer(420, 300, EMPTY, 1000.0, optics, "dark", seed=1)  # all lit
    com = np.array([150.37, 190.81])
    theta = 0.13
    outlines = [_outline_px(geom, theta, com + [0.05 * k, 0.3 * k]) for k in range(10)]
    frame = renderer.render(outlines, *NO_GRAINS, np.random.default_rng(0)).astype(float)
    lit = optics.lit_dn + optics.offset_dn
    dark = optics.intruder_dark_dn + optics.offset_dn
    w = (lit - frame) / (lit - dark)
    uu, rr = np.meshgrid(np.arange(300), np.arange(420))
    area = w.sum()
    props = [_polygon_mass_properties(p) for p in outlines]
    true_area = np.mean([p[0] for p in props])
    true_c = np.mean([[p[1], p[2]] for p in props], axis=0)
    assert true_area == pytest.approx(geom.area_m2 / M_PER_PX ** 2, rel=1e-3)
    assert area == pytest.approx(true_area, rel=1e-3)
    assert abs((w * uu).sum() / area - true_c[0]) < 0.02
    assert abs((w * rr).sum() / area - true_c[1]) < 0.02


def test_motion_blur_conserves_the_mean_and_smears_the_edge():
    geom = _geom()
    optics = Optics(illumination_variation=0.0, noise=False)
    packing = make_packing(200, 260, 80.0, M_PER_PX, np.random.default_rng(4))
    renderer = Renderer(260, 200, packing, 80.0, optics, "bright", seed=2)
    outlines = [_outline_px(geom, 0.02, (100.2, 40.0 + 1.5 * k)) for k in range(8)]
    blurred = renderer.scene_image(outlines, *NO_GRAINS).astype(float)
    singles = [renderer.scene_image([o], *NO_GRAINS).astype(float) for o in outlines]
    mean_single = np.mean(singles, axis=0)
    assert blurred.mean() == pytest.approx(mean_single.mean(), abs=1e-3)
    np.testing.assert_allclose(blurred, mean_single, atol=1e-2)
    # the tip's leading edge is spread over the 10.5 px of travel
    col = blurred[:, 100]
    partial = (col > optics.grain_dn * 1.6) & (col < optics.intruder_bright_dn * 0.95)
    assert partial.sum() >= 8


def test_grains_under_the_intruder_are_hidden():
    geom = _geom()
    optics = Optics(illumination_variation=0.0, noise=False, blur_px=0.0)
    packing = make_packing(300, 300, 60.0, M_PER_PX, np.random.default_rng(5))
    renderer = Renderer(300, 300, packing, 60.0, optics, "dark", seed=3)
    outline = _outline_px(geom, 0.0, (150.0, 80.0))
    cover = polygon_coverage(outline, (300, 300))
    all_grains = np.arange(len(packing))
    img = renderer.scene_image([outline], all_grains, np.full(len(packing), 3.0),
                               np.zeros(len(packing)))
    np.testing.assert_allclose(img[cover == 1.0], optics.intruder_dark_dn, atol=1e-3)
    loaded = img[(cover == 0.0)] - renderer.bed[(cover == 0.0)]
    assert loaded.max() > 0.5 * optics.photo_dn  # the chains show outside the intruder


# ---------------------------------------------------------------------------
# the camera

def _small_renderer(seed=7, **optics):
    packing = make_packing(160, 96, 30.0, M_PER_PX, np.random.default_rng(seed))
    return Renderer(96, 160, packing, 30.0, Optics(**optics), "dark", seed=seed), packing


def test_frames_are_12_bit_uint16_and_reproducible():
    renderer, packing = _small_renderer()
    geom = _geom()
    outlines = [_outline_px(geom, 0.1, (80.0, -60.0 + k)) for k in range(5)]
    idx = np.arange(0, len(packing), 3)
    forces = np.full(len(idx), 500.0)  # far beyond saturation: bright everywhere
    angles = np.linspace(0, 3, len(idx))

    def frame(noise_seed):
        return renderer.render(outlines, idx, forces, angles, np.random.default_rng(noise_seed))

    a, b, c = frame(1), frame(1), frame(2)
    assert a.dtype == np.uint16 and a.shape == (96, 160)
    assert a.max() <= 4095
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)
    # a second renderer with the same seed draws the same frame
    again, _ = _small_renderer()
    np.testing.assert_array_equal(again.render(outlines, idx, forces, angles,
                                               np.random.default_rng(1)), a)
    # saturating light clips at the 12-bit ceiling
    hot, _ = _small_renderer(lit_dn=5000.0)
    assert hot.render([], *NO_GRAINS, np.random.default_rng(0)).max() == 4095


def test_noise_is_poisson_gaussian():
    optics = Optics(illumination_variation=0.0, blur_px=0.0)
    renderer = Renderer(200, 300, EMPTY, 1000.0, optics, "dark", seed=0)
    frame = renderer.render([], *NO_GRAINS, np.random.default_rng(3)).astype(float)
    signal = optics.lit_dn
    assert frame.mean() == pytest.approx(optics.offset_dn + signal, abs=0.5)
    expected_var = signal / optics.electrons_per_dn + optics.read_noise_dn ** 2
    assert frame.var() == pytest.approx(expected_var, rel=0.03)
    # no spatial correlation of the noise (without optical blur)
    d = frame - frame.mean()
    assert abs((d[:, 1:] * d[:, :-1]).mean() / d.var()) < 0.02


def test_illumination_uneven_and_smooth():
    field = illumination_field(256, 584, 0.25, np.random.default_rng(9))
    assert (field.max() - field.min()) / (field.max() + field.min()) == pytest.approx(0.25,
                                                                                      rel=1e-3)
    assert field.max() / field.min() > 1.5
    # smooth: second differences tiny against the variation
    f = field.astype(float)
    assert np.abs(np.diff(f, 2, axis=0)).max() < 1e-4
    assert np.abs(np.diff(f, 2, axis=1)).max() < 1e-4
    assert np.abs(np.diff(f, axis=1)).max() < 5e-3
    # and the camera applies it: the lit region above the bed follows the field
    optics = Optics(noise=False)
    packing = make_packing(584, 256, 120.0, M_PER_PX, np.random.default_rng(1))
    renderer = Renderer(256, 584, packing, 120.0, optics, "dark", seed=4)
    frame = renderer.render([], *NO_GRAINS, np.random.default_rng(0)).astype(float)
    lit = frame[5:100] - optics.offset_dn
    ratio = lit / (optics.lit_dn * renderer.illumination[5:100])
    assert np.abs(ratio - 1).max() < 1e-3
    assert (lit.max() - lit.min()) / (lit.max() + lit.min()) > 0.2


# ---------------------------------------------------------------------------
# calibration frames and TIFF stacks

def test_calibration_chains_straight_separated_both_sizes_and_loaded():
    """Calibration loads are carried by short straight chains of grains in contact, every
    grain loaded along the chain (end grains too, as inside a longer chain), the chains
    apart from each other, and the light only on their grains."""
    from photoimpact.synth.render import CALIBRATION_CHAIN_GRAINS, CALIBRATION_CHAIN_MIN_COS
    packing = make_packing(584, 256, 60.0, M_PER_PX, np.random.default_rng(2))
    optics = Optics(noise=False)
    renderer = Renderer(256, 584, packing, 60.0, optics, "dark", seed=5)
    ch = renderer.calibration_chains()
    idx = ch.grain_idx
    c, r = packing.centers_px[idx], packing.radii_px[idx]
    n_chains = ch.chain.max() + 1
    assert n_chains >= 12 and len(idx) == CALIBRATION_CHAIN_GRAINS * n_chains
    assert len(np.unique(idx)) == len(idx)
    small = r < r.mean()
    assert 0.3 < small.mean() < 0.7
    for k in range(n_chains):
        g = idx[ch.chain == k]
        a = ch.load_angle_rad[ch.chain == k]
        for i, j in zip(g[:-1], g[1:]):
            assert j in packing.neighbours(i)                   # grains in contact
        step = np.diff(packing.centers_px[g], axis=0)
        step /= np.hypot(*step.T)[:, None]
        axis = step.mean(axis=0) / np.hypot(*step.mean(axis=0))
        assert np.all(step @ axis >= CALIBRATION_CHAIN_MIN_COS)  # straight
        # every load axis along the chain (within 35 deg), the end grains' included
        assert np.all(np.abs(np.cos(a) * axis[0] + np.sin(a) * axis[1]) > math.cos(0.61))
    other = ch.chain[:, None] != ch.chain[None]
    gaps = np.hypot(*(c[:, None] - c[None]).transpose(2, 0, 1)) - r[:, None] - r[None]
    assert gaps[other].min() >= 2.0 * 2 * packing.radii_px.max() - 1e-9
    assert np.all(c[:, 1] - r > 60.0)
    unloaded = renderer.render_calibration(0.0, np.random.default_rng(1)).astype(float)
    loaded = renderer.render_calibration(3.0, np.random.default_rng(1)).astype(float)
    np.testing.assert_array_equal(unloaded, renderer.render([], *NO_GRAINS,
                                                            np.random.default_rng(1)))
    diff = loaded - unloaded
    near = np.zeros(diff.shape, bool)
    uu, rr = np.meshgrid(np.arange(584), np.arange(256))
    for (cu, cr), rad in zip(c, r):
        near |= np.hypot(uu - cu, rr - cr) < rad + 3
    assert np.abs(diff[~near]).max() <= 1.0  # light only on the calibration grains
    assert diff[near].sum() > 0
    g2_diff = g2_image(loaded / optics.lit_dn).sum() - g2_image(unloaded / optics.lit_dn).sum()
    assert g2_diff > 0


def test_write_tiff_stack_one_page_per_frame_memmap_and_atomic(tmp_path):
    frames = [np.full((8, 12), k, np.uint16) for k in range(5)]
    path = tmp_path / "frames.tif"
    assert write_tiff_stack(path, frames, description="synthetic") == 5
    with tifffile.TiffFile(path) as tif:
        assert len(tif.pages) == 5
        assert tif.pages[0].compression == 1  # uncompressed
    mm = tifffile.memmap(path)
    assert mm.shape == (5, 8, 12) and mm.dtype == np.uint16
    np.testing.assert_array_equal(mm[3], frames[3])
    del mm

    def failing():
        yield frames[0]
        raise RuntimeError("renderer failed")

    bad = tmp_path / "bad.tif"
    with pytest.raises(RuntimeError):
        write_tiff_stack(bad, failing())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames.tif"]
    with pytest.raises(ValueError):
        write_tiff_stack(bad, [frames[0], np.zeros((3, 3), np.uint16)])
    assert not bad.exists()
