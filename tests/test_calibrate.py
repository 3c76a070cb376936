"""``photoimpact calibrate`` end to end on synthetic calibration frames, and its bad input."""

import math

import cv2
import numpy as np
import pytest
import tifffile

from photoimpact.calibration import calibrate_files, fit_calibration
from photoimpact.cli import main
from photoimpact.errors import InputError
from photoimpact.scene import Photoelastic, load_calibration, load_scene
from photoimpact.stages.flatten import estimate_background
from photoimpact.stages.g2 import G2ToForce, g2_image
from photoimpact.synth.bed import make_packing
from photoimpact.synth.driver import CALIBRATION_FORCES_N
from photoimpact.synth.photoelastic import add_loaded_grains, draw_disks
from photoimpact.synth.render import Optics, Renderer

M_PER_PX = 5.0e-4
GRAIN_M = 0.0052
SURFACE_ROW = 30.0
H, W = 240, 256


@pytest.fixture(scope="module")
def calibration_set(tmp_path_factory):
    """Calibration frames as the synth driver makes them (2 unloaded, 16 loads; short
    force chains in the bed)."""
    rng = np.random.default_rng(11)
    packing = make_packing(W, H, SURFACE_ROW, M_PER_PX, rng)
    optics = Optics.for_scale(M_PER_PX)
    ren = Renderer(H, W, packing, SURFACE_ROW, optics, "dark", seed=5)
    idx = ren.calibration_chains()
    per_grain = [0.0, 0.0] + list(CALIBRATION_FORCES_N)
    frames = np.stack([ren.render_calibration(f, rng, idx) for f in per_grain])
    forces = np.array(per_grain) * len(idx)
    d = tmp_path_factory.mktemp("cal")
    tifffile.imwrite(d / "calibration.tif", frames)
    with open(d / "calibration.csv", "w") as fh:
        fh.write("frame,force_N\n" + "".join(f"{k},{float(f)!r}\n" for k, f in enumerate(forces)))
    (d / "scene.toml").write_text(
        "[camera]\nfps = 40000.0\nm_per_px = 0.0005\n[bed]\nsurface_row = 30.0\n"
        "grain_diameter_m = 0.0052\n[intruder]\nshape = \"triangle\"\nwidth_m = 0.0965\n"
        "slope = 1.5\narea_m2 = 0.0107\nmass_kg = 0.219\ntip_radius_m = 0.0015\n")
    return dict(dir=d, frames=frames, forces=forces, renderer=ren, idx=idx, optics=optics)


def photo_only_curve(optics, radius_px, loads, illumination_dn):
    """G2 of one grain's photoelastic light alone (loaded minus unloaded, blurred), in the
    flattening's units, averaged over 8 load angles and sub-pixel offsets."""
    side = 2 * int(math.ceil(radius_px)) + 15
    out = np.zeros(len(loads))
    for p in range(8):
        cen = np.array([[side / 2 + 0.37 * p % 1, side / 2 + 0.61 * p % 1]])
        base = np.full((side, side), optics.gap_dn, np.float32)
        draw_disks(base, 0, 0, cen, np.array([radius_px]), np.array([optics.grain_dn], np.float32))
        for k, f in enumerate(loads):
            img = base.copy()
            add_loaded_grains(img, 0, 0, cen, np.array([radius_px]), np.array([f]),
                              np.array([math.pi * p / 8]), np.array([0]), optics.f_sigma_N,
                              optics.photo_dn)
            diff = cv2.GaussianBlur(img - base, (0, 0), optics.blur_px)
            out[k] += g2_image(np.maximum(diff, 0) / illumination_dn).sum()
    return out / 8


