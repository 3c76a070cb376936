"""Study recipes: which intruders, which impact speeds, which stacks (``photoimpact study``).

A recipe is a TOML file::

    [study]
    name = "default"
    render_missing = true        # render stacks that do not exist with `synth`
    seed = 1                     # first seed; each rendered trajectory gets its own
    height_px = 292              # synth options for rendered stacks (optional)
    width_px = 128
    fps = 20000.0
    m_per_px = 1.0e-3
    surface_row = 60.0           # bed surface row of rendered stacks
    workers = 2                  # local worker processes (default: all cores)
    keep_stacks = true           # false: delete each rendered frames.tif once processed

    [[intruder]]
    scene = "triangle_s1.5.toml" # relative to the recipe file
    v0_m_s = [2.5, 3.5, 4.5]

    [[stack]]                    # an existing recording, processed as it is
    frames = "../sample_data/frames.tif"
    scene = "../sample_data/scene.toml"
    calibration = "../sample_data/calibration.toml"   # optional

Paths are relative to the recipe's folder.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from .errors import InputError
from .scene import Scene, load_scene, read_toml, scene_from_dict

_STUDY_KEYS = {"name", "render_missing", "seed", "height_px", "width_px", "fps", "m_per_px",
               "workers", "duration_s", "keep_stacks", "surface_row"}
_INTRUDER_KEYS = {"scene", "v0_m_s"}
_STACK_KEYS = {"frames", "scene", "calibration"}


@dataclass(frozen=True)
class Trajectory:
    """One trajectory of a study: an existing stack, or one to render.

    Attributes
    ----------
    name : str
        Unique name, used for folder names.
    scene : Scene
        The scene (camera overrides of the recipe applied for rendered stacks).
    v0_m_s : float or None
        Impact speed to render; None for an existing stack.
    seed : int or None
        Seed of the rendered stack.
    frames : Path or None
        Existing stack; None when it is to be rendered.
    calibration : Path or None
        Calibration file of an existing stack.
    """

    name: str
    scene: Scene
    v0_m_s: float | None = None
    seed: int | None = None
    frames: Path | None = None
    calibration: Path | None = None


@dataclass(frozen=True)
class Recipe:
    """A parsed, validated recipe.

    Attributes
    ----------
    name : str
    path : Path
    render_missing : bool
    synth_options : dict
        ``height_px``, ``width_px``, ``duration_s`` for rendered stacks.
    workers : int or None
    keep_stacks : bool
        Keep rendered frame stacks after processing (they are large).
    trajectories : list of Trajectory
    """

    name: str
    path: Path
    render_missing: bool
    synth_options: dict = field(default_factory=dict)
    workers: int | None = None
    keep_stacks: bool = True
    trajectories: list = field(default_factory=list)


def _check_keys(src: str, where: str, table: dict, allowed: set) -> None:
    for key in table:
        if key not in allowed:
            raise InputError(f"{src}: {where}.{key}: unknown key")


def _path(src: str, base: Path, key: str, value) -> Path:
    """A path of the recipe, relative to its folder (one-line error if not a string)."""
    if not isinstance(value, str) or not value:
        raise InputError(f"{src}: {key}: must be a path in quotes, got {value!r}")
    return base / value


def _num(src: str, key: str, value, positive: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"{src}: {key}: must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise InputError(f"{src}: {key}: must be > 0, got {value!r}")
    return float(value)


def load_recipe(path: str | Path) -> Recipe:
    """Read and validate a study recipe.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    Recipe

    Raises
    ------
    InputError
        One line naming the file and the key.
    """
    path = Path(path)
    data = read_toml(path)
    src = str(path)
    base = path.parent
    for key in data:
        if key not in ("study", "intruder", "stack"):
            raise InputError(f"{src}: {key}: unknown table (expected study, intruder, stack)")
    study = data.get("study", {})
    if not isinstance(study, dict):
        raise InputError(f"{src}: study: must be a table")
    _check_keys(src, "study", study, _STUDY_KEYS)
    name = str(study.get("name", path.stem))
    render_missing = study.get("render_missing", True)
    if not isinstance(render_missing, bool):
        raise InputError(f"{src}: study.render_missing: must be true or false")
    keep_stacks = study.get("keep_stacks", True)
    if not isinstance(keep_stacks, bool):
        raise InputError(f"{src}: study.keep_stacks: must be true or false")
    seed0 = study.get("seed", 1)
    if isinstance(seed0, bool) or not isinstance(seed0, int) or seed0 < 0:
        raise InputError(f"{src}: study.seed: must be a non-negative integer")
    workers = study.get("workers")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or workers < 1):
        raise InputError(f"{src}: study.workers: must be a positive integer")
    synth_options = {}
    for key in ("height_px", "width_px"):
        if key in study:
            v = study[key]
            if isinstance(v, bool) or not isinstance(v, int) or v < 16:
                raise InputError(f"{src}: study.{key}: must be an integer >= 16")
            synth_options[key] = v
    if "duration_s" in study:
        synth_options["duration_s"] = _num(src, "study.duration_s", study["duration_s"])
    camera_over = {k: _num(src, f"study.{k}", study[k]) for k in ("fps", "m_per_px")
                   if k in study}

    trajectories: list[Trajectory] = []
    seed = seed0
    intruders = data.get("intruder", [])
    stacks = data.get("stack", [])
    if not isinstance(intruders, list) or not isinstance(stacks, list):
        raise InputError(f"{src}: intruder and stack must be arrays of tables ([[intruder]])")
    for i, entry in enumerate(intruders):
        where = f"intruder[{i}]"
        if not isinstance(entry, dict):
            raise InputError(f"{src}: {where}: must be a table")
        _check_keys(src, where, entry, _INTRUDER_KEYS)
        if "scene" not in entry or "v0_m_s" not in entry:
            raise InputError(f"{src}: {where}: needs scene and v0_m_s")
        scene = load_scene(_path(src, base, f"{where}.scene", entry["scene"]))
        if camera_over or "surface_row" in study:
            d = scene.to_dict()
            d["camera"].update(camera_over)
            if "surface_row" in study:
                row = _num(src, "study.surface_row", study["surface_row"], positive=False)
                if row < 0:
                    raise InputError(f"{src}: study.surface_row: must be >= 0, got {row:g}")
                d["bed"]["surface_row"] = row
            scene = scene_from_dict(d, source=scene.source)
        speeds = entry["v0_m_s"]
        speeds = speeds if isinstance(speeds, list) else [speeds]
        if not speeds:
            raise InputError(f"{src}: {where}.v0_m_s: empty list")
        stem = Path(entry["scene"]).stem
        for v in speeds:
            v0 = _num(src, f"{where}.v0_m_s", v)
            trajectories.append(Trajectory(name=f"{stem}_v{v0:.2f}_seed{seed}", scene=scene,
                                           v0_m_s=v0, seed=seed))
            seed += 1
    for i, entry in enumerate(stacks):
        where = f"stack[{i}]"
        if not isinstance(entry, dict):
            raise InputError(f"{src}: {where}: must be a table")
        _check_keys(src, where, entry, _STACK_KEYS)
        if "frames" not in entry or "scene" not in entry:
            raise InputError(f"{src}: {where}: needs frames and scene")
        frames = _path(src, base, f"{where}.frames", entry["frames"])
        if not frames.exists():
            raise InputError(f"{src}: {where}.frames: {frames} does not exist")
        cal = (_path(src, base, f"{where}.calibration", entry["calibration"])
               if "calibration" in entry else None)
        if cal is not None and not cal.exists():
            raise InputError(f"{src}: {where}.calibration: {cal} does not exist")
        scene = load_scene(_path(src, base, f"{where}.scene", entry["scene"]))
        trajectories.append(Trajectory(name=f"stack{i}_{frames.parent.name}_{frames.stem}",
                                       scene=scene, frames=frames, calibration=cal))
    if not trajectories:
        raise InputError(f"{src}: no [[intruder]] or [[stack]] entries")
    names = [t.name for t in trajectories]
    if len(set(names)) != len(names):
        raise InputError(f"{src}: two trajectories would share a name; give distinct scenes/speeds")
    return Recipe(name=name, path=path, render_missing=render_missing,
                  synth_options=synth_options, workers=workers, keep_stacks=keep_stacks,
                  trajectories=trajectories)
