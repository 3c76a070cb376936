"""Reading processed run directories and grouping them by intruder (SPEC.md, "Outputs of fit").

A run directory holds ``trajectory.csv`` (one row per frame, SPEC columns; the
force and cluster columns are absent when those stages were skipped) and
``run.json`` (``frames``, ``impact_frame``, ``v0_m_s``, ``t_stop_s``,
``z_stop_m``, ``stages``, ``timings_s``, ``scene``, ``version``).

A run that cannot be used (missing file, broken JSON, a scene that does not
validate, missing kinematic columns) is *reported and left out*: the readers
return a list of one-line problems next to the good runs instead of raising.

Examples
--------
>>> runs, problems = load_runs(["out/run_s1_v4"])            # doctest: +SKIP
>>> groups = group_runs(runs)                                # doctest: +SKIP
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import InputError
from ..geometry import IntruderGeometry
from ..regions import FORCE_REGIONS
from ..scene import Intruder, Scene, scene_from_dict

TRAJECTORY_FILE = "trajectory.csv"
RUN_FILE = "run.json"

#: Columns every run needs for the force law and the rotation fit (SPEC trajectory.csv).
KINEMATIC_COLUMNS = ("t_s", "z_m", "theta_rad", "vz_m_s", "az_m_s2")
#: Optional columns, used when present (SPEC trajectory.csv).
OPTIONAL_COLUMNS = ("frame", "x_m", "vx_m_s", "omega_rad_s", "F_left_N", "F_right_N",
                    "F_tip_N", "F_z_N", "cluster_size")
#: Keys of run.json that the fit reads (SPEC run.json).
RUN_KEYS = ("v0_m_s", "t_stop_s", "z_stop_m", "scene")


@dataclass
class Run:
    """One processed trajectory.

    Attributes
    ----------
    path : Path
        The run directory.
    name : str
        Short name of the run (the directory name; made unique by :func:`load_runs`).
    scene : Scene
        The scene as stored in ``run.json``.
    columns : dict of str to ndarray
        ``trajectory.csv`` as float arrays (empty cells are NaN).
    v0_m_s, t_stop_s, z_stop_m : float
        Impact speed [m/s], stop time [s] and stop depth [m] from ``run.json``.
    meta : dict
        The whole ``run.json``.
    """

    path: Path
    name: str
    scene: Scene
    columns: dict
    v0_m_s: float
    t_stop_s: float
    z_stop_m: float
    meta: dict = field(repr=False, default_factory=dict)

    @property
    def intruder(self) -> Intruder:
        return self.scene.intruder

    @property
    def mass_kg(self) -> float:
        return float(self.scene.intruder.mass_kg)

    @property
    def gravity_m_s2(self) -> float:
        return float(self.scene.bed.gravity_m_s2)

    def has(self, *names: str) -> bool:
        """True when every column in ``names`` is present and not all NaN."""
        return all(n in self.columns and np.isfinite(self.columns[n]).any() for n in names)

    def out_of_range(self, sections=FORCE_REGIONS) -> np.ndarray:
        """Mask of rows on which a force section was above the calibrated G2 range.

        From ``run.json``'s ``force_out_of_range_frames`` (per section, the
        ``[first, stop)`` runs of frames whose force is extrapolated; rows are
        matched by the ``frame`` column, else by position). All False for a run
        that does not list them (older runs, or no force stage).

        Parameters
        ----------
        sections : iterable of str
            The sections whose flags count (``left``, ``right``, ``tip``).
        """
        n = len(self.columns["t_s"])
        frame = self.columns.get("frame")
        frame = np.arange(n, dtype=float) if frame is None else frame
        flags = np.zeros(n, bool)
        listed = self.meta.get("force_out_of_range_frames")
        if not isinstance(listed, dict):
            return flags
        for name in sections:
            for pair in listed.get(name) or []:
                try:
                    a, b = (float(v) for v in pair)
                except (TypeError, ValueError):
                    continue
                flags |= (frame >= a) & (frame < b)
        return flags

    def moving(self) -> np.ndarray:
        """Mask of rows after impact and up to the stop (``0 <= t_s <= t_stop_s``)."""
        t = self.columns["t_s"]
        stop = self.t_stop_s if math.isfinite(self.t_stop_s) else np.inf
        return np.isfinite(t) & (t >= 0.0) & (t <= stop)

    @property
    def impact_energy_J(self) -> float:
        """Kinetic energy at impact, m v0^2 / 2 [J]."""
        return 0.5 * self.mass_kg * self.v0_m_s ** 2


@dataclass
class Group:
    """All runs of one intruder (one distinct ``[intruder]`` table).

    Attributes
    ----------
    name : str
        Unique human name, e.g. ``triangle s=1.5``.
    intruder : Intruder
    geometry : IntruderGeometry
    runs : list of Run
    """

    name: str
    intruder: Intruder
    geometry: IntruderGeometry
    runs: list

    @property
    def mass_kg(self) -> float:
        return float(self.intruder.mass_kg)

    @property
    def gravity_m_s2(self) -> float:
        """Gravity of the group's beds (median over runs) [m/s^2]."""
        return float(np.median([r.gravity_m_s2 for r in self.runs]))

    @property
    def grain_diameter_m(self) -> float:
        """Grain diameter of the group's beds (median over runs) [m]."""
        return float(np.median([r.scene.bed.grain_diameter_m for r in self.runs]))

    @property
    def slope(self) -> float:
        """Nose slope s (0 for an ellipse, which has no pointed tip)."""
        return float(self.intruder.slope) if self.intruder.shape == "triangle" else 0.0


def _finite_float(value, what: str, src: str) -> float:
    if value is None:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{src}: {what}: must be a number, got {value!r}")
    return float(value)


