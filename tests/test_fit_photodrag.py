"""Photoelastic drag: low-passed forces against v^2 through the origin, per section."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from photoimpact.fit.photodrag import (SideModel, lowpass, photo_drag_group, photo_drag_run,
                                       range_speed_limit, slope_through_origin)
from test_fit_world import World, simulate, triangle, truth, ellipse

QUIET = replace(World(), force_fluct=0.0)


def _run(world, it, v0, seed, **kw):
    cols, meta = simulate(world, it, v0, seed=seed)
    tr = truth(world, it)
    t = cols["t_s"]
    m = (t >= 0) & (t <= meta["t_stop_s"])
    args = dict(f_z_N=cols["F_z_N"][m], f_tip_N=cols["F_tip_N"][m], theta_rad=cols["theta_rad"][m],
                side_model=SideModel(tr["geom"]), has_tip=it.has_tip,
                z_min_m=tr["z_sub"] + 0.0104)
    args.update(kw)
    for key in list(args):
        if key.startswith("f_") and isinstance(args[key], str):      # column by name
            args[key] = cols[args[key]][m]
    return tr, cols, photo_drag_run(t[m], cols["z_m"][m], cols["vz_m_s"][m], **args)


@pytest.mark.parametrize("slope", [1.0, 2.0])   # no impact transient (aspect >= 1)
def test_exact_forces_give_the_model_drag(slope):
    """Without fluctuations the sides give B0 I and the tip h_tip, even though the
    intruder tilts by tens of degrees during the fit window (tilt correction)."""
    it = triangle(slope)
    tr, cols, r = _run(QUIET, it, 5.0, seed=4)
    assert r.reason == "" and r.n_points > 100
    assert r.h_side_kg_m == pytest.approx(tr["h_side"], rel=2e-3)
    assert r.h_tip_kg_m == pytest.approx(tr["h_tip"], rel=2e-3)
    assert r.h_total_kg_m == pytest.approx(tr["h0"], rel=2e-3)


def test_tilt_correction_matters_for_pointed_noses():
    it = triangle(2.0)
    tr, cols, r = _run(QUIET, it, 5.5, seed=4, tilt_correction=False)
    tilt = np.degrees(np.abs(cols["theta_true"][cols["vz_m_s"] > 2.5]).max())
    assert tilt > 5
    assert r.h_side_kg_m > 1.05 * tr["h_side"]            # the tilted sides push up more


def test_sides_from_normal_forces_match_fz():
    """A run with only F_left/F_right (no F_z): their vertical parts from the model's
    normals at the measured tilt give the same drag."""
    it = triangle(1.0)
    tr, cols, r_fz = _run(World(), it, 4.5, seed=9)
    _, _, r_lr = _run(World(), it, 4.5, seed=9, f_z_N=None, f_left_N="F_left_N",
                      f_right_N="F_right_N")
    assert r_lr.h_side_kg_m == pytest.approx(r_fz.h_side_kg_m, rel=1e-3)
    assert r_lr.h_total_kg_m == pytest.approx(r_fz.h_total_kg_m, rel=1e-3)


def test_group_mean_within_targets():
    """Eight fluctuating trajectories: sides within 5 %, tip within 15 %."""
    world = World()
    for it in (triangle(1.0), ellipse(0.0965)):
        runs = [_run(world, it, v0, seed=50 + k)[2]
                for k, v0 in enumerate(np.linspace(3.4, 5.8, 8))]
        g = photo_drag_group(runs)
        tr = truth(world, it)
        assert g.n_runs >= 7
        assert g.h_side_kg_m == pytest.approx(tr["h_side"], rel=0.05)
        assert abs(g.h_side_kg_m - tr["h_side"]) < 4 * g.h_side_err_kg_m
        if it.has_tip:
            assert g.h_tip_kg_m == pytest.approx(tr["h_tip"], rel=0.15)
        else:
            assert g.h_tip_kg_m == 0.0


def test_slow_or_shallow_runs_are_reported():
    it = triangle(3.0)                  # the nose is 14 cm long
    _, _, r = _run(World(), it, 2.6, seed=1)
    assert r.reason.startswith("only") and "periods of the 500 Hz low-pass" in r.reason
    assert np.isnan(r.h_side_kg_m)
    _, _, r = _run(World(), it, 4.0, seed=1, f_z_N=None, f_tip_N=None)
    assert r.reason == "no photoelastic force columns"


@pytest.mark.parametrize("fps", [10000.0, 40000.0])
def test_fit_window_shorter_than_two_lowpass_periods_is_left_out(fps):
    """The shortest window is a duration (two periods of the 500 Hz low-pass, 4 ms),
    whatever the frame rate: a 3 ms stretch faster than 2.5 m/s is reported, a 6 ms
    one is fitted (exact forces: the slope is h)."""
    h = 0.4
    for window_s, fitted in ((3.0e-3, False), (6.0e-3, True)):
        t = np.arange(int(round(0.02 * fps))) / fps
        vz = np.where(t < window_s, 3.0, 2.0)            # fast for window_s only
        z = 0.05 + np.cumsum(vz) / fps
        r = photo_drag_run(t, z, vz, f_z_N=h * vz ** 2, has_tip=False)
        assert (r.reason == "") == fitted, r.reason
        if fitted:
            assert r.h_side_kg_m == pytest.approx(h, rel=0.05)
        else:
            assert f"need {int(np.ceil(2.0 / (500.0 / fps)))} (2 periods" in r.reason


def test_short_windows_of_several_runs_are_fitted_together():
    """Windows shorter than one fit needs (3 ms of 4) are left out one by one, but two or
    more together are one more member of the group's mean; one alone is not. Exact
    forces of two drags: the pooled slope lies between them, and the mean counts the
    long run and the pool once each."""
    fps, h_long, h_short = 40000.0, 0.4, 0.6

    def run(window_s, h):
        t = np.arange(int(round(0.02 * fps))) / fps
        vz = np.where(t < window_s, 3.0 + 10.0 * t, 2.0)
        z = 0.05 + np.cumsum(vz) / fps
        return photo_drag_run(t, z, vz, f_z_N=h * vz ** 2, has_tip=False)

    long_run, short = run(6.0e-3, h_long), [run(3.0e-3, h_short) for _ in range(3)]
    assert long_run.reason == "" and all(r.reason and r.pool for r in short)
    g = photo_drag_group([long_run] + short)
    assert (g.n_runs, g.n_pooled) == (1, 3)
    pooled = slope_through_origin(np.concatenate([r.pool["side"][0] for r in short]),
                                  np.concatenate([r.pool["side"][1] for r in short]))[0]
    assert pooled == pytest.approx(h_short, rel=0.05)
    assert g.h_side_kg_m == pytest.approx(0.5 * (long_run.h_side_kg_m + pooled), rel=1e-9)
    g = photo_drag_group([long_run, short[0]])
    assert (g.n_runs, g.n_pooled) == (1, 0)
    assert g.h_side_kg_m == pytest.approx(long_run.h_side_kg_m, rel=1e-9)
    tiny = run(0.1e-3, h_short)                      # 4 samples: fewer than min_points
    assert tiny.pool is None


def test_lowpass_and_slope():
    t = np.arange(4000) / 40000.0
    slow = np.sin(2 * np.pi * 20 * t)
    noisy = slow + np.random.default_rng(0).normal(0, 0.5, len(t))
    out = lowpass(t, noisy, 500.0)
    assert np.std(out - slow) < 0.2 * np.std(noisy - slow)   # ~sqrt(500 Hz / 20 kHz)
    assert np.allclose(lowpass(t, slow, 500.0)[200:-200], slow[200:-200], atol=2e-3)
    with_nan = noisy.copy()
    with_nan[100:110] = np.nan
    assert np.all(np.isfinite(lowpass(t, with_nan, 500.0)))
    k, err = slope_through_origin(np.array([1.0, 2.0, 3.0]), np.array([2.0, 4.0, 6.0]))
    assert k == pytest.approx(2.0) and err == pytest.approx(0.0, abs=1e-12)


def _saturated(force, cap_N):
    """A G^2 reading that stops growing above ``cap_N`` (flag: above the range)."""
    return np.minimum(force, cap_N), force > cap_N


def _limit(cols, m, flags, z_min):
    """The speed limit of one run's flags (a group of one)."""
    deep = cols["z_m"][m] >= z_min
    dt = float(np.median(np.diff(cols["t_s"])))
    return range_speed_limit(cols["vz_m_s"][m][deep], flags[deep], dt)


