"""Rotation: lambda+ from ln|theta| against z on exact synthetic trajectories.

The world's tilt obeys I_mom theta'' = tau(theta) v^2 with the collisional model's
torque (B0 and tip law of the world), so the growth rate with depth is the model's
lambda+ as long as the neglected term of Eq. (theta-dynamics2) is small.

The fit window starts a grain diameter past impact (as the study's fit does), not
at the nose's submersion; the two-mode fit carries the decaying mode.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from photoimpact.fit.forcelaw import linear_fit
from photoimpact.fit.rotation import (PAPER_MIN_TILT_RAD, PAPER_MIN_TILTED_DURATION_S,
                                      RotationParams, fit_modes, fit_rotation, group_lambda,
                                      lambda_error, mode_curve, tilt_noise_rad)
from test_fit_world import GRAIN_D_M, G, World, simulate, triangle, truth

#: The study's window start: one grain past impact (FitParams.rotation_start_grains).
Z_START_M = GRAIN_D_M


def _fit(world, intruder, cols, meta, params=RotationParams(), theta_key="theta_rad",
         z_min_m=Z_START_M):
    tr = truth(world, intruder)
    t = cols["t_s"]
    m = (t >= 0) & (t <= meta["t_stop_s"])
    f = world.f0_N + world.k_N_m * np.maximum(cols["z_m"][m], 0)
    return fit_rotation(t[m], cols["z_m"][m], cols[theta_key][m], cols["vz_m_s"][m],
                        v0_m_s=meta["v0_m_s"], params=params, h0_kg_m=tr["h0"],
                        mass_kg=intruder.mass_kg, gravity_m_s2=G, gamma_per_m2=tr["gamma"],
                        f_N=f, z_min_m=z_min_m)


@pytest.mark.parametrize("slope", [1.0, 2.0])
def test_lambda_plus_recovered(slope):
    world = World()
    it = triangle(slope)
    tr = truth(world, it)
    lams = []
    for k, v0 in enumerate((4.0, 5.0)):
        cols, meta = simulate(world, it, v0, seed=100 + k)
        fit = _fit(world, it, cols, meta)
        exact = _fit(world, it, cols, meta, theta_key="theta_true")
        assert fit.measured, fit.reason
        # the noisy tilt gives the noise-free trajectory's realised rate ...
        assert fit.lambda_plus_per_m == pytest.approx(exact.lambda_plus_per_m, rel=0.03)
        assert abs(fit.lambda_plus_per_m - exact.lambda_plus_per_m) < 5 * fit.lambda_err_per_m \
            + 0.01 * exact.lambda_plus_per_m
        # ... over a window that is long, from a grain past impact to before the slow-down
        assert fit.n_points >= 100
        zw = fit.z_m[fit.window]
        assert Z_START_M <= zw.min() < Z_START_M + 0.01
        assert np.all(np.abs(fit.error[fit.window]) <= RotationParams().max_lambda_error)
        assert zw.max() < meta["z_stop_m"]
        lams.append(fit.lambda_plus_per_m)
    # and the model's lambda+ within the 10 %
    assert np.mean(lams) == pytest.approx(tr["lambda_plus"], rel=0.10)


def test_theta_crossing_zero_gives_finite_fit():
    """Start tilted one way while turning the other: theta crosses zero, then grows."""
    world = replace(World(), growing_mode=False, omega0_rad_s=-2.0,
                    theta0_rad=math.radians(0.5))
    it = triangle(1.5)
    cols, meta = simulate(world, it, 5.0, seed=3, theta_sign=1.0)
    th = cols["theta_rad"][cols["t_s"] >= 0]
    assert th.max() > 0 > th.min()                        # it does cross
    fit = _fit(world, it, cols, meta)
    assert fit.measured, fit.reason
    assert np.all(np.isfinite(fit.ln_theta)) and np.all(np.isfinite(fit.z_m))
    assert math.isfinite(fit.lambda_plus_per_m) and math.isfinite(fit.lambda_err_per_m)
    # the fit lies after the last crossing, on theta's final sign
    t = cols["t_s"]
    m = (t >= 0) & (t <= meta["t_stop_s"])
    z, thm = cols["z_m"][m], cols["theta_rad"][m]
    last = np.flatnonzero(np.sign(thm[1:]) != np.sign(thm[:-1]))[-1]
    assert fit.z_m[fit.window].min() > z[last]
    # the realised rate of the noise-free tilt (the decaying mode, of the other sign,
    # still makes |theta| grow faster than lambda+ right after the crossing)
    exact = _fit(world, it, cols, meta, theta_key="theta_true")
    assert fit.lambda_plus_per_m == pytest.approx(exact.lambda_plus_per_m, rel=0.03)


def test_ln_theta_never_nan_on_noise_around_zero():
    """Pure noise about zero, then growth: no NaN/inf, whatever the sign changes."""
    rng = np.random.default_rng(1)
    z = np.linspace(0, 0.25, 2500)
    theta = 5e-3 * np.exp(12.0 * z) * (z > 0.05) + rng.normal(0, 5e-4, len(z))
    theta[::97] = 0.0                                      # exact zeros too
    v = np.linspace(5.0, 1.0, len(z))
    fit = fit_rotation(z / 4.0, z, theta, v, v0_m_s=5.0)
    assert fit.measured, fit.reason
    assert np.all(np.isfinite(fit.ln_theta))
    assert fit.lambda_plus_per_m == pytest.approx(12.0, rel=0.05)


def test_no_rotation_gives_reason():
    world = World()
    it = triangle(0.0)                  # J1 = 0: the flat nose barely turns
    fits = []
    for k, v0 in enumerate((3.0, 4.5, 5.5)):
        cols, meta = simulate(world, it, v0, seed=20 + k)
        fits.append(_fit(world, it, cols, meta))
    assert not any(f.measured for f in fits)
    assert "not above 3.5 m/s" in fits[0].reason
    assert all("does not rotate" in f.reason for f in fits[1:])
    assert all(math.isnan(x) for x in group_lambda(fits)[:3]) and group_lambda(fits)[3] == 0


def test_paper_selection_rejects_short_runs():
    """The paper's 75 ms above 10 deg cannot be met by a run that stops after ~110 ms
    and tilts late; the reason says so."""
    world = World()
    it = triangle(1.5)
    cols, meta = simulate(world, it, 5.0, seed=5)
    paper = RotationParams(min_tilt_rad=math.radians(10.0), min_tilted_duration_s=0.075)
    fit = _fit(world, it, cols, meta, params=paper)
    assert not fit.measured and "ms with |theta| > 10 deg, need 75 ms" in fit.reason


def test_tilt_noise_estimate():
    rng = np.random.default_rng(2)
    z = np.linspace(0, 0.2, 4000)
    theta = 0.01 * np.exp(10 * z) + rng.normal(0, 1e-3, len(z))
    assert tilt_noise_rad(theta) == pytest.approx(1e-3, rel=0.1)
    assert tilt_noise_rad(np.zeros(2)) == 0.0


def test_lambda_error_estimate():
    m, h0, gamma = 0.219, 0.4, 130.0
    z = np.array([0.05, 0.1, 0.2, 0.2])
    v = np.array([5.0, 4.0, 1.0, 0.0])
    # f = m g: the neglected term vanishes
    err = lambda_error(z, v, h0_kg_m=h0, mass_kg=m, gravity_m_s2=G, gamma_per_m2=gamma,
                       f_N=np.full(4, m * G))
    assert np.allclose(err[:3], 0.0, atol=1e-12) and np.isinf(err[3])
    # f > m g at low speed: lambda' > lambda, growing as v falls
    err = lambda_error(z[:3], v[:3], h0_kg_m=h0, mass_kg=m, gravity_m_s2=G,
                       gamma_per_m2=gamma, f_N=np.full(3, 2 * m * G))
    assert np.all(np.diff(err) > 0) and err[0] > 0


# ---------------------------------------------------------------------------
# the two-mode fit and the window, pinned on exact trajectories

@pytest.mark.parametrize("slope", [1.0, 3.0])
def test_two_mode_fit_from_rest_in_tilt(slope):
    """An entry with a small tilt and no tilt rate starts on both modes,
    theta_0-/theta_0+ = lambda+/|lambda-|; the two-mode fit from a grain past impact
    gives the model's lambda+ within 10 %, where the straight line reads low."""
    world = replace(World(), growing_mode=False)
    it = triangle(slope)
    tr = truth(world, it)
    cols, meta = simulate(world, it, 6.0, seed=11)
    fit = _fit(world, it, cols, meta)
    exact = _fit(world, it, cols, meta, theta_key="theta_true")
    assert fit.measured and fit.method == "two_mode"
    assert fit.lambda_plus_per_m == pytest.approx(exact.lambda_plus_per_m, rel=0.02)
    assert fit.lambda_plus_per_m == pytest.approx(tr["lambda_plus"], rel=0.10)
    assert fit.line_lambda_per_m < 0.9 * fit.lambda_plus_per_m
    assert fit.mode_ratio == pytest.approx(tr["lambda_plus"] / -tr["lambda_minus"], rel=0.15)
    # the window is not held back to the nose's submersion (s = 3: 14.2 cm)
    z0, z1 = fit.z_window_m
    assert Z_START_M <= z0 < Z_START_M + 0.002 and z1 > tr["z_sub"]
    # the fitted curve follows the true tilt over the window (2 % rms in |theta|)
    zw = exact.z_m[exact.window]
    resid = exact.curve(zw) - exact.ln_theta[exact.window]
    assert np.sqrt(np.mean(resid ** 2)) < 0.02