def test_curve_recovers_the_renderers_grain_response(calibration_set):
    c = calibration_set
    photo, rep = fit_calibration(c["frames"], c["forces"], grain_diameter_m=GRAIN_M,
                                 m_per_px=M_PER_PX, surface_row=SURFACE_ROW)
    assert rep.n_grains == len(c["idx"])
    radii = c["renderer"].packing.radii_px[c["idx"].grain_idx]
    assert np.allclose(np.sort(rep.grain_radius_px), np.sort(radii), atol=1.0)
    # the curve: increasing, saturating, over the impact's range
    g, f = np.array(photo.curve_g2), np.array(photo.curve_force_N)
    assert np.all(np.diff(g) > 0) and np.all(np.diff(f) > 0)
    assert f[0] < 0.35 and f[-1] > 5.0
    assert rep.saturation_force_N is not None and 5.0 < rep.saturation_force_N < 12.0
    # the renderer's own photoelastic response (the two sizes in equal numbers),
    # in the flattening's units: counts / illumination, where the renderer's light
    # field multiplies its radiance
    o = c["optics"]
    ref = 0.5 * (photo_only_curve(o, 4.3, f, o.grain_dn) + photo_only_curve(o, 6.0, f, o.grain_dn))
    bg = estimate_background(c["frames"][:2], surface_row=SURFACE_ROW, min_pre_frames=1)
    cu, cr = np.round(c["renderer"].packing.centers_px[c["idx"].grain_idx]).astype(int).T
    units = np.mean((o.grain_dn * c["renderer"].illumination[cr, cu]
                     / bg.illumination[cr, cu]) ** 2)
    ratio = g / (ref * units)
    good = f >= 0.45
    # the shape within 15 % over the curve above 0.5 N, the scale within 20 %
    assert np.ptp(np.log(ratio[good])) < 2 * math.log(1.15)
    assert np.median(ratio[good]) == pytest.approx(1.0, abs=0.2)
    # strongly non-linear: G2 ~ F^3-4 at low load; the local slope grows tenfold
    assert 2.5 < rep.power_law_exponent < 4.5 and rep.slope_ratio > 10
    # the noise model's floor agrees with the measured floor away from the grains
    assert rep.model_floor_per_px == pytest.approx(np.mean(rep.floor_per_px), rel=0.03)
    # the linear factor's error over the range is large
    assert rep.linear_rms_rel > 0.3 and rep.linear_r2 < 0.98
    conv = G2ToForce(photo)
    assert np.allclose(conv.force(g), f)


