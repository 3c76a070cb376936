"""Rotation: lambda+ from ln|theta| against z on exact synthetic trajectories.

The world's tilt obeys I_mom theta'' = tau(theta) v^2 with the collisional model's
torque (B0 and tip law of the world), so the growth rate with depth is the model's
lambda+ as long as the neglected term of Eq. (theta-dynamics2) is small.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from photoimpact.fit.rotation import (RotationParams, fit_rotation, group_lambda,
                                      lambda_error, tilt_noise_rad)
from test_fit_world import G, World, simulate, triangle, truth


def _fit(world, intruder, cols, meta, params=RotationParams(), theta_key="theta_rad"):
    tr = truth(world, intruder)
    t = cols["t_s"]
    m = (t >= 0) & (t <= meta["t_stop_s"])
    f = world.f0_N + world.k_N_m * np.maximum(cols["z_m"][m], 0)
    return fit_rotation(t[m], cols["z_m"][m], cols[theta_key][m], cols["vz_m_s"][m],
                        v0_m_s=meta["v0_m_s"], params=params, h0_kg_m=tr["h0"],
                        mass_kg=intruder.mass_kg, gravity_m_s2=G, gamma_per_m2=tr["gamma"],
                        f_N=f, z_min_m=tr["z_sub"] + 2 * 0.0052)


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
        # ... over a window that is long, after the nose's entry and before the slow-down
        assert fit.n_points >= 100
        zw = fit.z_m[fit.window]
        assert zw.min() >= tr["z_sub"] + 2 * 0.0052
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