def test_window_ends_where_the_error_estimate_passes_the_cut():
    """On a bed whose static force outgrows m g (k = 110 N/m) the window ends at the
    first sample past the cut, and deeper for a looser cut."""
    world = replace(World(), growing_mode=False, k_N_m=110.0)
    it = triangle(2.0)
    cols, meta = simulate(world, it, 6.0, seed=11)
    ends = []
    for cut in (0.2, 0.3, 0.5):
        fit = _fit(world, it, cols, meta, params=RotationParams(max_lambda_error=cut))
        assert fit.measured, fit.reason
        assert np.all(np.abs(fit.error[fit.window]) <= cut)
        assert abs(fit.error[fit.window.stop]) > cut      # the next sample is past it
        ends.append(fit.z_window_m[1])
    assert ends[0] < ends[1] < ends[2] < meta["z_stop_m"]


def test_window_starts_at_z_min():
    world = replace(World(), growing_mode=False)
    it = triangle(2.0)
    cols, meta = simulate(world, it, 6.0, seed=11)
    z_min = 0.04
    fit = _fit(world, it, cols, meta, z_min_m=z_min)
    z0 = fit.z_window_m[0]
    step = 6.0 / world.fps                               # depth between frames at most
    assert z_min <= z0 < z_min + step


def test_fit_modes_exact_robust_and_its_error():
    z = np.linspace(0.01, 0.15, 600)
    lam, c, ratio, ln_a = 12.0, 2.0, 1.3, -4.5
    y = mode_curve(z - z[0], ln_a, lam, ratio, c)
    exact = fit_modes(z, y, c_per_m=c)
    assert exact.lambda_plus_per_m == pytest.approx(lam, rel=1e-6)
    assert exact.ratio == pytest.approx(ratio, rel=1e-5)
    # a few wild tilt readings do not pull the robust fit
    rng = np.random.default_rng(4)
    bad = y + rng.normal(0, 0.01, len(z))
    idx = rng.choice(len(z), 18, replace=False)
    bad[idx] += rng.choice([-0.5, 0.5], len(idx))
    robust = fit_modes(z, bad, c_per_m=c, noise_ln=0.01)
    assert robust.lambda_plus_per_m == pytest.approx(lam, rel=0.02)
    # the standard error matches the scatter over noise draws (white noise: no inflation)
    lams, errs = [], []
    for seed in range(30):
        noisy = y + np.random.default_rng(100 + seed).normal(0, 0.02, len(z))
        f = fit_modes(z, noisy, c_per_m=c, noise_ln=0.02)
        lams.append(f.lambda_plus_per_m)
        errs.append(f.lambda_err_per_m)
    assert np.std(lams, ddof=1) == pytest.approx(np.mean(errs), rel=0.35)
    assert abs(np.mean(lams) - lam) < 3 * np.mean(errs) / math.sqrt(30) + 0.01