def read_run(path: str | Path) -> Run:
    """Read one run directory.

    Parameters
    ----------
    path : str or Path
        Directory holding ``trajectory.csv`` and ``run.json``.

    Returns
    -------
    Run

    Raises
    ------
    InputError
        One line naming the file and what is wrong (missing file, broken JSON,
        invalid scene, missing kinematic columns, no row after impact).
    """
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"{path}: not a run directory")
    run_json, traj_csv = path / RUN_FILE, path / TRAJECTORY_FILE
    for f in (run_json, traj_csv):
        if not f.is_file():
            raise InputError(f"{f}: file not found")
    try:
        meta = json.loads(run_json.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{run_json}: cannot read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{run_json}: invalid JSON ({exc.msg}, line {exc.lineno})") from None
    if not isinstance(meta, dict):
        raise InputError(f"{run_json}: expected a JSON object")
    for key in RUN_KEYS:
        if key not in meta:
            raise InputError(f"{run_json}: {key}: missing key")
    scene = scene_from_dict(meta["scene"], source=f"{run_json}: scene")
    v0 = _finite_float(meta["v0_m_s"], "v0_m_s", str(run_json))
    t_stop = _finite_float(meta["t_stop_s"], "t_stop_s", str(run_json))
    z_stop = _finite_float(meta["z_stop_m"], "z_stop_m", str(run_json))
    try:
        table = pd.read_csv(traj_csv)
    except (OSError, UnicodeDecodeError, pd.errors.ParserError,
            pd.errors.EmptyDataError) as exc:
        raise InputError(f"{traj_csv}: cannot read as CSV ({str(exc).splitlines()[0]})") from None
    missing = [c for c in KINEMATIC_COLUMNS if c not in table.columns]
    if missing:
        raise InputError(f"{traj_csv}: missing column{'s' if len(missing) > 1 else ''} "
                         f"{', '.join(missing)}")
    columns = {}
    for name in KINEMATIC_COLUMNS + OPTIONAL_COLUMNS:
        if name in table.columns:
            col = pd.to_numeric(table[name], errors="coerce").to_numpy(dtype=float)
            columns[name] = col
    run = Run(path=path, name=path.name or str(path), scene=scene, columns=columns,
              v0_m_s=v0, t_stop_s=t_stop, z_stop_m=z_stop, meta=meta)
    if not np.isfinite(v0):
        raise InputError(f"{run_json}: v0_m_s: not a finite number")
    moving = run.moving() & np.isfinite(columns["z_m"]) & np.isfinite(columns["vz_m_s"]) \
        & np.isfinite(columns["az_m_s2"])
    if moving.sum() < 2:
        raise InputError(f"{traj_csv}: fewer than 2 usable rows between impact and stop")
    return run


def expand_run_dirs(paths) -> list[Path]:
    """Run directories given on the command line; a folder of run folders is expanded.

    A directory that has neither ``trajectory.csv`` nor ``run.json`` but has
    sub-directories that do stands for those (sorted by name).
    """
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir() and not (p / RUN_FILE).exists() and not (p / TRAJECTORY_FILE).exists():
            subs = sorted(q for q in p.iterdir()
                          if q.is_dir() and ((q / RUN_FILE).exists()
                                             or (q / TRAJECTORY_FILE).exists()))
            if subs:
                out.extend(subs)
                continue
        out.append(p)
    return out


def load_runs(paths) -> tuple[list[Run], list[str]]:
    """Read many run directories; the ones that cannot be used are reported, not raised.

    Parameters
    ----------
    paths : iterable of str or Path
        Run directories (a folder of run folders is expanded, see :func:`expand_run_dirs`).

    Returns
    -------
    runs : list of Run
        The usable runs, each directory once, names made unique (``name``,
        ``name~2`` ...).
    problems : list of str
        One line per run left out.
    """
    runs, problems = [], []
    seen: dict[str, int] = {}
    read: set[Path] = set()
    for p in expand_run_dirs(paths):
        key = Path(p).resolve()
        if key in read:                 # the same directory given twice counts once
            continue
        read.add(key)
        try:
            run = read_run(p)
        except InputError as exc:
            problems.append(f"{exc} (left out)")
            continue
        base = run.name
        seen[base] = seen.get(base, 0) + 1
        if seen[base] > 1:
            run.name = f"{base}~{seen[base]}"
        runs.append(run)
    return runs, problems


def group_runs(runs: list[Run]) -> list[Group]:
    """Group runs by intruder (``Intruder.key()``); camera set-ups may differ.

    Groups are ordered by shape, then slope / nose length, then mass; names are
    the intruder's label, made unique when two intruders share it.
    """
    by_key: dict[tuple, list[Run]] = {}
    for run in runs:
        by_key.setdefault(run.intruder.key(), []).append(run)

    def order(key):
        shape, width, area, mass, slope, nose, tip = key
        return (shape, slope if slope is not None else -1.0,
                nose if nose is not None else -1.0, width, area, mass,
                tip if tip is not None else -1.0)

    keys = sorted(by_key, key=order)
    labels = [by_key[k][0].intruder.label() for k in keys]
    groups = []
    for k, label in zip(keys, labels):
        name = label
        if labels.count(label) > 1:
            it = by_key[k][0].intruder
            name = (f"{label} W={1e3 * it.width_m:g}mm A={1e4 * it.area_m2:g}cm2 "
                    f"m={1e3 * it.mass_kg:g}g")
            if it.tip_radius_m is not None:
                name += f" r={1e3 * it.tip_radius_m:g}mm"
        members = sorted(by_key[k], key=lambda r: (r.v0_m_s, r.name))
        intruder = members[0].intruder
        groups.append(Group(name=name, intruder=intruder,
                            geometry=IntruderGeometry(intruder), runs=members))
    return groups

