"""Force law: f(z), h(z) and h0 from exact synthetic trajectories (no video).

Truth: the world of ``test_fit_world`` (f = f0 + k z, h(z) rising to h0 = B0 I + h_tip
as the nose enters, an impact transient for blunt noses, coloured fluctuations of
the acceleration).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from photoimpact.fit import FitParams, fit_runs, load_runs
from photoimpact.fit.compare import group_force_law
from photoimpact.fit.forcelaw import (TrajectorySamples, common_slope, fit_force_law,
                                      linear_fit, plateau_start)
from test_fit_world import World, make_runs, simulate, triangle, truth, write_run

SPEEDS = [3.0, 3.4, 3.8, 4.2, 4.6, 5.0, 5.4, 5.8]


@pytest.fixture(scope="module")
def ensemble(tmp_path_factory):
    """Eight trajectories each of a flat nose (strong transient) and an s = 1.5 nose."""
    tmp = tmp_path_factory.mktemp("forcelaw")
    world = World()
    dirs, _ = make_runs(tmp, world, [triangle(0.0), triangle(1.5)], SPEEDS, seed0=10)
    runs, problems = load_runs(dirs)
    assert not problems
    return world, runs


def _group(runs, slope):
    from photoimpact.fit import group_runs
    return [g for g in group_runs(runs) if g.intruder.slope == slope][0]


def test_linear_fit_nearly_collinear():
    # v^2 all within 1e-3 m^2/s^2 of 1e4: the uncentred normal equations lose ~16 digits
    x = 1.0e4 + 1.0e-4 * np.arange(10)
    y = 2.0 + 0.5 * x
    f, h, f_err, h_err = linear_fit(x, y)
    assert h == pytest.approx(0.5, rel=1e-6)
    assert f == pytest.approx(2.0, abs=1e-3)
    assert np.isfinite(f_err) and np.isfinite(h_err)
    # noise: errors finite and the truth within 4 standard errors
    rng = np.random.default_rng(0)
    x = 25.0 + 1e-3 * rng.random(50)
    y = 2.0 + 0.5 * x + rng.normal(0, 1e-6, 50)
    f, h, f_err, h_err = linear_fit(x, y)
    assert abs(h - 0.5) < 4 * h_err and abs(f - 2.0) < 4 * f_err
    assert 0 < h_err < 1e-2


def test_force_law_nearly_collinear_speeds_stay_finite():
    """Trajectories whose speeds differ by 1e-4 m/s: with the spread check off, the bins
    are still fitted with finite numbers and the exact law comes back."""
    m, g, f0, k, h0 = 0.219, 9.81, 0.5, 40.0, 0.4
    samples = []
    for i in range(5):
        z = np.linspace(0.0, 0.05, 400)
        v = 4.0 + 1e-4 * i - 2.0 * z                       # nearly identical speeds
        a = g - (f0 + k * z + h0 * v * v) / m
        samples.append(TrajectorySamples(z, v, a))
    law = fit_force_law(samples, m, g, min_v2_range_m2_s2=0.0, z_plateau_m=0.01,
                        detect_plateau=False)
    assert len(law.z_m) == 10
    assert np.all(np.isfinite(law.h_kg_m)) and np.all(np.isfinite(law.f_N))
    assert np.allclose(law.h_kg_m, h0, rtol=1e-4)
    assert np.allclose(law.f_N, f0 + k * law.z_m, rtol=2e-3)
    assert law.h0_kg_m == pytest.approx(h0, rel=1e-5)


def test_f_h_h0_recovered(ensemble):
    world, runs = ensemble
    for slope in (0.0, 1.5):
        group = _group(runs, slope)
        law = group_force_law(group, FitParams())
        tr = truth(world, group.intruder)
        # h0 within the 3 %, and consistent with its error
        assert law.h0_kg_m == pytest.approx(tr["h0"], rel=0.03), slope
        assert abs(law.h0_kg_m - tr["h0"]) < 4 * law.h0_err_kg_m + 0.005 * tr["h0"]
        # f(z) within 10 % where n >= 4, beyond the first centimetre (f -> f0 = 0.5 N,
        # where 10 % is below the noise of one bin)
        f_true = world.f0_N + world.k_N_m * law.z_m
        use = (law.n >= 4) & (law.z_m > 0.01)
        rel = np.abs(law.f_N[use] / f_true[use] - 1)
        assert use.sum() > 20
        assert np.median(rel) < 0.05 and np.mean(rel < 0.10) > 0.8, (slope, np.median(rel))
        # h(z) on the plateau scatters about h0 by its errors
        plateau = law.z_m > law.z_plateau_m
        pull = (law.h_kg_m[plateau] - tr["h0"]) / law.h_err_kg_m[plateau]
        assert np.median(np.abs(pull)) < 2.0


def test_transient_is_left_out_of_h0(ensemble):
    """The flat nose's impact excess (1.5 h0 at z = 0, decaying over 1 cm) outlasts the
    nose's entry (z = 0 + 2 grains): the plateau must start deeper."""
    world, runs = ensemble
    group = _group(runs, 0.0)
    tr = truth(world, group.intruder)
    naive = group_force_law(group, FitParams())
    assert naive.z_plateau_m > 0.02
    assert any("transient" in m for m in naive.messages)
    samples = [TrajectorySamples(r.columns["z_m"][r.moving()], r.columns["vz_m_s"][r.moving()],
                                 r.columns["az_m_s2"][r.moving()]) for r in group.runs]
    fixed = fit_force_law(samples, group.mass_kg, group.gravity_m_s2, z_plateau_m=0.0104,
                          detect_plateau=False)
    assert fixed.h0_kg_m / tr["h0"] - 1 > 0.03           # biased by the transient
    assert abs(naive.h0_kg_m / tr["h0"] - 1) < 0.02      # detected and removed