def test_fit_keeps_to_the_calibrated_range():
    """Forces that saturate early (fast) read low; the window then ends below the
    speed at which they left the range, and the slope comes back to the model's,
    sides and tip each with their own limit (a saturated tip does not cut the
    sides' window)."""
    it = triangle(1.0)
    cols, meta = simulate(QUIET, it, 6.0, seed=4)
    tr = truth(QUIET, it)
    t = cols["t_s"]
    m = (t >= 0) & (t <= meta["t_stop_s"])
    z_min = tr["z_sub"] + 0.0104
    side_true = cols["F_z_N"][m] - cols["F_tip_N"][m]
    fast = (cols["vz_m_s"][m] > 2.5) & (cols["z_m"][m] > z_min)
    side, side_flag = _saturated(side_true, float(np.percentile(side_true[fast], 60)))
    tip_true = cols["F_tip_N"][m]
    tip, tip_flag = _saturated(tip_true, float(np.percentile(tip_true[fast], 80)))
    args = dict(f_z_N=side + tip, f_tip_N=tip, theta_rad=cols["theta_rad"][m],
                side_model=SideModel(tr["geom"]), has_tip=True, z_min_m=z_min)
    blind = photo_drag_run(t[m], cols["z_m"][m], cols["vz_m_s"][m], **args)
    side_limit = _limit(cols, m, side_flag, z_min)
    tip_limit = _limit(cols, m, tip_flag, z_min)
    assert 2.5 < side_limit < tip_limit < cols["vz_m_s"][m].max()
    seen = photo_drag_run(t[m], cols["z_m"][m], cols["vz_m_s"][m],
                          side_max_speed_m_s=side_limit, **args)
    assert blind.h_side_kg_m < 0.95 * tr["h_side"]            # saturation reads low
    assert seen.h_side_kg_m == pytest.approx(tr["h_side"], rel=5e-3)
    assert seen.n_out_of_range_cut > 0 and seen.max_speed_m_s < side_limit
    assert seen.tip_n_out_of_range_cut == 0
    both = photo_drag_run(t[m], cols["z_m"][m], cols["vz_m_s"][m], side_max_speed_m_s=side_limit,
                          tip_max_speed_m_s=tip_limit, **args)
    assert both.h_side_kg_m == seen.h_side_kg_m                # the tip's limit: its own window
    assert both.tip_n_out_of_range_cut > 0
    assert both.h_tip_kg_m == pytest.approx(tr["h_tip"], rel=5e-3)