def test_correlated_residuals_widen_the_error():
    """Smooth (serially correlated) deviations carry less information than white ones."""
    z = np.linspace(0.01, 0.15, 600)
    y = mode_curve(z - z[0], -4.5, 12.0, 0.0, 2.0)
    rng = np.random.default_rng(5)
    white = rng.normal(0, 0.02, len(z))
    smooth = np.convolve(rng.normal(0, 0.02, len(z) + 40), np.ones(41) / math.sqrt(41),
                         mode="valid")
    fw = fit_modes(z, y + white, c_per_m=None, noise_ln=0.02)
    fs = fit_modes(z, y + smooth, c_per_m=None, noise_ln=0.02)
    assert fs.residual_correlation > 0.9 > 0.2 > abs(fw.residual_correlation)
    assert fs.lambda_err_per_m > 3 * fw.lambda_err_per_m


def test_line_method_and_the_fallback_without_h0():
    world = World()
    it = triangle(2.0)
    cols, meta = simulate(world, it, 5.0, seed=3)
    line = _fit(world, it, cols, meta, params=RotationParams(method="line"))
    assert line.measured and line.method == "line" and line.mode_ratio == 0.0
    zw, lw = line.z_m[line.window], line.ln_theta[line.window]
    # (robust: within 1 % of least squares on a tilt without outliers)
    assert line.lambda_plus_per_m == pytest.approx(linear_fit(zw, lw)[1], rel=0.01)
    # h0 unknown: no error cut and no lambda- to tie, so the straight line
    t = cols["t_s"]
    m = (t >= 0) & (t <= meta["t_stop_s"])
    bare = fit_rotation(t[m], cols["z_m"][m], cols["theta_rad"][m], cols["vz_m_s"][m],
                        v0_m_s=5.0, z_min_m=Z_START_M)
    assert bare.measured and bare.method == "line" and len(bare.error) == 0
    with pytest.raises(ValueError, match="rotation method"):
        RotationParams(method="cubic")