def test_calibrate_command_writes_a_readable_calibration(calibration_set, tmp_path, capsys):
    d = calibration_set["dir"]
    out = tmp_path / "cal.toml"
    rc = main(["calibrate", str(d / "calibration.tif"), "--forces", str(d / "calibration.csv"),
               "--scene", str(d / "scene.toml"), "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "newton_per_g2" in text and "saturates" in text
    scene = load_calibration(out, load_scene(d / "scene.toml"))
    pe = scene.photoelastic
    assert pe.newton_per_g2 > 0 and len(pe.curve_g2) >= 6 and pe.patch_px == pytest.approx(10.4)
    assert pe.g2_range == (pe.curve_g2[0], pe.curve_g2[-1])
    assert [p.name for p in tmp_path.iterdir()] == ["cal.toml"]       # no temporary left
    import os
    import stat
    from photoimpact.outputs import UMASK
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o666 & ~UMASK       # lab-mates read it
    # the same through the library call the study uses, silently
    photo, rep = calibrate_files(d / "calibration.tif", d / "calibration.csv",
                                 d / "scene.toml", tmp_path / "again.toml", log=None)
    assert capsys.readouterr().out == "" and photo.curve_g2 == pe.curve_g2


def test_loads_csv_as_a_spreadsheet_saves_it(calibration_set, tmp_path):
    """A byte-order mark ("CSV UTF-8") and spaces after the commas read as the plain file
    (they were refused: "missing column 'frame'")."""
    from photoimpact.calibration import read_forces_csv
    d = calibration_set["dir"]
    plain = (d / "calibration.csv").read_text()
    n = len(plain.strip().splitlines()) - 1
    sheet = tmp_path / "sheet.csv"
    sheet.write_bytes(b"\xef\xbb\xbf" + plain.replace(",", ", ").encode())
    np.testing.assert_array_equal(read_forces_csv(sheet, n), read_forces_csv(d / "calibration.csv", n))


def _run(args, capsys):
    rc = main(args)
    err = capsys.readouterr().err.strip()
    return rc, err


def test_bad_input_is_one_line(calibration_set, tmp_path, capsys):
    c = calibration_set
    d = c["dir"]
    out = tmp_path / "cal.toml"
    base = ["calibrate", str(d / "calibration.tif"), "--scene", str(d / "scene.toml"),
            "--out", str(out)]
    cases = {}
    cases["missing csv"] = base + ["--forces", str(tmp_path / "nope.csv")]
    short = tmp_path / "short.csv"
    short.write_text("frame,force_N\n0,0\n1,0\n2,1.0\n")
    cases["rows"] = base + ["--forces", str(short)]
    cols = tmp_path / "cols.csv"
    cols.write_text("frame,load\n0,0\n")
    cases["columns"] = base + ["--forces", str(cols)]
    dec = tmp_path / "dec.csv"
    loads = np.r_[c["forces"][:2], c["forces"][2:][::-1]]         # loaded frames decreasing
    dec.write_text("frame,force_N\n" + "".join(f"{k},{f}\n" for k, f in enumerate(loads)))
    cases["not increasing"] = base + ["--forces", str(dec)]
    cases["missing frames"] = ["calibrate", str(tmp_path / "nope.tif"), "--scene",
                               str(d / "scene.toml"), "--out", str(out), "--forces",
                               str(d / "calibration.csv")]
    msgs = {}
    for name, args in cases.items():
        rc, err = _run(args, capsys)
        assert rc == 2, name
        assert err.startswith("error: ") and "\n" not in err, (name, err)
        msgs[name] = err
    assert "nope.csv" in msgs["missing csv"]
    assert "no load for frame 3" in msgs["rows"]
    assert "force_N" in msgs["columns"]
    assert "increase" in msgs["not increasing"]
    assert not out.exists()
    # frames with no loaded grain anywhere
    blank = np.repeat(c["frames"][:1], 5, axis=0)
    with pytest.raises(InputError, match="no loaded grain|does not rise"):
        fit_calibration(blank, np.array([0, 0, 1.0, 2.0, 3.0]), grain_diameter_m=GRAIN_M,
                        m_per_px=M_PER_PX, surface_row=SURFACE_ROW)
    with pytest.raises(InputError, match="unloaded"):
        fit_calibration(c["frames"][2:], c["forces"][2:], grain_diameter_m=GRAIN_M,
                        m_per_px=M_PER_PX, surface_row=SURFACE_ROW)


def test_noise_free_frames_calibrate_like_noisy_ones(calibration_set):
    """Calibration frames rendered without noise (``synth --no-noise``): the noise model is
    zero (its fit used to fail on them), and the curve agrees with the noisy frames' over
    the chains' loads, 0.75-5 N per grain (the grain-to-grain scatter of the 39 grains
    of the 13 calibration chains is the same on both: same grains and load axes)."""
    import dataclasses
    c = calibration_set
    ren = c["renderer"]
    quiet = Renderer(H, W, ren.packing, SURFACE_ROW, dataclasses.replace(c["optics"], noise=False),
                     "dark", seed=5)
    per_grain = [0.0, 0.0] + list(CALIBRATION_FORCES_N)
    rng = np.random.default_rng(3)
    frames = np.stack([quiet.render_calibration(f, rng, c["idx"]) for f in per_grain])
    photo, rep = fit_calibration(frames, np.array(per_grain) * len(c["idx"]),
                                 grain_diameter_m=GRAIN_M, m_per_px=M_PER_PX,
                                 surface_row=SURFACE_ROW)
    noisy, _ = fit_calibration(c["frames"], c["forces"], grain_diameter_m=GRAIN_M,
                               m_per_px=M_PER_PX, surface_row=SURFACE_ROW)
    assert rep.noise.gain == 0.0 and rep.noise.read_var < 0.2
    assert photo.curve_force_N[0] <= noisy.curve_force_N[0]      # no noise hides the low end
    for f in (0.7536, 1.1943, 1.8929, 3.0, 4.7547):
        assert np.min(np.abs(np.array(photo.curve_force_N) - f)) < 1e-9
        assert np.min(np.abs(np.array(noisy.curve_force_N) - f)) < 1e-9
        g_q = photo.curve_g2[int(np.argmin(np.abs(np.array(photo.curve_force_N) - f)))]
        g_n = noisy.curve_g2[int(np.argmin(np.abs(np.array(noisy.curve_force_N) - f)))]
        assert g_q == pytest.approx(g_n, rel=0.1), f


def test_curve_stops_where_g2_stops_rising():
    """A saturated top step (7.5 -> 19 N adding 1.4 % of G2, from a synthetic stack at
    0.5 mm/px) and a noise-level bottom step are left out of the curve; the inverse then
    reads a patch just above the top along the last informative secant (~7.7 N, not the
    ~19 N per 11 units of G2 the saturated step gave)."""
    from photoimpact.calibration import MIN_CURVE_LOG_SLOPE, _trim_flat_ends
    g = np.array([0.0102, 0.0103, 0.0387, 0.146, 0.712, 4.19, 21.4, 88.3, 250.6, 535.4, 756.5,
                  767.2])
    f = np.array([0.03, 0.0754, 0.119, 0.189, 0.3, 0.4755, 0.7536, 1.194, 1.893, 3.0, 4.755,
                  7.536, 18.93])[1:]
    cg, cf, n_top, n_bottom = _trim_flat_ends(g, f)
    assert (n_top, n_bottom) == (1, 1) and cf[-1] == 7.536 and cf[0] == 0.119
    slopes = np.diff(np.log(cg)) / np.diff(np.log(cf))
    assert slopes.min() >= MIN_CURVE_LOG_SLOPE
    conv = G2ToForce(Photoelastic(newton_per_g2=0.01, curve_g2=tuple(cg), curve_force_N=tuple(cf),
                                  g2_range=(cg[0], cg[-1]), patch_px=10.0))
    assert 7.536 < conv.force(767.2) < 8.0
    # a curve rising everywhere is kept whole
    assert _trim_flat_ends(cg, cf)[2:] == (0, 0)


@pytest.mark.parametrize("m_per_px", [7.5e-4, 1.0e-3])
def test_grains_of_calibration_chains_counted_at_coarse_scales(m_per_px):
    """At 5-7 px per grain the grains of a chain touch over necks of a pixel or less; the
    per-grain load (the frame's total over the grains counted) must still be the load
    each grain carries: a miscounted chain is left out rather than kept (on these frames
    at most one grain in ~60 is miscounted, 2 %; without the checks 6 % at 1 mm/px)."""
    h, w, surface = 240, 200, 50.0
    rng = np.random.default_rng(17)
    packing = make_packing(w, h, surface, m_per_px, rng)
    ren = Renderer(h, w, packing, surface, Optics.for_scale(m_per_px), "dark", seed=8)
    chains = ren.calibration_chains()
    per_grain = [0.0, 0.0] + list(CALIBRATION_FORCES_N)
    frames = np.stack([ren.render_calibration(f, rng, chains) for f in per_grain])
    photo, rep = fit_calibration(frames, np.array(per_grain) * len(chains),
                                 grain_diameter_m=GRAIN_M, m_per_px=m_per_px,
                                 surface_row=surface)
    assert rep.n_grains >= 0.6 * len(chains)
    np.testing.assert_allclose(rep.force_per_grain_N, CALIBRATION_FORCES_N, rtol=0.02)
