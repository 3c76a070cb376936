"""Scene files (SPEC.md "Scene file"): every key read back, every bad input one line, exit 2."""

from __future__ import annotations

import copy
import math
import tomllib

import pytest

from photoimpact import cli
from photoimpact.errors import SceneError
from photoimpact.scene import (Scene, dumps_scene, dumps_tables, load_calibration, load_scene,
                               scene_from_dict)

#: Every key of SPEC.md's scene file, with values that differ from the defaults.
TRIANGLE = {
    "camera": {"fps": 40000.0, "m_per_px": 5.0e-4},
    "bed": {"surface_row": 120.5, "grain_diameter_m": 0.0052, "gravity_m_s2": 9.80},
    "intruder": {"shape": "triangle", "width_m": 0.0965, "slope": 1.5, "area_m2": 0.0107,
                 "mass_kg": 0.219, "tip_radius_m": 0.0015, "appearance": "bright"},
    "photoelastic": {"newton_per_g2": 2.0e-4, "bright_threshold": 0.12,
                     "curve_g2": [0.0, 10.0, 30.0], "curve_force_N": [0.0, 1.0, 2.5],
                     "g2_range": [0.5, 28.0], "patch_px": 11.0},
}
ELLIPSE = copy.deepcopy(TRIANGLE)
ELLIPSE["intruder"] = {"shape": "ellipse", "width_m": 0.0965, "nose_length_m": 0.04825,
                       "area_m2": 0.0107, "mass_kg": 0.219, "appearance": "dark"}


def _write(tmp_path, tables, name="scene.toml"):
    path = tmp_path / name
    path.write_text(dumps_tables(tables))
    return path


def _check_one_line(exc: SceneError, path, key: str) -> None:
    msg = str(exc)
    assert "\n" not in msg
    assert str(path) in msg, msg
    assert key in msg, msg


@pytest.mark.parametrize("tables", [TRIANGLE, ELLIPSE], ids=["triangle", "ellipse"])
def test_every_key_round_trips(tmp_path, tables):
    path = _write(tmp_path, tables)
    scene = load_scene(path)
    for name, table in tables.items():
        got = getattr(scene, name)
        for key, value in table.items():
            expect = tuple(value) if isinstance(value, list) else value
            assert getattr(got, key) == expect, f"{name}.{key}"
    # written back and read again: the same scene
    again = load_scene(_write(tmp_path, scene.to_dict(), "again.toml"))
    assert again.to_dict() == scene.to_dict() == tables
    assert dumps_scene(again) == dumps_scene(scene)


def test_optional_keys_take_defaults(tmp_path):
    tables = copy.deepcopy(TRIANGLE)
    del tables["photoelastic"], tables["bed"]["gravity_m_s2"], tables["intruder"]["appearance"]
    scene = load_scene(_write(tmp_path, tables))
    assert scene.bed.gravity_m_s2 == 9.81
    assert scene.intruder.appearance == "dark"
    assert scene.photoelastic.newton_per_g2 is None
    assert scene.intruder.has_tip


def _edit(base, table, key, value):
    tables = copy.deepcopy(base)
    if value is _DELETE:
        del tables[table][key]
    else:
        tables[table][key] = value
    return tables


_DELETE = object()

