"""Which stages a run needs, and why the others are skipped (DESIGN.md, "plan").

The plan is derived from the scene and from what the user asked for
(``process --only``). It is printed, stored in ``run.json`` under ``stages``
(name -> ``"ran"`` or ``"skipped: reason"``) and decides which columns
``trajectory.csv`` has.

Stages
------
``flatten``
    Background flattening; needed by the force and cluster stages (the pose fit
    only normalises locally).
``pose``
    Intruder centre of mass and tilt in every frame; always runs.
``kinematics``
    Low-pass derivatives; always runs (v0, the stop and every column after the
    pose need it, and it costs nothing next to the image stages).
``forces``
    G2 over the side bands (and the tip disk for a pointed nose), calibrated.
``clusters``
    Bright-pixel cluster size.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .errors import InputError
from .scene import Scene

#: Stages in the order they run.
STAGES = ("flatten", "pose", "kinematics", "forces", "clusters")
#: What ``--only`` may name.
REQUESTABLE = ("pose", "kinematics", "forces", "clusters")

POSE_COLUMNS = ["frame", "t_s", "x_m", "z_m", "theta_rad"]
KINEMATICS_COLUMNS = ["vx_m_s", "vz_m_s", "az_m_s2", "omega_rad_s"]
CLUSTER_COLUMNS = ["cluster_size"]


@dataclass
class Plan:
    """Decisions for one run.

    Attributes
    ----------
    stages : dict
        Stage name -> ``"ran"`` (or ``"will run"`` before the run) or ``"skipped: reason"``.
    regions : list of str
        G2 regions placed on each frame (``left``, ``right`` and ``tip`` for a pointed nose).
    notes : list of str
        Other decisions worth telling the user.
    """

    stages: dict = field(default_factory=dict)
    regions: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    def runs(self, stage: str) -> bool:
        """True when ``stage`` is planned to run."""
        return not self.stages[stage].startswith("skipped")

    def columns(self) -> list[str]:
        """The ``trajectory.csv`` columns of the stages that run, in SPEC order."""
        cols = list(POSE_COLUMNS) + list(KINEMATICS_COLUMNS)
        if self.runs("forces"):
            cols += ["F_left_N", "F_right_N"] + (["F_tip_N"] if "tip" in self.regions else [])
            cols += ["F_z_N"]
        if self.runs("clusters"):
            cols += CLUSTER_COLUMNS
        return cols

    def mark_ran(self) -> None:
        """Turn every planned stage into ``"ran"`` once the run is complete."""
        for name, state in self.stages.items():
            if not state.startswith("skipped"):
                self.stages[name] = "ran"

    def describe(self) -> str:
        """One line per stage, for the terminal."""
        width = max(len(n) for n in self.stages)
        return "\n".join(f"  {n:<{width}}  {s}" for n, s in self.stages.items())


def parse_only(text: str | None) -> set[str] | None:
    """Parse ``--only`` (comma-separated stage names); ``None`` means everything.

    Raises
    ------
    InputError
        On an unknown stage name.
    """
    if text is None:
        return None
    names = {t.strip() for t in text.split(",") if t.strip()}
    unknown = sorted(names - set(REQUESTABLE))
    if unknown or not names:
        raise InputError(f"--only: unknown stage {unknown[0] if unknown else '(empty)'!r}; "
                         f"choose from {', '.join(REQUESTABLE)}")
    return names


def make_plan(scene: Scene, only: set[str] | None = None) -> Plan:
    """Decide which stages run for ``scene`` when the user asked for ``only``.

    Parameters
    ----------
    scene : Scene
        The scene, with any calibration already applied.
    only : set of str or None
        Stages requested with ``--only``; ``None`` for all.

    Returns
    -------
    Plan
    """
    asked = set(REQUESTABLE) if only is None else set(only)
    why_not = f"not requested (--only {','.join(sorted(asked))})"
    plan = Plan()
    photo = scene.photoelastic
    forces = "will run"
    if "forces" not in asked:
        forces = f"skipped: {why_not}"
    elif photo.newton_per_g2 is None and not photo.curve_g2:
        forces = ("skipped: no calibration (give --calibration CAL.toml from "
                  "`photoimpact calibrate`, or photoelastic.newton_per_g2 in the scene)")
    clusters = "will run" if "clusters" in asked else f"skipped: {why_not}"
    image = not forces.startswith("skipped") or not clusters.startswith("skipped")
    plan.stages["flatten"] = ("will run" if image else
                              "skipped: no force or cluster stage needs flattened frames")
    plan.stages["pose"] = "will run"
    plan.stages["kinematics"] = "will run"
    plan.stages["forces"] = forces
    plan.stages["clusters"] = clusters
    if not forces.startswith("skipped"):
        plan.regions = ["left", "right"]
        if scene.intruder.has_tip:
            plan.regions.append("tip")
        else:
            plan.notes.append(f"no tip region: {scene.intruder.label()} has no pointed tip")
    return plan
