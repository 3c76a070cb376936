"""``photoimpact study`` end to end through the video path, and recipe validation."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from photoimpact.cli import main
from photoimpact.recipe import load_recipe

#: A tiny campaign: two intruders, two speeds each, small coarse frames (fast to render).
TINY_RECIPE = """
[study]
name = "tiny"
seed = 7
height_px = 300
width_px = 128
fps = 5000.0
m_per_px = 1.0e-3
surface_row = 80.0
workers = 2
keep_stacks = false

[[intruder]]
scene = "{pipes}/triangle_s2.toml"
v0_m_s = [3.5, 4.5, 5.5]

[[intruder]]
scene = "{pipes}/circle.toml"
v0_m_s = [3.5, 4.5, 5.5]
"""


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory, repo_root):
    root = tmp_path_factory.mktemp("study")
    recipe = root / "tiny.toml"
    recipe.write_text(TINY_RECIPE.format(pipes=(repo_root / "pipelines").as_posix()))
    out = root / "out"
    assert main(["study", str(recipe), "--out", str(out), "--quiet"]) == 0
    return recipe, out


def test_study_writes_report_fit_and_runs(tiny_study):
    recipe, out = tiny_study
    report = (out / "report.md").read_text()
    assert "## Drag and rotation per intruder" in report and "h0_vs_I.png" in report
    runs = sorted(p.parent.name for p in (out / "runs").glob("*/trajectory.csv"))
    assert len(runs) == 6
    # stacks were deleted once processed (keep_stacks = false), their calibration kept
    assert not list((out / "stacks").glob("*/frames.tif"))
    assert len(list((out / "stacks").glob("*/calibration.toml"))) == 6
    with open(out / "fit" / "summary.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert sorted(r["shape"] for r in rows) == ["ellipse", "triangle"]
    model_fit = json.loads((out / "fit" / "model_fit.json").read_text())
    assert model_fit["B0"]["n_groups"] == 2


def test_study_measures_the_worlds_drag(tiny_study):
    """h0 of each intruder against the synthetic world's (B0 = 7.6, tip law 0.2, 2).

    Two trajectories per intruder on 1 mm/px frames: 15 % here; the issue's 3 % is
    for the full ensembles of the benchmark.
    """
    _, out = tiny_study
    with open(out / "fit" / "summary.csv") as fh:
        rows = {r["shape"]: r for r in csv.DictReader(fh)}
    from photoimpact.geometry import IntruderGeometry
    from photoimpact.model import h0_model
    from photoimpact.scene import load_scene
    for shape, scene in (("triangle", "triangle_s2.toml"), ("ellipse", "circle.toml")):
        geom = IntruderGeometry(load_scene(Path(__file__).parents[1] / "pipelines" /
                                           scene).intruder)
        assert float(rows[shape]["h0_kg_m"]) == pytest.approx(h0_model(geom), rel=0.15)


def test_study_lambda_plus_against_the_truths_realised_rate(tiny_study):
    """lambda+ of the s = 2 nose through the video path against its realised rate.

    Realised: the same fit (window rules, measured h0, f(z) and Gamma) applied to
    each measured trajectory's true tilt and depth in ``truth.csv``. The issue's
    target is 10 % for the group; each trajectory is held to 5 % (the tracked tilt
    is within ~0.1 deg of the truth on these frames).
    """
    _, out = tiny_study
    from photoimpact.fit import load_runs, fit_runs
    from photoimpact.study import truth_checks
    runs, problems = load_runs([out / "runs"])
    assert not problems
    result = fit_runs(runs)
    checks = {c.group: c for c in truth_checks(out, result)}
    tri = checks["triangle s=2"]
    assert tri.n_lambda >= 2                      # the 4.5 and 5.5 m/s runs (v0 > 3.5 m/s)
    for name, measured, realised in tri.runs:
        assert measured == pytest.approx(realised, rel=0.05), name
    assert tri.lambda_measured_per_m == pytest.approx(tri.lambda_realised_per_m, rel=0.10)
    # the circle barely turns: no lambda+, and the report says why
    assert checks["ellipse L=48.2mm"].n_lambda == 0
    log = (out / "fit" / "fit_log.txt").read_text()
    assert "ellipse L=48.2mm: lambda+ not measured" in log
    report = (out / "report.md").read_text()
    assert "λ+ realised (truth, same fit)" in report
    assert report.index("## The paper's two main results") < report.index("## Other figures")


def test_rerun_reuses_everything(tiny_study, capsys):
    recipe, out = tiny_study
    stamps = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/trajectory.csv")}
    assert main(["study", str(recipe), "--out", str(out)]) == 0
    assert "0 stacks to render" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps


@pytest.mark.parametrize("text,where", [
    ("[study]\nname = 'x'\n", "no [[intruder]]"),
    ("[study]\nbogus = 1\n[[intruder]]\nscene = 'a.toml'\nv0_m_s = [3.0]\n", "study.bogus"),
    ("[[intruder]]\nscene = 'missing.toml'\nv0_m_s = [3.0]\n", "missing.toml"),
    ("[[intruder]]\nscene = '{pipes}/circle.toml'\nv0_m_s = [-1.0]\n", "v0_m_s"),
    ("[[stack]]\nframes = 'none.tif'\nscene = '{pipes}/circle.toml'\n", "none.tif"),
    # paths of the wrong type (they ended in a TypeError traceback)
    ("[[intruder]]\nscene = ['{pipes}/circle.toml']\nv0_m_s = [3.0]\n", "intruder[0].scene"),
    ("[[stack]]\nframes = 5\nscene = '{pipes}/circle.toml'\n", "stack[0].frames"),
    # named in the recipe, not in the scene it was applied to
    ("[study]\nsurface_row = -5.0\n[[intruder]]\nscene = '{pipes}/circle.toml'\nv0_m_s = [3.0]\n",
     "bad.toml: study.surface_row"),
])
def test_bad_recipes_exit_2_with_one_line(tmp_path, capsys, repo_root, text, where):
    recipe = tmp_path / "bad.toml"
    recipe.write_text(text.format(pipes=(repo_root / "pipelines").as_posix()))
    assert main(["study", str(recipe), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and where in err[0]


def test_shipped_recipes_load(repo_root):
    default = load_recipe(repo_root / "pipelines" / "study_default.toml")
    paper = load_recipe(repo_root / "pipelines" / "study_paper.toml")
    assert len(default.trajectories) >= 20 and len(paper.trajectories) >= 90
    assert {t.scene.camera.fps for t in paper.trajectories} == {40000.0}


def test_study_photoelastic_drag_against_the_truths_chain_forces(tiny_study):
    """The photoelastic drag through the video against the same fit on the true chain
    forces (``truth.csv``): the report's check of the force stage at fit level.

    At 1 mm/px (5 px per grain, the coarsest the stage supports) and 3.5–5.5 m/s the
    measured side drag of both noses is held to 15 % of the truth's (the benchmark at
    the paper's 0.5 mm/px is the accuracy reference, README). Measured: triangle
    -2.1 %, ellipse +8.4 % (+1.6 % and +27.7 % while the calibration flattened its
    frames on other illumination blocks than ``process``: its G^2 unit was off the
    impact frames').
    """
    _, out = tiny_study
    from photoimpact.fit import fit_runs, load_runs
    from photoimpact.study import truth_checks
    runs, _ = load_runs([out / "runs"])
    checks = {c.group: c for c in truth_checks(out, fit_runs(runs))}
    tri, circ = checks["triangle s=2"], checks["ellipse L=48.2mm"]
    for c in (tri, circ):
        assert c.h_side_truth_kg_m > 0
        assert c.h_side_photo_kg_m == pytest.approx(c.h_side_truth_kg_m, rel=0.15), c.group
    assert tri.h_tip_truth_kg_m > 0 and circ.h_tip_truth_kg_m == 0
    assert tri.h_tip_photo_kg_m == pytest.approx(tri.h_tip_truth_kg_m, rel=0.25)
    assert "h_side truth (same fit)" in (out / "report.md").read_text()
    # B0 by the fit's route from the truth: the world's h0 of the circle and the
    # triangle's sides fitted to their true chain forces, through the origin
    from photoimpact.fit.compare import fit_b0
    from photoimpact.study import b0_of_truth
    result = fit_runs(runs)
    by = {r.name: r for r in result.groups}
    expect = fit_b0([by[tri.group].I_m, by[circ.group].I_m],
                    [tri.h_side_truth_kg_m, circ.h0_world_kg_m], [float("nan")] * 2)[0]
    assert b0_of_truth(result, list(checks.values())) == pytest.approx(expect, rel=1e-12)
    assert "B0 by the fit's own route from the truth" in (out / "report.md").read_text()


def test_report_line_gives_b0_from_the_trajectories_alone():
    """Next to the paper's B0 (photoelastic sides for the tipped triangles) the report
    gives the cross-check that needs no force reading, h0 = B0 I + a (1 - e^(-b s))
    over the groups' h0: on exact h0 of a world with B0 = 9 and a = 0.3, b = 1.5 the
    fit gives them back and the line prints the fit's own numbers."""
    import math
    from photoimpact.fit import fit_h0_decomposition
    from photoimpact.study import kinematic_line
    slopes = [0.0, 0.0, 0.5, 1.0, 1.5, 2.0, 3.0]
    I_m = [0.0965, 0.0643, 0.0772, 0.04825, 0.0297, 0.0193, 0.00965]
    has_tip = [False, False, True, True, True, True, True]
    h0 = [9.0 * i + (0.3 * -math.expm1(-1.5 * s) if t else 0.0)
          for i, s, t in zip(I_m, slopes, has_tip)]
    b0, tip = fit_h0_decomposition(I_m, slopes, has_tip, h0, [1e-4 * h for h in h0])
    assert b0.value == pytest.approx(9.0, rel=1e-6) and tip.a == pytest.approx(0.3, rel=1e-5)
    assert tip.b == pytest.approx(1.5, rel=1e-4) and not tip.b_fixed
    line = kinematic_line(b0, tip)
    assert line.startswith("- cross-check from the trajectories alone")
    assert f"B0 = {b0.value:.3f} ± {b0.stderr:.3f} kg/m²" in line and "B0 = 9.000" in line
    assert "a = 0.300" in line and "b = 1.50" in line and "(fixed)" not in line
    assert "a = " not in kinematic_line(b0, None)


def test_study_reports_where_the_reading_and_f_of_z_fall_short(tiny_study):
    """The report's two diagnostics: the photoelastic reading by true force level
    (the calibrated middle reads near 1, the weakest sections low: the dead zone),
    and f(z) fitted on the true kinematics, which meets the target wherever the
    video's bins are checked (the fit itself adds no error)."""
    _, out = tiny_study
    from photoimpact.fit import fit_runs, load_runs
    from photoimpact.study import READING_BINS_N, truth_checks
    runs, _ = load_runs([out / "runs"])
    for c in truth_checks(out, fit_runs(runs)):
        assert len(c.reading_sides) == len(READING_BINS_N) - 1
        middle = [r for (r, n), lo in zip(c.reading_sides, READING_BINS_N) if n > 50
                  and 1.0 <= lo < 8.0]
        assert middle and all(0.8 < r < 1.2 for r in middle), (c.group, c.reading_sides)
        weakest, n_weak = c.reading_sides[0]
        assert n_weak == 0 or weakest < 0.8               # below the 3 sigma dead zone
        if c.f_bins_true_kin:
            assert c.f_bins_within_true_kin >= c.f_bins_within
    report = (out / "report.md").read_text()
    assert "The photoelastic reading by true force level" in report
    assert "same fit on the true kinematics" in report


def test_a_stack_that_fails_to_render_is_reported_and_not_processed(monkeypatch, tmp_path):
    """Without kept stacks each trajectory is rendered and processed as one job; a
    render that fails names its stage and stops only that job."""
    import photoimpact.study as study
    from photoimpact.errors import InputError
    from photoimpact.parallel import run_jobs

    def bad_render(job):
        raise InputError(f"{job.out_dir}: cannot write (No space left on device)")

    processed = []
    monkeypatch.setattr(study, "render_job", bad_render)
    monkeypatch.setattr(study, "process_job", lambda job: processed.append(job) or {})
    render = study.RenderJob(trajectory=None, out_dir=str(tmp_path / "s"), synth_options=())
    proc = study.ProcessJob("t", str(tmp_path / "s" / "frames.tif"), "scene.toml", None,
                            str(tmp_path / "run"), delete_frames=True)
    (res,) = run_jobs(study.stack_job, [study.StackJob(render, proc)], workers=1)
    assert not res.ok and res.error.startswith("render: ") and "No space left" in res.error
    assert processed == []
    (res,) = run_jobs(study.stack_job, [study.StackJob(None, proc)], workers=1)
    assert res.ok and processed == [proc]                  # nothing to render: processed


def test_a_failing_stack_among_good_ones_exits_2_with_the_report(tmp_path, capsys, repo_root):
    """As ``process`` of many stacks: the others are processed and fitted, the report
    written, the failing stack named, and the status says that one failed (it was 0)."""
    sample = repo_root / "sample_data"
    broken = tmp_path / "broken.tif"
    broken.write_bytes(b"II*\x00 not really a tiff")
    recipe = tmp_path / "mixed.toml"
    recipe.write_text(
        f"[[stack]]\nframes = '{(sample / 'frames.tif').as_posix()}'\n"
        f"scene = '{(sample / 'scene.toml').as_posix()}'\n"
        f"[[stack]]\nframes = '{broken.as_posix()}'\nscene = '{(sample / 'scene.toml').as_posix()}'\n")
    assert main(["study", str(recipe), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "broken.tif" in err
    report = (tmp_path / "o" / "report.md").read_text()
    assert "2 trajectories (1 failed)" in report