def test_plateau_start_compares_each_window_with_the_rest():
    """Shallow bins that differ from the bins deeper than them move the plateau's start past
    them; bins within the tolerance of the rest do not. Exact slopes, with residuals
    orthogonal to v^2 (they set the errors, not the slopes)."""
    x = np.linspace(5.0, 30.0, 8)
    pattern = np.array([1.0, -1.0, -1.0, 1.0, 1.0, -1.0, -1.0, 1.0])  # sum 0, sum x 0

    def bins(h_values, amp=0.01):
        return ([x.copy() for _ in h_values],
                [1.0 + h * x + amp * pattern for h in h_values])

    plateau = [0.30] * 9
    assert common_slope(*bins(plateau))[0] == pytest.approx(0.30, rel=1e-12)
    assert plateau_start(*bins([0.33] * 3 + plateau)) == 3      # a 10 % excess: left out
    assert plateau_start(*bins([0.27] * 3 + plateau)) == 3      # 10 % below: left out too
    assert plateau_start(*bins([0.302] * 3 + plateau)) == 0     # within 1 %: kept
    assert plateau_start(*bins([0.33, 0.302] + plateau)) == 1   # only what differs
    assert plateau_start(*bins([0.33] * 2)) == 0                # too few bins to compare


def test_common_slope_is_the_sxx_weighted_mean():
    rng = np.random.default_rng(3)
    xs = [rng.uniform(5, 30, 6) for _ in range(4)]
    ys = [f + 0.3 * x + rng.normal(0, 0.05, 6) for f, x in zip((1, 2, 3, 4), xs)]
    h, err = common_slope(xs, ys)
    slopes = [linear_fit(x, y)[1] for x, y in zip(xs, ys)]
    sxx = [np.sum((x - x.mean()) ** 2) for x in xs]
    assert h == pytest.approx(np.average(slopes, weights=sxx), rel=1e-12)
    assert abs(h - 0.3) < 4 * err


def test_identical_v0_gives_clear_message(tmp_path):
    """All trajectories at the same v0: no v^2 spread in any bin; no crash, h0 unknown."""
    world = replace(World(), accel_noise_m_s2=0.5)
    dirs, _ = make_runs(tmp_path, world, [triangle(1.0)], [4.0, 4.0, 4.0, 4.0], seed0=40)
    runs, _ = load_runs(dirs)
    result = fit_runs(runs)
    law = result.groups[0].force_law
    assert len(law.z_m) == 0 and law.n_bins_no_spread > 10
    assert math.isnan(law.h0_kg_m)
    text = " ".join(result.groups[0].messages)
    assert "no spread of v^2" in text and "different impact speeds" in text
    assert "h0 are unknown" in text
    # the photoelastic drag is still measured, and B0 from it
    assert result.groups[0].photo.n_runs == 4
    assert result.b0.n_groups == 1 and result.b0.value == pytest.approx(7.6, rel=0.05)