BAD = [
    ("unknown key", TRIANGLE, "intruder", "colour", "red", "intruder.colour"),
    ("unknown table", TRIANGLE, "lights", "lux", 3.0, "lights"),
    ("missing key", TRIANGLE, "bed", "grain_diameter_m", _DELETE, "bed.grain_diameter_m"),
    ("missing camera key", TRIANGLE, "camera", "fps", _DELETE, "camera.fps"),
    ("missing triangle key", TRIANGLE, "intruder", "slope", _DELETE, "intruder.slope"),
    ("missing ellipse key", ELLIPSE, "intruder", "nose_length_m", _DELETE,
     "intruder.nose_length_m"),
    ("wrong type", TRIANGLE, "intruder", "mass_kg", "heavy", "intruder.mass_kg"),
    ("bool is not a number", TRIANGLE, "camera", "fps", True, "camera.fps"),
    ("negative mass", TRIANGLE, "intruder", "mass_kg", -0.2, "intruder.mass_kg"),
    ("zero width", TRIANGLE, "intruder", "width_m", 0.0, "intruder.width_m"),
    ("negative slope", TRIANGLE, "intruder", "slope", -0.5, "intruder.slope"),
    ("area too small", TRIANGLE, "intruder", "area_m2", 0.001, "intruder.area_m2"),
    ("ellipse with slope", ELLIPSE, "intruder", "slope", 1.0, "intruder.slope"),
    ("triangle with nose length", TRIANGLE, "intruder", "nose_length_m", 0.01,
     "intruder.nose_length_m"),
    ("unknown shape", TRIANGLE, "intruder", "shape", "cone", "intruder.shape"),
    ("tip too large", TRIANGLE, "intruder", "tip_radius_m", 0.2, "tip_radius_m"),
    ("bad appearance", TRIANGLE, "intruder", "appearance", "shiny", "intruder.appearance"),
    ("negative surface row", TRIANGLE, "bed", "surface_row", -1.0, "bed.surface_row"),
    ("curve lengths differ", TRIANGLE, "photoelastic", "curve_force_N", [0.0, 1.0],
     "photoelastic.curve_g2"),
    ("frame rate beyond any camera", TRIANGLE, "camera", "fps", 1e300, "camera.fps"),
    # an area in mm^2: a tail of 111 km, whose outline exhausted the memory
    ("area in mm2", TRIANGLE, "intruder", "area_m2", 10700.0, "intruder.area_m2"),
]


@pytest.mark.parametrize("what, base, table, key, value, named", BAD, ids=[b[0] for b in BAD])
def test_bad_scene_one_line(tmp_path, capsys, what, base, table, key, value, named):
    if table not in base:
        tables = copy.deepcopy(base)
        tables[table] = {key: value}
    else:
        tables = _edit(base, table, key, value)
    path = _write(tmp_path, tables)
    with pytest.raises(SceneError) as err:
        load_scene(path)
    _check_one_line(err.value, path, named)
    # through the command line: exit 2, one line on stderr, no traceback
    status = cli.main(["model", "--scene", str(path)])
    out, errtext = capsys.readouterr()
    assert status == 2
    assert out == ""
    assert errtext.count("\n") == 1 and errtext.endswith("\n")
    assert named in errtext and str(path) in errtext
    assert "Traceback" not in errtext


def test_area_too_small_names_the_tail(tmp_path):
    # s = 3: the nose alone has area 3 W^2 / 4 = 0.00698 m^2 > 0.006 m^2
    tables = _edit(TRIANGLE, "intruder", "slope", 3.0)
    tables["intruder"]["area_m2"] = 0.006
    path = _write(tmp_path, tables)
    with pytest.raises(SceneError, match=r"too small for the nose.*tail would have length -"):
        load_scene(path)


@pytest.mark.parametrize("text, named", [
    ("[camera]\nfps = 40000.0\nm_per_px = = 5e-4\n", "invalid TOML"),
    ("[camera\nfps = 1\n", "invalid TOML"),
    ("fps = 40000.0\n", "fps"),
    ("[camera]\nfps = 40000.0\nm_per_px = 5e-4\n[bed]\nsurface_row = 1.0\n"
     "grain_diameter_m = 0.005\n", "[intruder]"),
])
def test_invalid_file_one_line(tmp_path, capsys, text, named):
    path = tmp_path / "broken.toml"
    path.write_text(text)
    with pytest.raises(SceneError) as err:
        load_scene(path)
    _check_one_line(err.value, path, named)
    assert cli.main(["model", "--scene", str(path)]) == 2
    errtext = capsys.readouterr().err
    assert errtext.count("\n") == 1 and "Traceback" not in errtext


