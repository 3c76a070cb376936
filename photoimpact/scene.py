"""Scene files: one intruder filmed with one camera set-up (SPEC.md, "Scene file").

A scene is read from TOML and validated completely before anything runs. Every
problem is reported as a :class:`~photoimpact.errors.SceneError` whose message is
one line naming the file, the key and what is wrong, for example::

    scene.toml: intruder.mass_kg: must be > 0, got -0.2

Examples
--------
>>> from photoimpact.scene import load_scene
>>> scene = load_scene("pipelines/triangle_s1.5.toml")      # doctest: +SKIP
>>> scene.intruder.slope                                      # doctest: +SKIP
1.5
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from .errors import SceneError

#: Standard gravity [m/s^2], the default of ``bed.gravity_m_s2`` (SPEC.md).
STANDARD_GRAVITY_M_S2 = 9.81
#: Default bright-pixel threshold: 10 % above the local background (Clark et al., Sec. II A).
DEFAULT_BRIGHT_THRESHOLD = 0.10

SHAPES = ("triangle", "ellipse")
#: Longest tail accepted, in intruder widths: the paper's intruders have tails of about
#: one width; an area given in mm^2 instead of m^2 (10^6 too large) would make one of
#: kilometres, whose outline alone does not fit in memory.
MAX_TAIL_WIDTHS = 100.0
#: Highest frame rate accepted [frames/s]: the fastest cameras record ~10^7 frames/s; far
#: above (10^300) the kinematics' time steps underflow.
MAX_FPS = 1.0e8
#: Fewest points of a calibration curve with G2 > 0 (the curve is interpolated through
#: those, :class:`photoimpact.stages.g2.G2ToForce`: it needs two).
MIN_CURVE_POINTS = 2
APPEARANCES = ("dark", "bright")


@dataclass(frozen=True)
class Camera:
    """Camera set-up.

    Attributes
    ----------
    fps : float
        Frame rate [frames/s].
    m_per_px : float
        Scale [m/pixel], square pixels.
    """

    fps: float
    m_per_px: float


@dataclass(frozen=True)
class Bed:
    """Granular bed.

    Attributes
    ----------
    surface_row : float
        Image row of the undisturbed bed surface (may be fractional) [px].
    grain_diameter_m : float
        Mean grain diameter d [m].
    gravity_m_s2 : float
        Gravitational acceleration [m/s^2].
    """

    surface_row: float
    grain_diameter_m: float
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2


@dataclass(frozen=True)
class Intruder:
    """Intruder: a nose joined to a rectangular tail of the same width.

    Attributes
    ----------
    shape : str
        ``"triangle"`` or ``"ellipse"``.
    width_m : float
        Width W [m].
    area_m2 : float
        Total area A of nose and tail [m^2].
    mass_kg : float
        Mass m [kg].
    appearance : str
        ``"dark"`` or ``"bright"`` against bed and background.
    slope : float or None
        Triangle only: side slope s (nose height s W / 2).
    nose_length_m : float or None
        Ellipse only: vertical semi-axis [m].
    tip_radius_m : float or None
        Triangle only: radius of the rounded tip [m].
    """

    shape: str
    width_m: float
    area_m2: float
    mass_kg: float
    appearance: str = "dark"
    slope: float | None = None
    nose_length_m: float | None = None
    tip_radius_m: float | None = None

    @property
    def has_tip(self) -> bool:
        """True for a pointed nose (triangle with s > 0), which has a tip region."""
        return self.shape == "triangle" and (self.slope or 0.0) > 0.0

    def key(self) -> tuple:
        """Identity of the intruder, used to group trajectories in ``fit``."""
        return (self.shape, self.width_m, self.area_m2, self.mass_kg, self.slope,
                self.nose_length_m, self.tip_radius_m)

    def label(self) -> str:
        """Short human name, e.g. ``triangle s=1.5`` or ``ellipse L=48.2mm``."""
        if self.shape == "triangle":
            return f"triangle s={self.slope:g}"
        return f"ellipse L={1e3 * self.nose_length_m:.1f}mm"


@dataclass(frozen=True)
class Photoelastic:
    """Photoelastic calibration and bright-pixel threshold.

    Attributes
    ----------
    newton_per_g2 : float or None
        Force per unit of summed G^2 on flattened frames [N], the linear
        calibration. ``None`` when no calibration is known.
    bright_threshold : float
        A pixel is bright when it exceeds the local background by this fraction.
    curve_g2 : tuple of float
        Non-linear calibration: summed G^2 of one grain-sized patch at the loads
        ``curve_force_N`` (increasing). Empty when only the linear factor is known.
    curve_force_N : tuple of float
        Loads [N] of the calibration curve.
    g2_range : tuple of float
        Calibrated range of per-grain summed G^2 (low, high); empty when unknown.
    patch_px : float or None
        Side of the grain-sized patch [px] over which ``curve_g2`` was measured.
    """

    newton_per_g2: float | None = None
    bright_threshold: float = DEFAULT_BRIGHT_THRESHOLD
    curve_g2: tuple = ()
    curve_force_N: tuple = ()
    g2_range: tuple = ()
    patch_px: float | None = None


@dataclass(frozen=True)
class Scene:
    """One intruder filmed with one camera set-up.

    Attributes
    ----------
    camera, bed, intruder, photoelastic
        The tables of the scene file.
    source : str
        Where the scene was read from (for messages), or ``"<scene>"``.
    """

    camera: Camera
    bed: Bed
    intruder: Intruder
    photoelastic: Photoelastic = field(default_factory=Photoelastic)
    source: str = "<scene>"

    def to_dict(self) -> dict:
        """The scene as TOML-ready nested dicts (``None`` values left out)."""
        out = {}
        for name in ("camera", "bed", "intruder", "photoelastic"):
            table = {k: (list(v) if isinstance(v, tuple) else v)
                     for k, v in asdict(getattr(self, name)).items()}
            out[name] = {k: v for k, v in table.items() if v is not None and v != []}
        return out


# ---------------------------------------------------------------------------
# validation

_TABLES = {"camera": Camera, "bed": Bed, "intruder": Intruder, "photoelastic": Photoelastic}
_REQUIRED_TABLES = ("camera", "bed", "intruder")
_LIST_KEYS = {"curve_g2", "curve_force_N", "g2_range"}


def _number(src: str, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SceneError(f"{src}: {key}: must be a number, got {type(value).__name__} {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise SceneError(f"{src}: {key}: must be finite, got {value}")
    return value


def _positive(src: str, key: str, value: Any) -> float:
    value = _number(src, key, value)
    if value <= 0:
        raise SceneError(f"{src}: {key}: must be > 0, got {value:g}")
    return value


def _number_list(src: str, key: str, value: Any) -> tuple:
    if not isinstance(value, list):
        raise SceneError(f"{src}: {key}: must be a list of numbers, got {type(value).__name__}")
    return tuple(_number(src, f"{key}[{i}]", v) for i, v in enumerate(value))


def scene_from_dict(data: dict, source: str = "<scene>") -> Scene:
    """Validate nested dicts (as read from TOML) and build a :class:`Scene`.

    Parameters
    ----------
    data : dict
        Tables ``camera``, ``bed``, ``intruder`` and optionally ``photoelastic``.
    source : str
        Name used in error messages (usually the file path).

    Returns
    -------
    Scene

    Raises
    ------
    SceneError
        On an unknown or missing key, a wrong type or an impossible value.
    """
    src = source
    if not isinstance(data, dict):
        raise SceneError(f"{src}: not a table of tables")
    for name in data:
        if name not in _TABLES:
            raise SceneError(f"{src}: {name}: unknown table (expected one of "
                             f"{', '.join(_TABLES)})")
    for name in _REQUIRED_TABLES:
        if name not in data:
            raise SceneError(f"{src}: [{name}]: missing table")
    tables: dict[str, dict] = {}
    for name, cls in _TABLES.items():
        raw = data.get(name, {})
        if not isinstance(raw, dict):
            raise SceneError(f"{src}: {name}: must be a table")
        allowed = {f.name for f in fields(cls)}
        for key in raw:
            if key not in allowed:
                raise SceneError(f"{src}: {name}.{key}: unknown key")
        tables[name] = dict(raw)

    cam = tables["camera"]
    for key in ("fps", "m_per_px"):
        if key not in cam:
            raise SceneError(f"{src}: camera.{key}: missing key")
    camera = Camera(fps=_positive(src, "camera.fps", cam["fps"]),
                    m_per_px=_positive(src, "camera.m_per_px", cam["m_per_px"]))
    if camera.fps > MAX_FPS:
        raise SceneError(f"{src}: camera.fps: at most {MAX_FPS:g} frames/s, got {camera.fps:g}")

    bd = tables["bed"]
    for key in ("surface_row", "grain_diameter_m"):
        if key not in bd:
            raise SceneError(f"{src}: bed.{key}: missing key")
    surface_row = _number(src, "bed.surface_row", bd["surface_row"])
    if surface_row < 0:
        raise SceneError(f"{src}: bed.surface_row: must be >= 0, got {surface_row:g}")
    bed = Bed(surface_row=surface_row,
              grain_diameter_m=_positive(src, "bed.grain_diameter_m", bd["grain_diameter_m"]),
              gravity_m_s2=_positive(src, "bed.gravity_m_s2",
                                     bd.get("gravity_m_s2", STANDARD_GRAVITY_M_S2)))

    it = tables["intruder"]
    for key in ("shape", "width_m", "area_m2", "mass_kg"):
        if key not in it:
            raise SceneError(f"{src}: intruder.{key}: missing key")
    shape = it["shape"]
    if shape not in SHAPES:
        raise SceneError(f"{src}: intruder.shape: must be one of {SHAPES}, got {shape!r}")
    appearance = it.get("appearance", "dark")
    if appearance not in APPEARANCES:
        raise SceneError(f"{src}: intruder.appearance: must be one of {APPEARANCES}, "
                         f"got {appearance!r}")
    width = _positive(src, "intruder.width_m", it["width_m"])
    area = _positive(src, "intruder.area_m2", it["area_m2"])
    mass = _positive(src, "intruder.mass_kg", it["mass_kg"])
    slope = nose_length = tip_radius = None
    if shape == "triangle":
        for key in ("slope", "tip_radius_m"):
            if key not in it:
                raise SceneError(f"{src}: intruder.{key}: missing key (needed for a triangle)")
        if "nose_length_m" in it:
            raise SceneError(f"{src}: intruder.nose_length_m: only for shape = \"ellipse\"")
        slope = _number(src, "intruder.slope", it["slope"])
        if slope < 0:
            raise SceneError(f"{src}: intruder.slope: must be >= 0, got {slope:g}")
        tip_radius = _number(src, "intruder.tip_radius_m", it["tip_radius_m"])
        if tip_radius < 0:
            raise SceneError(f"{src}: intruder.tip_radius_m: must be >= 0, got {tip_radius:g}")
    else:
        if "nose_length_m" not in it:
            raise SceneError(f"{src}: intruder.nose_length_m: missing key (needed for an ellipse)")
        for key in ("slope", "tip_radius_m"):
            if key in it:
                raise SceneError(f"{src}: intruder.{key}: only for shape = \"triangle\"")
        nose_length = _positive(src, "intruder.nose_length_m", it["nose_length_m"])
    intruder = Intruder(shape=shape, width_m=width, area_m2=area, mass_kg=mass,
                        appearance=appearance, slope=slope, nose_length_m=nose_length,
                        tip_radius_m=tip_radius)
    # geometric feasibility: the tail must have a positive length, the tip must fit
    from .geometry import GeometryError, tail_length_m
    try:
        tail = tail_length_m(intruder)
    except GeometryError as exc:
        raise SceneError(f"{src}: intruder: {exc}") from None
    if tail <= 0:
        raise SceneError(f"{src}: intruder.area_m2: {area:g} m^2 is too small for the nose "
                         f"(the tail would have length {tail:.4g} m)")
    if tail > MAX_TAIL_WIDTHS * width:
        raise SceneError(f"{src}: intruder.area_m2: {area:g} m^2 makes a tail {tail:.4g} m long, "
                         f"over {MAX_TAIL_WIDTHS:g} widths (an area in mm^2? it is in m^2)")

    pe = tables["photoelastic"]
    kwargs: dict[str, Any] = {}
    if "newton_per_g2" in pe:
        kwargs["newton_per_g2"] = _positive(src, "photoelastic.newton_per_g2", pe["newton_per_g2"])
    if "bright_threshold" in pe:
        kwargs["bright_threshold"] = _positive(src, "photoelastic.bright_threshold",
                                               pe["bright_threshold"])
    if "patch_px" in pe:
        kwargs["patch_px"] = _positive(src, "photoelastic.patch_px", pe["patch_px"])
    for key in _LIST_KEYS:
        if key in pe:
            kwargs[key] = _number_list(src, f"photoelastic.{key}", pe[key])
    curve_g2 = kwargs.get("curve_g2", ())
    curve_f = kwargs.get("curve_force_N", ())
    if len(curve_g2) != len(curve_f):
        raise SceneError(f"{src}: photoelastic.curve_g2: has {len(curve_g2)} values but "
                         f"curve_force_N has {len(curve_f)}")
    n_above_zero = sum(g > 0 for g in curve_g2)
    if curve_g2 and n_above_zero < MIN_CURVE_POINTS:
        raise SceneError(f"{src}: photoelastic.curve_g2: a curve needs at least "
                         f"{MIN_CURVE_POINTS} points with G2 > 0, got {n_above_zero}")
    if curve_g2 and (any(b <= a for a, b in zip(curve_g2, curve_g2[1:]))
                     or any(b <= a for a, b in zip(curve_f, curve_f[1:]))):
        raise SceneError(f"{src}: photoelastic.curve_g2: curve must increase strictly in "
                         "both G2 and force")
    if "g2_range" in kwargs and (len(kwargs["g2_range"]) != 2
                                 or kwargs["g2_range"][1] <= kwargs["g2_range"][0]):
        raise SceneError(f"{src}: photoelastic.g2_range: must be [low, high] with low < high")
    photo = Photoelastic(**kwargs)
    return Scene(camera=camera, bed=bed, intruder=intruder, photoelastic=photo, source=str(src))


def read_toml(path: str | Path) -> dict:
    """Read a TOML file, turning every failure into one-line :class:`SceneError`.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    dict
    """
    path = Path(path)
    try:
        text = path.read_bytes()
    except FileNotFoundError:
        raise SceneError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise SceneError(f"{path}: is a directory, expected a TOML file") from None
    except OSError as exc:
        raise SceneError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        return tomllib.loads(text.decode("utf-8"))
    except UnicodeDecodeError:
        raise SceneError(f"{path}: not a UTF-8 text file") from None
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{path}: invalid TOML ({exc})") from None


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file.

    Parameters
    ----------
    path : str or Path
        TOML file in the format of SPEC.md.

    Returns
    -------
    Scene

    Raises
    ------
    SceneError
        With a one-line message naming the file, the key and the problem.
    """
    return scene_from_dict(read_toml(path), source=str(path))