def test_one_trajectory_only(tmp_path):
    world = World()
    cols, meta = simulate(world, triangle(2.0), 5.0, seed=7)
    write_run(tmp_path / "only", triangle(2.0), cols, meta)
    runs, problems = load_runs([tmp_path / "only"])
    result = fit_runs(runs)
    res = result.groups[0]
    assert len(res.force_law.z_m) == 0 and res.force_law.n_bins_few > 10
    assert any("fewer than 3 trajectories" in m for m in res.messages)
    tr = truth(world, triangle(2.0))
    assert res.photo.h_side_kg_m == pytest.approx(tr["h_side"], rel=0.10)
    # the rotation is measured without h0 (no error cut), the reason is noted
    assert res.n_lambda == 1
    assert any("without the error cut" in m for m in res.messages)


def test_h0_and_f_on_the_synth_truth():
    """The synthetic world of ``photoimpact synth`` (its own f ramp, h_sub and impact
    transient; B0 = 5, not the paper's): h0 and f(z) from its exact trajectories."""
    from photoimpact.geometry import IntruderGeometry
    from photoimpact.model import h0_model
    from photoimpact.synth.dynamics import WorldParameters
    from photoimpact.synth.dynamics import simulate as synth_simulate
    params = WorldParameters(b0_kg_m2=5.0)
    geom = IntruderGeometry(triangle(0.0))
    samples, laws = [], []
    for k, v0 in enumerate(np.linspace(2.5, 6.0, 6)):
        tr = synth_simulate(geom, float(v0), params, np.random.default_rng(k), fps=5000.0)
        fr = tr.frames()
        m = (fr["t_s"] >= 0) & (fr["t_s"] <= tr.t_stop_s)
        samples.append(TrajectorySamples(fr["z_m"][m], fr["vz_m_s"][m], fr["az_m_s2"][m]))
        laws.append(tr.law)
    law = fit_force_law(samples, geom.mass_kg, 9.81, z_plateau_m=2 * 0.0052)
    h0_true = h0_model(geom, 5.0, params.tip_law)
    assert law.h0_kg_m == pytest.approx(h0_true, rel=0.01)
    assert law.z_plateau_m > 0.03                      # past the 1.5 h0 transient
    f_true = np.array([laws[0].f(z) for z in law.z_m])
    use = (law.n >= 4) & (law.z_m > laws[0].f_ramp_m)
    assert use.sum() > 5
    assert np.all(np.abs(law.f_N[use] / f_true[use] - 1) < 0.10)


def test_entry_overshoot_tells_blunt_from_pointed(ensemble):
    """The flat nose's h(z) starts far above h0 (its impact transient), the s = 1.5 nose's
    rises onto it: only the pointed one has its photoelastic drag fitted from the entry."""
    from photoimpact.fit.compare import _photo_z_min, photo_from_entry, submerged_depth_m
    from photoimpact.fit.forcelaw import entry_overshoot
    world, runs = ensemble
    params = FitParams()
    for slope, blunt in ((0.0, True), (1.5, False)):
        group = _group(runs, slope)
        law = group_force_law(group, params)
        z_entry = submerged_depth_m(group) + params.h0_margin_grains * group.grain_diameter_m
        assert entry_overshoot(law, z_entry) == blunt
        assert photo_from_entry(group, params, law) == (not blunt)
        z_min = _photo_z_min(group, params, law)
        if blunt:
            assert z_min >= law.z_plateau_m
        else:
            assert z_min == pytest.approx(params.photo_entry_grains * group.grain_diameter_m)
            old = _photo_z_min(group, replace(params, photo_from_entry=False), law)
            assert old >= submerged_depth_m(group)