def test_speed_limit_keeps_the_fluctuations_as_they_came():
    """Fluctuating forces whose G^2 saturates above a fixed force: the flags come in
    bursts, when a run's force happens to be high. A limit on speed from the pooled
    runs keeps each run's window regardless of its own bursts, and the group's drag
    stays within 3 % of the truth."""
    it = triangle(1.0)                              # no impact transient (aspect >= 1)
    world = replace(World(), force_fluct=0.4)
    tr = truth(world, it)
    z_min = tr["z_sub"] + 0.0104
    cap_N = tr["h_side"] * 3.3 ** 2 * 1.3           # reached near 3.3 m/s on a high burst
    runs, pooled = [], ([], [], [])
    for k, v0 in enumerate(np.linspace(4.0, 6.0, 16)):
        cols, meta = simulate(world, it, v0, seed=300 + k)
        t = cols["t_s"]
        m = (t >= 0) & (t <= meta["t_stop_s"])
        read, flag = _saturated(cols["F_z_N"][m] - cols["F_tip_N"][m], cap_N)
        runs.append((t[m], cols["z_m"][m], cols["vz_m_s"][m], read, flag))
        deep = cols["z_m"][m] >= z_min
        pooled[0].append(cols["vz_m_s"][m][deep])
        pooled[1].append(flag[deep])
        pooled[2].append(np.full(int(deep.sum()), float(np.median(np.diff(t)))))
    limit = range_speed_limit(*(np.concatenate(p) for p in pooled))
    assert 2.75 <= limit <= 4.0
    g = photo_drag_group([photo_drag_run(t, z, vz, f_z_N=read, has_tip=False, z_min_m=z_min,
                                         side_max_speed_m_s=limit)
                          for t, z, vz, read, _ in runs])
    assert g.n_runs >= 12
    assert g.h_side_kg_m == pytest.approx(tr["h_side"], rel=0.03)


def test_forces_out_of_range_down_to_the_slowest_give_a_reason():
    it = triangle(1.0)
    cols, meta = simulate(QUIET, it, 4.0, seed=4)
    tr = truth(QUIET, it)
    t = cols["t_s"]
    m = (t >= 0) & (t <= meta["t_stop_s"])
    limit = _limit(cols, m, np.ones(int(m.sum()), bool), tr["z_sub"])
    assert limit == 2.5
    r = photo_drag_run(t[m], cols["z_m"][m], cols["vz_m_s"][m], f_z_N=cols["F_z_N"][m],
                       f_tip_N=cols["F_tip_N"][m], has_tip=True, z_min_m=tr["z_sub"],
                       side_max_speed_m_s=limit)
    assert np.isnan(r.h_side_kg_m) and "above the calibrated G2 range" in r.reason