def with_photoelastic(scene: Scene, photo: Photoelastic) -> Scene:
    """Return ``scene`` with its ``[photoelastic]`` table replaced (a calibration)."""
    return Scene(camera=scene.camera, bed=scene.bed, intruder=scene.intruder,
                 photoelastic=photo, source=scene.source)


def load_calibration(path: str | Path, scene: Scene) -> Scene:
    """Apply a calibration file (a ``[photoelastic]`` table) to a scene.

    Values in the calibration override the scene's; keys it does not give are
    kept from the scene.

    Parameters
    ----------
    path : str or Path
        TOML written by ``photoimpact calibrate``.
    scene : Scene

    Returns
    -------
    Scene
    """
    data = read_toml(path)
    if set(data) != {"photoelastic"}:
        extra = sorted(set(data) - {"photoelastic"})
        what = f"unknown table {extra[0]}" if extra else "missing table [photoelastic]"
        raise SceneError(f"{path}: {what}")
    merged = scene.to_dict()
    merged["photoelastic"] = {**merged.get("photoelastic", {}), **data["photoelastic"]}
    checked = scene_from_dict(merged, source=str(path))
    return with_photoelastic(scene, checked.photoelastic)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def dumps_tables(tables: dict) -> str:
    """Write nested dicts of scalars and lists as TOML text (no dependency needed)."""
    lines = []
    for name, table in tables.items():
        lines.append(f"[{name}]")
        for key, value in table.items():
            if value is None:
                continue
            lines.append(f"{key} = {_toml_value(value)}")
        lines.append("")
    return "\n".join(lines)


def dumps_scene(scene: Scene) -> str:
    """The scene as TOML text that :func:`load_scene` reads back to an equal scene."""
    return dumps_tables(scene.to_dict())
