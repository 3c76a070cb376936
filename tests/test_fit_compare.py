"""The whole fit: model constants measured (B0, tip law), the model with no free parameter,
the reports of SPEC.md and the ``photoimpact fit`` command.

Worlds with B0 = 5 and B0 = 10 kg/m^2 (not the paper's 7.6) and a tip law unlike the
paper's must be given back by the fit, which never reads the truth.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import replace

import numpy as np
import pytest

from photoimpact.cli import main
from photoimpact.fit import FitParams, fit_runs, load_runs, run_fit
from photoimpact.fit.compare import (FORCELAW_COLUMNS, ROTATION_COLUMNS, SUMMARY_COLUMNS,
                                     fit_tip_law)
from photoimpact.model import ModelParameters, TipLaw, lambda_roots, predict
from test_fit_world import (World, ellipse, make_runs, simulate, triangle, truth,
                            write_run)

SPEEDS = [3.6, 4.0, 4.4, 4.8, 5.2, 5.6, 6.0]
INTRUDERS = [triangle(0.5), triangle(1.0), triangle(3.0), ellipse(0.04825)]


def _world(b0):
    return replace(World(), b0_kg_m2=b0, tip_a_kg_m=0.15 + 0.01 * b0, tip_b=2.5)


@pytest.fixture(scope="module", params=[5.0, 10.0])
def study(request, tmp_path_factory):
    world = _world(request.param)
    tmp = tmp_path_factory.mktemp(f"b0_{request.param:g}")
    dirs, _ = make_runs(tmp, world, INTRUDERS, SPEEDS, seed0=int(request.param) * 100)
    runs, problems = load_runs(dirs)
    assert not problems
    return world, fit_runs(runs)


def test_b0_recovered(study):
    world, result = study
    b0 = result.b0
    assert b0.n_groups == len(INTRUDERS)
    assert b0.value == pytest.approx(world.b0_kg_m2, rel=0.03)
    assert abs(b0.value - world.b0_kg_m2) < 4 * b0.stderr
    assert 0 < b0.stderr < 0.03 * b0.value


def test_tip_law_recovered(study):
    world, result = study
    tip = result.tip
    assert tip is not None and tip.n_groups == 3 and not tip.b_fixed
    assert tip.a == pytest.approx(world.tip_a_kg_m, rel=0.10)
    assert tip.b == pytest.approx(world.tip_b, rel=0.35)
    for s in (0.5, 1.0, 3.0):         # the law itself, where the data are
        assert tip.law.h_tip_kg_m(s) == pytest.approx(world.tip.h_tip_kg_m(s), rel=0.10)


def test_group_drags_within_targets(study):
    world, result = study
    for res in result.groups:
        tr = truth(world, res.group.intruder)
        assert res.force_law.h0_kg_m == pytest.approx(tr["h0"], rel=0.03), res.name
        assert res.photo.h_side_kg_m == pytest.approx(tr["h_side"], rel=0.05), res.name
        if res.group.intruder.has_tip:
            assert res.photo.h_tip_kg_m == pytest.approx(tr["h_tip"], rel=0.15), res.name
        # the model with the measured constants reproduces the world's h0
        assert res.model["h0_model_kg_m"] == pytest.approx(tr["h0"], rel=0.04), res.name


def test_lambda_plus_and_model_prediction(study):
    world, result = study
    for res in result.groups:
        it = res.group.intruder
        if it.shape != "triangle" or it.slope < 1.0:
            continue
        tr = truth(world, it)
        assert res.n_lambda >= 3, res.messages
        assert res.lambda_plus_per_m == pytest.approx(tr["lambda_plus"], rel=0.10), res.name
        # no free parameter: measured B0, tip law and h0 give the world's lambda+
        assert res.lambda_model_per_m == pytest.approx(tr["lambda_plus"], rel=0.10), res.name
        assert res.model["gamma_per_m2"] == pytest.approx(tr["gamma"], rel=0.10), res.name
        # and it is computed as documented
        gamma = predict(res.group.geometry, ModelParameters(result.b0.value, result.tip.law))[
            "gamma_per_m2"]
        assert res.lambda_model_per_m == pytest.approx(
            lambda_roots(res.force_law.h0_kg_m, it.mass_kg, gamma)[0], rel=1e-12)
        # without the tip: the tip's drag (the measured law's) and its torque both left out
        no_tip = predict(res.group.geometry, ModelParameters(result.b0.value, None))
        h_sides = res.force_law.h0_kg_m - result.tip.law.h_tip_kg_m(it.slope)
        assert res.lambda_model_no_tip_per_m == pytest.approx(
            lambda_roots(h_sides, it.mass_kg, no_tip["gamma_per_m2"])[0], rel=1e-12), res.name
        assert res.lambda_model_no_tip_per_m < res.lambda_model_per_m, res.name
    # a nose without a tip: the same model either way
    smooth = [r for r in result.groups if not r.group.intruder.has_tip]
    assert smooth and all(r.lambda_model_no_tip_per_m == r.lambda_model_per_m for r in smooth)


def test_tip_law_with_few_groups_fixes_b():
    tip, note = fit_tip_law([1.0, 2.0], [0.17, 0.195], [0.005, 0.005])
    assert tip.b_fixed and tip.b == 2.0 and math.isnan(tip.b_stderr)
    assert tip.a == pytest.approx(0.197, abs=0.005) and tip.a_stderr > 0
    assert "b fixed to the paper's 2" in note
    tip, _ = fit_tip_law([1.5], [0.19], [0.01])
    assert tip.b_fixed and tip.a == pytest.approx(0.19 / (1 - math.exp(-3.0)))


def test_outputs_follow_spec(tmp_path):
    """Mixed groups (two cameras for one intruder), a bad run, a stable shape; every
    file of SPEC.md with its columns in order, the figures, nothing half-written."""
    world = World()
    dirs, _ = make_runs(tmp_path / "runs", world, [triangle(0.0), triangle(1.5)],
                        [3.6, 4.4, 5.2, 6.0], seed0=300)
    cols, meta = simulate(world, triangle(1.5), 4.8, seed=399)
    write_run(tmp_path / "runs" / "other_camera", triangle(1.5), cols, meta, fps=10000.0,
              m_per_px=2.5e-4)
    write_run(tmp_path / "runs" / "no_theta", triangle(1.5), cols, meta, drop=("theta_rad",))
    out = tmp_path / "out"
    report = run_fit([tmp_path / "runs"], out)
    assert len(report.problems) == 1 and "missing column theta_rad" in report.problems[0]
    names = {p.name for p in out.iterdir()}
    for f in ("forcelaw.csv", "rotation.csv", "summary.csv", "model_fit.json", "fit_log.txt",
              "trajectories.png", "stop.png", "forcelaw.png", "h0_vs_s.png", "h0_vs_I.png",
              "gamma_lambda.png", "ln_theta.png"):
        assert f in names, f
    assert not [n for n in names if ".tmp" in n]
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10000

    def rows(name):
        with open(out / name) as fh:
            return list(csv.reader(fh))

    summary = rows("summary.csv")
    assert tuple(summary[0]) == SUMMARY_COLUMNS
    by_group = {r[0]: dict(zip(SUMMARY_COLUMNS, r)) for r in summary[1:]}
    assert set(by_group) == {"triangle s=0", "triangle s=1.5"}
    assert by_group["triangle s=1.5"]["n_runs"] == "5"          # both cameras
    flat = by_group["triangle s=0"]
    assert flat["lambda_plus_per_m"] == "" and flat["h_tip_photo_kg_m"] == ""
    assert flat["nose_length_m"] == "" and float(flat["h0_kg_m"]) > 0
    assert float(by_group["triangle s=1.5"]["lambda_plus_per_m"]) > 0
    assert tuple(rows("forcelaw.csv")[0]) == FORCELAW_COLUMNS
    rot = rows("rotation.csv")
    assert tuple(rot[0]) == ROTATION_COLUMNS
    assert {r[1] for r in rot[1:]} == {"triangle s=1.5"} and len(rot) >= 4
    fit = json.loads((out / "model_fit.json").read_text())
    assert set(fit) == {"B0", "tip"} and set(fit["B0"]) == {"value", "stderr", "n_groups"}
    assert set(fit["tip"]) == {"a", "b", "a_stderr", "b_stderr"}
    assert fit["tip"]["b"] == 2.0 and fit["tip"]["b_stderr"] is None     # one tip group
    log = (out / "fit_log.txt").read_text()
    assert "triangle s=0: lambda+ not measured" in log and "does not rotate" in log
    assert "b fixed to the paper's 2" in log


def test_no_tip_group_gives_null_tip(tmp_path):
    """Noses without a tip, the smooth one and the flat-bottomed triangle, enter the
    B0 fit with their h0 from the trajectories (all of it B0 I)."""
    world = World()
    dirs, _ = make_runs(tmp_path, world, [ellipse(0.04825), triangle(0.0)],
                        [3.6, 4.4, 5.2, 6.0], seed0=500)
    runs, _ = load_runs(dirs)
    result = fit_runs(runs)
    assert result.tip is None
    assert [r.b0_input_source for r in result.groups] == ["h0", "h0"]
    assert result.b0.value == pytest.approx(world.b0_kg_m2, rel=0.03)


def test_command_line(tmp_path, capsys):
    world = World()
    dirs, _ = make_runs(tmp_path / "runs", world, [triangle(1.0)], [3.6, 4.6, 5.6], seed0=600)
    (tmp_path / "runs" / "broken").mkdir()
    (tmp_path / "runs" / "broken" / "run.json").write_text("[]")
    (tmp_path / "runs" / "broken" / "trajectory.csv").write_text("t_s\n")
    code = main(["fit", *map(str, dirs), str(tmp_path / "runs" / "broken"),
                 "--out", str(tmp_path / "out"), "--no-figures"])
    cap = capsys.readouterr()
    assert code == 0
    assert "warning:" in cap.err and "broken" in cap.err and len(cap.err.splitlines()) == 1
    assert "B0 =" in cap.out and "triangle s=1" in cap.out
    assert not list((tmp_path / "out").glob("*.png"))
    # nothing usable: exit 2, one line, no report
    code = main(["fit", str(tmp_path / "runs" / "broken"), "--out", str(tmp_path / "none")])
    cap = capsys.readouterr()
    assert code == 2 and cap.err.startswith("error: no usable run")
    assert len(cap.err.strip().splitlines()) == 1
    assert not (tmp_path / "none" / "summary.csv").exists()
    code = main(["fit", str(dirs[0]), "--out", str(tmp_path / "o2"), "--min-n", "1"])
    assert code == 2 and "--min-n" in capsys.readouterr().err
    code = main(["fit", str(dirs[0]), "--out", str(tmp_path / "o2"), "--lowpass-hz", "1e-6"])
    assert code == 2 and "--lowpass-hz" in capsys.readouterr().err
    # an output folder that is a file, or a report whose place a folder holds: one line,
    # and no report of the set replaced (they used to end in a traceback, the second
    # after two of the five files were renamed)
    (tmp_path / "afile").write_text("x")
    code = main(["fit", *map(str, dirs), "--out", str(tmp_path / "afile"), "--no-figures"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "afile" in err[0]
    (tmp_path / "out" / "summary.csv").unlink()
    (tmp_path / "out" / "summary.csv").mkdir()
    before = (tmp_path / "out" / "forcelaw.csv").stat().st_mtime_ns
    code = main(["fit", *map(str, dirs), "--out", str(tmp_path / "out"), "--no-figures"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "summary.csv" in err[0]
    assert (tmp_path / "out" / "forcelaw.csv").stat().st_mtime_ns == before
    assert not [p for p in (tmp_path / "out").iterdir() if p.name.startswith(".")]


def test_kinematic_cross_check(study):
    """B0 and the tip law from the trajectories' h0 alone agree with the world (to 5 %:
    with four groups b is fixed to the paper's 2, the world's is 2.5)."""
    world, result = study
    kb, kt = result.kinematic
    assert kt.b_fixed and kt.b == 2.0
    assert kb.value == pytest.approx(world.b0_kg_m2, rel=0.05)
    assert kt.a == pytest.approx(world.tip_a_kg_m, rel=0.15)


def test_saturated_runs_share_one_speed_limit(tmp_path):
    """Runs whose sides' G^2 saturates above a force: ``run.json`` lists the frames as
    ``process`` does, the group's windows end below the speed where they set in, and
    the sides' drag of the group comes back within 5 % (read blind, 10 % low)."""
    from photoimpact.process import frame_ranges
    world = World()
    it = triangle(1.0)
    tr = truth(world, it)
    cap_N = tr["h_side"] * 3.4 ** 2                 # reached near 3.4 m/s
    dirs = []
    for k, v0 in enumerate(np.linspace(4.0, 6.0, 6)):
        cols, meta = simulate(world, it, v0, seed=700 + k)
        side = cols["F_z_N"] - cols["F_tip_N"]
        over = side > cap_N
        cols = dict(cols, F_z_N=np.minimum(side, cap_N) + cols["F_tip_N"])
        meta = dict(meta, force_out_of_range_frames={"left": frame_ranges(over),
                                                     "right": frame_ranges(over), "tip": []})
        d = tmp_path / f"sat_{k}"
        write_run(d, it, cols, meta, fps=world.fps)
        dirs.append(d)
    runs, _ = load_runs(dirs)
    seen = fit_runs(runs).groups[0]
    assert seen.photo.n_runs >= 5
    assert seen.photo.h_side_kg_m == pytest.approx(tr["h_side"], rel=0.05)
    cut = [r for r in seen.photo_runs.values() if r.n_out_of_range_cut]
    assert len(cut) >= 5 and all(r.max_speed_m_s < 3.6 for r in cut)
    blind = fit_runs([replace(r, meta={k: v for k, v in r.meta.items()
                                       if k != "force_out_of_range_frames"}) for r in runs])
    assert blind.groups[0].photo.h_side_kg_m < 0.9 * tr["h_side"]


def test_kinematics_only_runs_fit_without_forces(tmp_path):
    """Runs processed with ``--only pose,kinematics`` (no force columns): the force law and
    h0 are fitted, the photoelastic drag is reported missing, nothing fails."""
    world = World()
    forces = ("F_left_N", "F_right_N", "F_tip_N", "F_z_N", "cluster_size")
    dirs = []
    for k, v0 in enumerate([3.6, 4.4, 5.2, 6.0]):
        cols, meta = simulate(world, triangle(1.0), v0, seed=800 + k)
        d = tmp_path / f"kin_{k}"
        write_run(d, triangle(1.0), cols, meta, fps=world.fps, drop=forces)
        dirs.append(d)
    runs, problems = load_runs(dirs)
    assert not problems
    res = fit_runs(runs).groups[0]
    assert res.force_law.h0_kg_m == pytest.approx(truth(world, triangle(1.0))["h0"], rel=0.03)
    assert math.isnan(res.photo.h_side_kg_m) and res.photo.n_runs == 0
    assert any("no photoelastic force columns" in m for m in res.messages)