def test_isolated_flags_do_not_cut_the_window():
    """A flagged frame here and there (below the fraction) sets no limit; bins with
    too little time do not count."""
    v = np.linspace(5.0, 2.6, 2000)
    dt = 1 / 20000.0
    flags = np.zeros(2000, bool)
    flags[::50] = True                                         # 2 % of the frames
    assert range_speed_limit(v, flags, dt) == np.inf
    flags[:400] = True                                         # down to 4.52 m/s
    assert range_speed_limit(v, flags, dt) == pytest.approx(4.5)
    assert range_speed_limit(v[:400], flags[:400], dt, min_duration_s=0.1) == np.inf


def test_speed_limit_weighs_runs_by_time_not_frames():
    """Runs filmed at different rates pool their time: 0.9 ms flagged at 40 kHz (36 of 40
    frames) and 9 ms clean at 10 kHz (90 frames) in one bin is 9 % flagged by time, not
    28 % by frames, and sets no limit at the default 10 %; a little more flagged time does."""
    v = np.full(130, 3.1)
    flags = np.r_[np.ones(36, bool), np.zeros(94, bool)]
    dt = np.r_[np.full(40, 1 / 40000.0), np.full(90, 1 / 10000.0)]
    assert range_speed_limit(v, flags, dt) == np.inf
    flags[40:43] = True                     # 0.3 ms more at 10 kHz: 12 % of the bin's time
    assert range_speed_limit(v, flags, dt) == pytest.approx(3.0)


@pytest.mark.parametrize("slope", [1.0, 3.0])
def test_exact_forces_from_entry_give_the_model_drag(slope):
    """Fitted from one grain below impact, while the sides enter the bed, the sides
    still give the whole upright nose's B0 I: the regressor counts their part inside
    the bed. Without it the entering sides read low (the window's shallow half has
    only part of them in)."""
    it = triangle(slope)
    cols, meta = simulate(QUIET, it, 5.0, seed=4)
    tr = truth(QUIET, it)
    sm = SideModel(tr["geom"])
    m = (cols["t_s"] >= 0) & (cols["t_s"] <= meta["t_stop_s"])
    z, th = cols["z_m"][m], cols["theta_rad"][m]
    args = dict(f_z_N=cols["F_z_N"][m], f_tip_N=cols["F_tip_N"][m], theta_rad=th,
                side_model=sm, has_tip=True, z_min_m=0.0052)
    fit = photo_drag_run(cols["t_s"][m], z, cols["vz_m_s"][m],
                         immersion_m=sm.immersion_m(z, th), **args)
    blind = photo_drag_run(cols["t_s"][m], z, cols["vz_m_s"][m], **args)
    assert fit.reason == "" and fit.n_points > 100
    assert fit.h_side_kg_m == pytest.approx(tr["h_side"], rel=5e-3)
    assert fit.h_tip_kg_m == pytest.approx(tr["h_tip"], rel=2e-3)
    assert blind.h_side_kg_m < 0.9 * tr["h_side"]


def test_immersion_follows_the_lowest_point():
    """Immersion is the COM depth plus the lowest point's shift with tilt; the submerged
    share of the sides runs from 0 at impact to the tilt's ratio once the nose is in."""
    it = triangle(2.0)
    geom = truth(QUIET, it)["geom"]
    sm = SideModel(geom)
    th = np.array([0.0, 0.0, 0.2, 0.2])
    z = np.array([0.0, 0.03, 0.03, 0.5])
    e = sm.immersion_m(z, th)
    assert e[:2] == pytest.approx([0.0, 0.03])
    # (the lowest point's depth interpolated on the 2-degree tilt grid: within 0.1 mm)
    assert e[2] == pytest.approx(0.03 + geom.lowest_depth_m(0.2) - geom.lowest_depth_m(0.0),
                                 abs=1e-4)
    rel = sm.relative_side_drag(th, e)
    assert rel[0] < 0.05 and 0.05 < rel[1] < 0.6
    assert rel[3] == pytest.approx(float(sm.relative_side_drag([0.2])[0]), rel=1e-9)
    assert sm.relative_side_drag([0.0], [1.0])[0] == pytest.approx(1.0)
