"""Background flattening: uneven light removed, same brightness meaning everywhere."""

from __future__ import annotations

import json
import warnings

import cv2
import numpy as np
import pytest
import scipy.ndimage as ndi

from photoimpact.stages.flatten import (Background, bright_mask, detect_surface_row,
                                        estimate_background, flatten)

# A bed seen as in the lab's dark-field videos (levels as fractions of the lit background).
H, W, SURFACE = 200, 320, 70
LIT_DN = 2000.0           # lit background at unit light [DN]
GRAIN = 0.19              # unloaded grain / lit
GRAIN_SPREAD = 0.08       # grain-to-grain r.m.s. spread
GAP = 0.07                # gaps between grains / lit
INTRUDER = 0.04           # dark intruder / lit
OFFSET_DN = 100.0         # camera black level
E_PER_DN = 4.0            # conversion gain
READ_DN = 2.5             # read noise
D_PX = (8.6, 12.0)        # bidisperse grain diameters [px] (4.3 and 6 mm at 0.5 mm/px)
SIGNAL = 0.5              # photoelastic light added on a loaded grain's disk / lit


def light_field(h=H, w=W):
    """Smooth uneven light: off-centre cos^4 fall-off times a tilt (0.6 to 1.25)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    r2 = ((x - 0.85 * w) ** 2 + (y - 0.1 * h) ** 2) / (0.9 * w) ** 2
    field = (1.0 + r2) ** -2 * (1.0 + 0.2 * x / w)
    lo, hi = field.min(), field.max()
    return 0.6 + 0.65 * (field - lo) / (hi - lo)


def grain_bed(rng, h=H, w=W, surface=SURFACE):
    """Transmission image: lit above the surface, dense bidisperse disks over dark gaps."""
    t = np.full((h, w), GAP, np.float32)
    t[:surface] = 1.0
    pitch = 10.4
    centres = []
    for j, y in enumerate(np.arange(surface + 5, h + pitch, pitch * np.sqrt(3) / 2)):
        for x in np.arange(-pitch + (j % 2) * pitch / 2, w + pitch, pitch):
            cx, cy = x + rng.uniform(-1, 1), y + rng.uniform(-1, 1)
            d = min(rng.choice(D_PX), pitch) * 0.95
            level = GRAIN * (1 + GRAIN_SPREAD * rng.standard_normal())
            cv2.circle(t, (int(cx * 16), int(cy * 16)), int(d / 2 * 16), float(level), -1,
                       cv2.LINE_AA, 4)
            centres.append((cx, cy, d / 2))
    t[:surface] = 1.0
    return cv2.GaussianBlur(t, (0, 0), 0.6), np.array(centres)


def camera(t, light, rng):
    electrons = np.clip(LIT_DN * light * t, 0, None) * E_PER_DN
    dn = OFFSET_DN + rng.poisson(electrons) / E_PER_DN + rng.normal(0, READ_DN, t.shape)
    return np.clip(np.round(dn), 0, 4095).astype(np.uint16)


def with_intruder(t, k):
    """A dark intruder hanging in the lit region, a third of the frame wide."""
    t = t.copy()
    top = 5 + k // 3
    t[top:SURFACE - 12 + k // 3, W // 3:2 * W // 3] = INTRUDER
    return t


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(7)
    t, centres = grain_bed(rng)
    light = light_field()
    pre = np.array([camera(with_intruder(t, k), light, rng) for k in range(20)])
    return dict(t=t, centres=centres, light=light, pre=pre, rng=rng)


@pytest.fixture(scope="module")
def background(scene):
    return estimate_background(scene["pre"], surface_row=SURFACE)


def _grains_in(centres, u_range, r_range):
    u, r = centres[:, 0], centres[:, 1]
    return centres[(u > u_range[0]) & (u < u_range[1]) & (r > r_range[0]) & (r < r_range[1])]


def test_signal_has_the_same_amplitude_under_dim_and_bright_light(scene, background):
    light, centres = scene["light"], scene["centres"]
    bed_rows = (SURFACE + 20, H - 15)
    dim = _grains_in(centres, (10, 70), bed_rows)
    bright = _grains_in(centres, (W - 70, W - 10), bed_rows)
    r_dim, r_bright = (np.mean([light[int(g[1]), int(g[0])] for g in gs]) for gs in (dim, bright))
    assert r_bright / r_dim > 1.3               # the light really is uneven there
    # the same photoelastic light on every chosen grain (a disk of radius 3.5 px)
    signal = np.zeros((H, W), np.float32)
    for u, r, _ in np.vstack([dim, bright]):
        cv2.circle(signal, (int(u * 16), int(r * 16)), int(3.5 * 16), SIGNAL, -1, cv2.LINE_AA, 4)
    frames = np.array([camera(scene["t"] + signal, light, scene["rng"]) for _ in range(6)])
    flat = flatten(frames, background).mean(axis=0)
    raw = frames.astype(np.float64).mean(axis=0) - background.static

    def amplitude(img, grains):
        return np.mean([img[int(r) - 2:int(r) + 3, int(u) - 2:int(u) + 3].mean()
                        for u, r, _ in grains])

    ratio_flat = amplitude(flat, bright) / amplitude(flat, dim)
    ratio_raw = amplitude(raw, bright) / amplitude(raw, dim)
    assert abs(ratio_raw - 1) > 0.25            # unflattened, the light dominates
    assert abs(ratio_flat - 1) < 0.03
    # flattened brightness is in units of the contrast of unloaded grains and gaps
    assert amplitude(flat, dim) == pytest.approx(SIGNAL / (GRAIN - GAP), rel=0.05)


def test_illumination_follows_the_light_and_black_level_is_found(scene, background):
    assert background.black_level == pytest.approx(OFFSET_DN, abs=10)
    ratio = background.illumination / scene["light"]
    bed = ratio[SURFACE + 10:] / ratio[SURFACE + 10:].mean()
    # the light varies by a factor of 2 over the bed; the field follows it to about
    # 1 % r.m.s. (a cubic log-polynomial cannot follow cos^4 exactly, and the grains'
    # levels spread by 8 %), worst in the last pixels of the corners
    assert bed.std() < 0.025
    lo, hi = np.percentile(bed, [5, 95])
    assert 0.965 < lo and hi < 1.035
    assert "median of 20" in background.method and "black level" in background.method


def test_unloaded_bed_flattens_to_noise(scene, background):
    frames = np.array([camera(scene["t"], scene["light"], scene["rng"]) for _ in range(4)])
    flat = flatten(frames, background)[:, SURFACE + 10:]
    assert abs(float(flat.mean())) < 0.01
    # what is left is the camera noise: compare with the noise of frame differences
    diff = (frames[1:].astype(np.float64) - frames[:-1]) / np.sqrt(2)
    noise = diff[:, SURFACE + 10:] * background.inv_illumination[SURFACE + 10:]
    assert flat.std() == pytest.approx(noise.std() * np.sqrt(1 + np.pi / (2 * 20)), rel=0.1)


def test_unit_does_not_depend_on_the_black_level(scene, background):
    """Under a uniform light no material's level tells the black level; the unit of
    flattened brightness (the grain-gap contrast) is the same as under uneven light."""
    rng = np.random.default_rng(5)
    frames = np.array([camera(scene["t"], np.ones((H, W)), rng) for _ in range(8)])
    bg = estimate_background(frames, surface_row=SURFACE)
    bed = bg.illumination[SURFACE + 10:]
    assert bed.max() / bed.min() < 1.03
    # the unit does not depend on the black level: the grain-gap contrast
    contrast = LIT_DN * (GRAIN - GAP)
    assert np.median(bed) == pytest.approx(contrast, rel=0.03)
    assert np.median(background.illumination[SURFACE + 10:] / scene["light"][SURFACE + 10:]) \
        == pytest.approx(contrast, rel=0.03)


def test_surface_row_detected(scene, background):
    found = detect_surface_row(background.static)
    assert abs(found - SURFACE) <= 6            # grains stick up to ~half a grain out


# ---------------------------------------------------------------------------------------------
# windows, dtypes, bright pixels


@pytest.fixture
def known_background():
    rng = np.random.default_rng(3)
    static = (rng.random((30, 50)) * 2000 + 500).astype(np.float32)
    illum = (np.linspace(300, 900, 50)[None, :] * np.ones((30, 1))).astype(np.float32)
    return Background(static=static, illumination=illum)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32, np.float64])
def test_flatten_is_exact_in_float_for_every_dtype(known_background, dtype):
    bg = known_background
    rng = np.random.default_rng(1)
    top = 255 if dtype == np.uint8 else 65535 if dtype == np.uint16 else 4000
    frames = (rng.random((3, 30, 50)) * top).astype(dtype)
    frames[0, 0, 0] = 0                          # far below the static scene: no wrap-around
    expected = (frames.astype(np.float64) - bg.static) / bg.illumination
    got = flatten(frames, bg)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    assert got[0, 0, 0] < 0


def test_flatten_windows(known_background):
    bg = known_background
    frames = (np.random.default_rng(2).random((4, 30, 50)) * 4000).astype(np.uint16)
    full = flatten(frames, bg)
    rows, cols = slice(5, 17), slice(20, 48)
    np.testing.assert_array_equal(flatten(frames, bg, rows, cols), full[:, rows, cols])
    # frames already cut to the window, one frame, and a reused output buffer
    np.testing.assert_array_equal(flatten(frames[:, rows, cols], bg, rows, cols),
                                  full[:, rows, cols])
    np.testing.assert_array_equal(flatten(frames[2], bg, rows, cols), full[2, rows, cols])
    out = np.empty((4, 12, 28), np.float32)
    assert flatten(frames, bg, rows, cols, out=out) is out
    np.testing.assert_array_equal(out, full[:, rows, cols])
    with pytest.raises(ValueError):
        flatten(frames[:, :10, :10], bg, rows, cols)


def test_bright_mask_finds_exactly_the_raised_pixels(known_background):
    bg = known_background
    threshold = 0.1
    rng = np.random.default_rng(4)
    # raise every pixel by a known multiple k of its local background brightness
    k = rng.choice([0.0, 0.05, 0.095, 0.105, 0.2, 1.0, -0.3], size=(2, 30, 50))
    frames = (bg.static + k * bg.illumination).astype(np.float32)
    expected = k > threshold
    np.testing.assert_array_equal(bright_mask(frames, bg, threshold), expected)
    rows, cols = slice(3, 25), slice(0, 31)
    np.testing.assert_array_equal(bright_mask(frames, bg, threshold, rows, cols),
                                  expected[:, rows, cols])
    np.testing.assert_array_equal(flatten(frames, bg) > threshold, expected)


def test_non_finite_frames_are_refused():
    frames = np.full((6, 40, 60), np.nan, np.float32)
    with pytest.raises(ValueError, match="NaN"):
        estimate_background(frames, surface_row=10)


def test_background_validates_its_fields():
    with pytest.raises(ValueError):
        Background(static=np.zeros((4, 5)), illumination=np.zeros((4, 5)))
    with pytest.raises(ValueError):
        Background(static=np.zeros((4, 5)), illumination=np.ones((5, 4)))


def test_fallback_with_too_few_pre_impact_frames(scene):
    """With 2 pre-impact frames the static scene comes from the whole stack, and says so."""
    rng = np.random.default_rng(11)
    t, light = scene["t"], scene["light"]
    # the intruder sweeps across the lit region: at any pixel it stays < 1/4 of the time
    stack = []
    for k in range(24):
        tk = t.copy()
        c0 = 10 * k
        tk[10:SURFACE - 10, c0:c0 + 40] = INTRUDER
        stack.append(camera(tk, light, rng))
    stack = np.array(stack)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        bg = estimate_background(stack[:2], all_frames=stack, surface_row=SURFACE)
    assert any("fallback" in str(w.message) for w in caught)
    assert bg.method.startswith("fallback")
    truth = OFFSET_DN + LIT_DN * light * t
    lit = (slice(15, SURFACE - 15), slice(None))
    # the intruder is gone from the lit region (it would be at 4 % of the lit level)
    assert np.all(bg.static[lit] > 0.9 * truth[lit])


# ---------------------------------------------------------------------------------------------
# on the synthetic world's own stacks


@pytest.fixture(scope="module")
def synth_run(tmp_path_factory):
    from photoimpact.scene import load_scene
    from photoimpact.synth.driver import scene_with_overrides, synthesize
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    scene = scene_with_overrides(load_scene(root / "pipelines" / "triangle_s1.5.toml"),
                                 fps=10000.0)
    out = tmp_path_factory.mktemp("synth") / "run"
    synthesize(scene, 3.5, 5, out, height_px=320, width_px=256, duration_s=0.002,
               progress=False)
    return out, scene


def test_synth_unloaded_bed_is_flat(synth_run):
    from photoimpact.frames import open_frames
    out, scene = synth_run
    world = json.loads((out / "world.json").read_text())
    impact = world["frame"]["impact_frame"]
    surface = int(scene.bed.surface_row)
    stack = open_frames(out / "frames.tif")
    n_bg = impact // 2
    bg = estimate_background(stack[:n_bg], surface_row=scene.bed.surface_row)
    # frames before impact not used for the background: unloaded, unmoved bed
    test = stack[n_bg:impact]
    flat = flatten(test, bg)[:, surface + 10:]
    # a grain under 3 N in the calibration frames (same bed, same light)
    cal = open_frames(out / "calibration.tif")
    k = int(np.argmin(np.abs(np.array(world["calibration"]["force_per_grain_N"]) - 3.0)))
    cal_flat = flatten(cal[k], bg)[surface + 10:]
    signal = float(np.mean(cal_flat[cal_flat > 0.2]))
    assert abs(float(flat.mean())) < 0.01
    assert flat.std() < signal / 10
    # and no texture of the bed is left: what remains is the camera's noise
    diff = (test[1:].astype(np.float64) - test[:-1])[:, surface + 10:] / np.sqrt(2)
    noise = (diff * bg.inv_illumination[surface + 10:]).std()
    assert flat.std() == pytest.approx(noise * np.sqrt(1 + np.pi / (2 * n_bg)), rel=0.15)


def test_synth_loaded_grains_are_equally_bright_everywhere(synth_run):
    """Calibration grains all carry the same load, scattered over the unevenly lit bed:
    flattened, each chain's summed brightness is the same; unflattened it follows the light.

    Each bright blob is a calibration chain of three grains of two sizes, so the blobs
    fall into area classes by their make-up (small ones only, ..., large ones only;
    areas ~5-15 % apart); chains of one class are compared."""
    from photoimpact.frames import open_frames
    out, scene = synth_run
    world = json.loads((out / "world.json").read_text())
    surface = int(scene.bed.surface_row)
    stack = open_frames(out / "frames.tif")
    bg = estimate_background(stack[:world["frame"]["impact_frame"]],
                             surface_row=scene.bed.surface_row)
    cal = open_frames(out / "calibration.tif")
    forces = np.array(world["calibration"]["force_per_grain_N"])
    for k in np.flatnonzero((forces > 2.5) & (forces < 6.0)):
        frame = cal[int(k)]
        flat = flatten(frame, bg)
        raw = frame.astype(np.float64) - bg.static
        flat[:surface + 5] = 0
        labels, n = ndi.label(ndi.binary_dilation(flat > 0.15, iterations=2))
        ids = np.arange(1, n + 1)
        area = ndi.sum(np.ones_like(flat), labels, ids)
        ids = ids[area > 30]
        area = area[ids - 1]
        flat_sum, raw_sum = ndi.sum(flat, labels, ids), ndi.sum(raw, labels, ids)
        order = np.argsort(area)
        # the classes: sorted areas split where one is more than 5 % above the last
        cuts = np.flatnonzero(area[order][1:] > 1.05 * area[order][:-1]) + 1
        classes = [c for c in np.split(order, cuts) if len(c) >= 4]
        assert len(classes) >= 2
        for size in classes:
            cv_flat = flat_sum[size].std() / flat_sum[size].mean()
            cv_raw = raw_sum[size].std() / raw_sum[size].mean()
            assert cv_flat < 0.03
            assert cv_raw > 2 * cv_flat


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.int32])
@pytest.mark.parametrize("n", [1, 2, 5, 16, 31, 32, 33])
def test_static_median_is_numpys(dtype, n):
    """The sorting network's per-pixel median is ``np.median``'s, value for value (ties,
    extremes of the dtype, odd and even counts)."""
    from photoimpact.stages.flatten import _median_frames
    info = np.iinfo(dtype)
    rng = np.random.default_rng(n)
    sub = rng.integers(info.min, int(info.max) + 1, size=(n, 9, 37)).astype(dtype)
    sub[:, 0] = sub[0, 0]                        # ties across every frame
    sub[:, 1, :5] = info.max                     # the extremes
    sub[:, 2, :5] = info.min
    sub[:, 3] = rng.integers(0, 3, size=(n, 37))  # few distinct values
    got = _median_frames(sub)
    assert got.dtype == np.float32
    assert np.array_equal(got, np.median(sub, axis=0).astype(np.float32))


def test_fast_median_is_numpys():
    """The illumination fit's median helper returns np.median's value and type (NaN too)."""
    from photoimpact.stages.flatten import _median1d
    rng = np.random.default_rng(5)
    for n in [1, 2, 3, 4, 7, 64, 255, 256]:
        a = rng.normal(size=n) * 1e3
        a[: n // 3] = np.round(a[: n // 3])          # ties
        assert _median1d(a) == np.median(a) and type(_median1d(a)) is type(np.median(a))
        a[-1] = np.nan
        assert np.isnan(_median1d(a)) and np.isnan(np.median(a))
