"""``photoimpact bench``'s argument checks (the benchmark itself runs in ``benchmarks/``:
it renders realistic stacks and takes minutes)."""

from __future__ import annotations

import math

import pytest

from photoimpact.cli import main


@pytest.mark.parametrize("args, where", [
    (["--rounds", "0"], "--rounds"),
    (["--repeats", "0"], "--repeats"),
    (["--long-frames", "10"], "--long-frames"),
    (["--only", "no such setting"], "--only"),
])
def test_bad_arguments_exit_2_with_one_line(tmp_path, capsys, args, where):
    code = main(["bench", "--out", str(tmp_path / "b"), "--cache", str(tmp_path / "c"), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and where in err[0]


def test_front_among_settings_that_measure_every_frame():
    """A faster row of equal error dominates; a subsampled one is never on the front
    and does not push the others off it."""
    from photoimpact.bench import Row, mark_front, pareto_front

    def row(name, wall_s, comb, **settings):
        r = Row(name, settings, frames=1000, wall_s=wall_s)
        r.combined = comb
        return r

    rows = [row("default", 0.10, 0.50), row("slow same", 0.12, 0.50),
            row("fast worse", 0.08, 0.90), row("every 4th", 0.07, 0.49, region_stride=4),
            row("slow better", 0.20, 0.30)]
    mark_front(rows)
    assert [r.name for r in rows if r.pareto] == ["default", "fast worse", "slow better"]
    assert rows[3].subsampled and not rows[3].pareto
    # without the rule, the subsampled row would dominate the default
    assert not pareto_front([r.wall_s for r in rows], [r.combined for r in rows])[0]


def test_front_compares_every_error_column():
    """A faster setting whose combined error matches the default's but whose pose errors
    are worse (the bench's `probes 60` against the default: v0 twice, z 40 % off,
    behind a combined error set by the cluster size and F_z slope) does not push the
    default off the front; one no worse in any column does."""
    from photoimpact.bench import Row, TARGETS, combined_error, mark_front

    base = {"x_rms_px": 0.0080, "z_rms_px": 0.0083, "theta_rms_deg": 0.0043,
            "v0_err_pct": 0.016, "vz_rms_pct": 0.02, "az_rms_pct": 0.5,
            "fz_slope_err_pct": 3.2, "cluster_err_pct": 10.9, "h0_err_pct": 0.9,
            "lambda_err_pct": 4.5}
    fewer = dict(base, x_rms_px=0.0090, z_rms_px=0.0117, theta_rms_deg=0.0060,
                 v0_err_pct=0.034, h0_err_pct=1.5, lambda_err_pct=4.4)
    same = dict(base, lambda_err_pct=4.45)

    def row(name, wall_s, errors):
        r = Row(name, {}, frames=1000, wall_s=wall_s)
        r.errors = dict(errors)
        r.combined = combined_error(r.errors)
        return r

    rows = [row("default", 0.126, base), row("probes 60", 0.090, fewer)]
    # the RMS over the targets cannot tell them apart
    assert abs(rows[0].combined - rows[1].combined) < 0.015
    mark_front(rows, 0.13)
    assert [r.pareto for r in rows] == [True, True]
    assert rows[0].beaten_by == [] and rows[1].beaten_by == []
    rows = [row("default", 0.126, base), row("same work, faster", 0.090, same)]
    mark_front(rows, 0.13)
    assert [r.pareto for r in rows] == [False, True]
    assert rows[0].beaten_by == ["same work, faster"]
    assert set(base) == set(TARGETS)


def test_fit_columns_are_compared_within_the_fits_standard_error():
    """h0 from a five-stack fit with a standard error of 0.6-0.8 %: a setting whose h0 is
    0.2 % closer to the world's does not beat the default by it; with standard errors far
    below the difference it does."""
    from photoimpact.bench import (COMBINED_ERROR_RESOLUTION, TARGETS, Row, combined_error,
                                   error_resolution, mark_front)

    base = {k: 0.5 * v for k, v in TARGETS.items()}

    def row(name, h0_err_pct, h0_sigma_pct):
        r = Row(name, {}, frames=1000, wall_s=0.12)
        r.errors = dict(base, h0_err_pct=h0_err_pct, h0_sigma_pct=h0_sigma_pct)
        r.combined = combined_error(r.errors)
        return r

    rows = [row("default", 0.91, 0.75), row("cutoff 100 Hz", 0.74, 0.55)]
    res = error_resolution(rows)
    keys = list(TARGETS)
    assert res[keys.index("h0_err_pct")] == 0.65 / TARGETS["h0_err_pct"]
    assert res[keys.index("z_rms_px")] == COMBINED_ERROR_RESOLUTION
    mark_front(rows, 0.3)
    assert [r.pareto for r in rows] == [True, True]
    rows = [row("default", 0.91, 0.01), row("cutoff 100 Hz", 0.74, 0.01)]
    mark_front(rows, 0.3)
    assert [r.pareto for r in rows] == [False, True]
    assert rows[0].beaten_by == ["cutoff 100 Hz"]


def test_front_times_are_taken_against_the_floor_timed_before_each_setting():
    """Passes measured on this machine: the default 0.163-0.216 s per 1,000 frames but
    3.09-3.23 floors, `probes 240` (more pose work, better x) 0.181-0.242 s but
    3.32-3.68 floors. By wall time the drift (33 %) hides its cost and it beats the
    default; by floor time it is 10 % slower, beyond the 8 % resolution, and does not."""
    from photoimpact.bench import TARGETS, Row, combined_error, mark_front, timing_resolution

    base = {k: 0.5 * v for k, v in TARGETS.items()}

    def row(name, walls, ratios, errors):
        r = Row(name, {}, frames=1000, wall_s=min(walls))
        r.walls, r.floor_ratios = list(walls), list(ratios)
        r.errors = dict(errors)
        r.combined = combined_error(r.errors)
        return r

    def rows(with_floor):
        return [row("default", [0.206, 0.163, 0.216], [3.16, 3.13, 3.23] if with_floor else [],
                    base),
                row("probes 240", [0.181, 0.190, 0.242], [3.37, 3.68, 3.43] if with_floor
                    else [], dict(base, x_rms_px=0.03))]

    by_wall = rows(False)
    tol = timing_resolution(by_wall)
    assert tol > 0.3
    mark_front(by_wall, tol)
    assert by_wall[0].beaten_by == ["probes 240"]
    by_floor = rows(True)
    tol = timing_resolution(by_floor)
    assert 0.05 < tol < 0.1
    mark_front(by_floor, tol)
    assert [r.pareto for r in by_floor] == [True, True]


def test_front_times_are_taken_against_the_default_timed_before_each_setting():
    """The floor copies memory and can hold its speed while the pipeline's drifts: a
    setting doing the default's work (a fixed cutoff, its kinematics are 3 % of the
    time) timed 2.77 and 2.90 floors against the default's 3.58 and 3.62 in the same
    sweep would beat it by floor time; timed against the default by turns (0.99 and
    1.03 of its time) it does not, and `probes 240`, 1.08-1.10 of the default's time
    (more pose work, better x), is on the front beside it."""
    from photoimpact.bench import (TARGETS, Row, combined_error, front_times, mark_front,
                                   timing_resolution)

    base = {k: 0.5 * v for k, v in TARGETS.items()}

    def row(name, floor, default, errors):
        r = Row(name, {}, frames=1000, wall_s=0.15)
        r.walls, r.floor_ratios, r.default_ratios = [0.15, 0.16], list(floor), list(default)
        r.errors = dict(errors)
        r.combined = combined_error(r.errors)
        return r

    rows = [row("default", [3.58, 3.62], [], base),
            row("cutoff 100 Hz", [2.77, 2.90], [0.99, 1.03], base),
            row("probes 240", [3.70, 3.95], [1.08, 1.10], dict(base, x_rms_px=0.03))]
    assert front_times(rows) == pytest.approx([1.0, 1.01, 1.09])
    tol = timing_resolution(rows)             # the default's own ratio, 1, is left out
    # two standard errors of each median (sqrt(pi / 2) * 1.4826 * MAD / sqrt(n), relative)
    se = [math.sqrt(math.pi / 2) * 1.482602218505602 * mad / math.sqrt(2) / med
          for med, mad in ((1.01, 0.02), (1.09, 0.01))]
    assert tol == pytest.approx(2.0 * 0.5 * sum(se))
    mark_front(rows, tol)
    assert [r.pareto for r in rows] == [True, True, True]
    assert rows[0].beaten_by == []
    # by the floor alone (no default timed beside them) the cutoff would beat the default
    for r in rows:
        r.default_ratios = []
    mark_front(rows, timing_resolution(rows))
    assert rows[0].beaten_by == ["cutoff 100 Hz"]


def test_settings_are_timed_against_the_default_by_turns_in_one_process(tmp_path,
                                                                          monkeypatch):
    """The paired child runs the default and the setting once each, then by turns, the
    default first in every other pair, and reports each pair's setting time over the
    default's; every pass adds its pairs to the setting's ratios, which the front reads."""
    import photoimpact.commands.process as cmd_process
    import photoimpact.process as process
    from photoimpact import bench

    clock = {"t": 0.0}
    order = []

    def fake_process_stack(frames, scene, out, *, settings):
        kind = "setting" if settings.cutoff_hz else "default"
        order.append(kind)
        clock["t"] += 0.9 if kind == "setting" else 1.0
        return {}

    class FakeTime:
        @staticmethod
        def perf_counter():
            return clock["t"]

    monkeypatch.setattr(process, "process_stack", fake_process_stack)
    monkeypatch.setattr(cmd_process, "load_scene_with_calibration", lambda *a: None)
    monkeypatch.setattr(bench, "time", FakeTime)
    items = [{"frames": "f", "scene": "s", "calibration": "c", "out": "o", "default_out": "d"}]
    res = bench._child_paired({"settings": {"cutoff_hz": 100.0}, "stacks": items, "pairs": 3})
    assert order == ["default", "setting",                    # kernels loaded, buffers made
                     "default", "setting", "setting", "default", "default", "setting"]
    assert res["ratios"] == pytest.approx([0.9, 0.9, 0.9])

    # the sweep: one paired child per setting and pass, its ratios added up
    monkeypatch.undo()
    calls = []

    def fake_setting(name, overrides, stacks, work, *, fit_stacks=None, repeats=3):
        calls.append(name)
        r = bench.Row(name, overrides, frames=1000, wall_s=0.1, rss_mb=400.0,
                      workers_rss_mb=0.0)
        r.errors = {k: 0.5 * v for k, v in bench.TARGETS.items()}
        r.combined = bench.combined_error(r.errors)
        return r

    paired = iter([[0.9, 0.95], [0.85, 0.9]])

    def fake_paired(name, overrides, stacks, work, pairs):
        calls.append(("paired", name, pairs))
        return next(paired)

    def fake_floor(stack, pepe_frames=None, *, read_only=False):
        return bench.Floor(frames=1000, read_s=0.03, pepe="fake", pepe_s=0.12,
                           pepe_frames=1000)

    monkeypatch.setattr(bench, "render_stacks", lambda *a, **k: [bench.Stack(tmp_path)])
    monkeypatch.setattr(bench, "warm_page_cache", lambda path: None)
    monkeypatch.setattr(bench, "run_setting", fake_setting)
    monkeypatch.setattr(bench, "paired_ratios", fake_paired)
    monkeypatch.setattr(bench, "measure_floor", fake_floor)
    monkeypatch.setattr(bench, "plot", lambda *a, **k: None)
    (tmp_path / "frames.tif").write_bytes(b"")
    (tmp_path / "world.json").write_text('{"frame": {"n_frames": 1000}}')
    rows = bench.run_bench(tmp_path / "out", cache=tmp_path, only=["probes 60"], rounds=2,
                           pairs=2, say=lambda *a: None)
    assert calls == ["default", "probes 60", ("paired", "probes 60", 2),       # pass 1
                     "probes 60", ("paired", "probes 60", 2), "default"]      # pass 2
    probes = next(r for r in rows if r.name == "probes 60")
    assert probes.default_ratios == [0.9, 0.95, 0.85, 0.9]
    assert probes.default_time() == pytest.approx(0.9)
    assert (tmp_path / "out" / "bench.csv").is_file()


def test_more_memory_is_a_trade_not_a_win():
    """Kept worker processes ran the default's work in 0.84 of its time and with its
    errors, holding 308 MB beside their workers' 513 (the threads: 410 MB): they do not
    beat the default, and a setting as fast and as accurate with less memory does."""
    from photoimpact.bench import TARGETS, Row, combined_error, mark_front

    base = {k: 0.5 * v for k, v in TARGETS.items()}

    def row(name, ratios, rss, workers=0.0):
        r = Row(name, {}, frames=1000, wall_s=0.1, rss_mb=rss, workers_rss_mb=workers)
        r.default_ratios = list(ratios)
        r.errors = dict(base)
        r.combined = combined_error(r.errors)
        return r

    rows = [row("default", [], 410.0), row("kept processes", [0.83, 0.85], 308.0, 513.0)]
    mark_front(rows, 0.05)
    assert [r.pareto for r in rows] == [True, True]
    rows.append(row("lean", [1.0, 1.01], 300.0))
    mark_front(rows, 0.05)
    assert rows[0].beaten_by == ["lean"] and rows[1].pareto


def test_pareto_front_counts_differences_within_the_resolution_as_equal():
    """Two settings doing the same work time 0.130 and 0.143 s on a machine whose passes
    spread by 15 %: neither beats the other; one faster beyond the spread does."""
    from photoimpact.bench import Row, pareto_front, timing_resolution

    times, errors = [0.143, 0.130, 0.100], [0.35, 0.35, 0.36]
    assert list(pareto_front(times[:2], errors[:2])) == [False, True]
    assert list(pareto_front(times[:2], errors[:2], 0.15, 0.01)) == [True, True]
    # 0.100 is faster beyond the resolution with an error within it: it beats both
    assert list(pareto_front(times, errors, 0.15, 0.01)) == [False, False, True]
    # a clearly better error within the same time beats the other
    assert list(pareto_front([0.14, 0.15], [0.50, 0.30], 0.15, 0.01)) == [False, True]

    def row(walls, error=""):
        r = Row("x", {}, frames=1000, wall_s=min(walls), error=error)
        r.walls = list(walls)
        return r

    rows = [row([1.0, 1.1]), row([2.0, 2.6]), row([1.0, 1.2]), row([1.0]), row([1.0, 9.0], "x")]
    assert timing_resolution(rows) == pytest.approx(0.2)
    assert timing_resolution([row([1.0])]) == 0.0


def test_paired_floor_ratio_follows_the_machine():
    """A machine that slows down by half between passes: the fastest process over the
    fastest floor mixes two speeds, each pass's pair does not."""
    from photoimpact.bench import Floor, Row, format_floor, paired_floor_ratios

    pairs = [(0.12, 0.040, 0.040), (0.18, 0.060, 0.060), (0.15, 0.050, float("nan"))]
    assert paired_floor_ratios(pairs) == pytest.approx([3.0, 3.0])
    floor = Floor(frames=1000, read_s=0.040, pepe="none")
    default = Row("default", {}, frames=1000, wall_s=0.12)
    text = format_floor(floor, default, pairs)
    assert "3.00 x the read-only floor" in text and "median 3.00 x" in text
    assert "paired" not in format_floor(floor, default)