def test_missing_file_and_directory(tmp_path, capsys):
    for path, named in ((tmp_path / "nowhere.toml", "file not found"),
                        (tmp_path, "is a directory")):
        with pytest.raises(SceneError) as err:
            load_scene(path)
        _check_one_line(err.value, path, named)
        assert cli.main(["model", "--scene", str(path)]) == 2
        errtext = capsys.readouterr().err
        assert errtext.count("\n") == 1 and named in errtext and "Traceback" not in errtext


def test_non_finite_rejected():
    tables = _edit(TRIANGLE, "intruder", "mass_kg", math.inf)
    with pytest.raises(SceneError, match=r"x\.toml: intruder\.mass_kg: must be finite"):
        scene_from_dict(tables, source="x.toml")


def test_calibration_overrides_photoelastic(tmp_path):
    scene = load_scene(_write(tmp_path, TRIANGLE))
    cal = tmp_path / "cal.toml"
    cal.write_text("[photoelastic]\nnewton_per_g2 = 3.5e-4\n")
    calibrated = load_calibration(cal, scene)
    assert calibrated.photoelastic.newton_per_g2 == 3.5e-4
    assert calibrated.photoelastic.bright_threshold == 0.12      # kept from the scene
    assert calibrated.intruder == scene.intruder
    cal.write_text("[photoelastic]\nnewton_per_g2 = -1.0\n")
    with pytest.raises(SceneError, match="photoelastic.newton_per_g2"):
        load_calibration(cal, scene)


PAPER_SLOPES = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)


PIPELINE_SCENES = tuple(f"triangle_s{s:g}.toml" for s in PAPER_SLOPES) + (
    "circle.toml", "ellipse_flat.toml", "ellipse_long.toml")


def test_pipeline_scenes_load(repo_root):
    folder = repo_root / "pipelines"
    # every TOML there with an [intruder] table is a scene (study recipes, which may sit
    # beside them, have a [study] table and an array [[intruder]] instead)
    names = {p.name for p in folder.glob("*.toml")
             if isinstance(tomllib.loads(p.read_text()).get("intruder"), dict)}
    assert set(PIPELINE_SCENES) <= names
    scenes = {name: load_scene(folder / name) for name in sorted(names)}
    triangles = [s for s in scenes.values() if s.intruder.shape == "triangle"]
    assert sorted(s.intruder.slope for s in triangles) == list(PAPER_SLOPES)
    circle = scenes["circle.toml"].intruder
    assert circle.shape == "ellipse" and circle.nose_length_m == circle.width_m / 2
    for name, s in scenes.items():
        assert isinstance(s, Scene)
        assert (s.intruder.width_m, s.intruder.area_m2, s.intruder.mass_kg) == \
            (0.0965, 0.0107, 0.219), name
        assert (s.camera.fps, s.camera.m_per_px) == (40000.0, 5.0e-4), name
        assert (s.bed.surface_row, s.bed.grain_diameter_m) == (120.0, 0.0052), name
        assert s.intruder.appearance == "dark", name
        if s.intruder.shape == "triangle":
            assert s.intruder.tip_radius_m == 0.0015, name
            assert name == f"triangle_s{s.intruder.slope:g}.toml"


@pytest.mark.parametrize("g2, force", [([5.0], [1.0]), ([0.0, 10.0], [0.0, 1.0]),
                                       ([-2.0, -1.0], [1.0, 2.0])])
def test_a_curve_needs_two_points_above_zero(tmp_path, g2, force):
    """Under two points with G2 > 0 there is no curve to interpolate (such a calibration
    file used to pass here and end in a traceback in ``process``)."""
    tables = copy.deepcopy(TRIANGLE)
    tables["photoelastic"].update(curve_g2=g2, curve_force_N=force)
    path = _write(tmp_path, tables)
    with pytest.raises(SceneError) as err:
        load_scene(path)
    _check_one_line(err.value, path, "photoelastic.curve_g2")