@pytest.mark.parametrize("fps", [10000.0, 40000.0])
def test_tilted_duration_is_a_time_not_a_frame_count(fps):
    """The same trajectory at two frame rates: kept or rejected by the same time above
    the tilt threshold; the paper's pair is 75 ms above 10 deg."""
    assert RotationParams.paper().min_tilted_duration_s == PAPER_MIN_TILTED_DURATION_S == 0.075
    assert RotationParams.paper().min_tilt_rad == PAPER_MIN_TILT_RAD
    world = replace(World(), fps=fps)
    it = triangle(2.0)
    cols, meta = simulate(world, it, 6.0, seed=8)
    t = cols["t_s"]
    m = (t >= 0) & (t <= meta["t_stop_s"])
    tilt = math.radians(3.0)
    above = np.abs(cols["theta_true"][m]) > tilt
    tilted_s = float(np.count_nonzero(above)) / fps          # ~30-40 ms here
    assert tilted_s > 0.02
    keep = _fit(world, it, cols, meta, params=RotationParams(
        min_tilt_rad=tilt, min_tilted_duration_s=round(tilted_s, 3) - 0.003))
    drop = _fit(world, it, cols, meta, params=RotationParams(
        min_tilt_rad=tilt, min_tilted_duration_s=round(tilted_s, 3) + 0.003))
    assert keep.measured, keep.reason
    assert not drop.measured and "ms with |theta| > 3 deg, need" in drop.reason
