"""Shared fixtures: the repository root, the paper's intruders, calibrated synthetic stacks."""

from __future__ import annotations

from pathlib import Path

import pytest

from photoimpact.geometry import IntruderGeometry
from photoimpact.scene import Intruder

#: The paper's intruders (Clark, Petersen & Behringer, Sec. III B).
PAPER_WIDTH_M = 0.0965
PAPER_AREA_M2 = 0.0107
PAPER_MASS_KG = 0.219
PAPER_TIP_RADIUS_M = 0.0015


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository's top folder (holds ``pipelines/``)."""
    return Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def paper_triangle():
    """Factory ``paper_triangle(slope, tip_radius_m=0.0015)`` -> IntruderGeometry of the
    paper's triangular intruder (W = 9.65 cm, A = 0.0107 m^2, m = 0.219 kg)."""
    def make(slope: float, tip_radius_m: float = PAPER_TIP_RADIUS_M) -> IntruderGeometry:
        return IntruderGeometry(Intruder("triangle", PAPER_WIDTH_M, PAPER_AREA_M2,
                                         PAPER_MASS_KG, slope=float(slope),
                                         tip_radius_m=tip_radius_m))
    return make


@pytest.fixture(scope="session")
def paper_ellipse():
    """Factory ``paper_ellipse(nose_length_m)`` -> IntruderGeometry of an elliptical nose
    with the paper triangles' W, A and m."""
    def make(nose_length_m: float) -> IntruderGeometry:
        return IntruderGeometry(Intruder("ellipse", PAPER_WIDTH_M, PAPER_AREA_M2,
                                         PAPER_MASS_KG, nose_length_m=float(nose_length_m)))
    return make


@pytest.fixture(scope="session")
def render_calibrated():
    """Factory ``render_calibrated(out, scene_file, v0, seed, *, fps, m_per_px, surface_row,
    height_px, width_px, duration_s=None)`` -> ``out``: a synthetic stack rendered by
    :func:`photoimpact.synth.driver.synthesize` with the given camera, and its
    ``calibration.toml`` written by ``photoimpact calibrate`` from its calibration frames."""
    from photoimpact.cli import main
    from photoimpact.scene import load_scene
    from photoimpact.synth.driver import scene_with_overrides, synthesize

    def make(out: Path, scene_file: Path, v0: float, seed: int, *, fps: float,
             m_per_px: float, surface_row: float, height_px: int, width_px: int,
             duration_s: float | None = None) -> Path:
        scene = scene_with_overrides(load_scene(scene_file), fps=fps, m_per_px=m_per_px,
                                     surface_row=surface_row)
        synthesize(scene, v0, seed, out, height_px=height_px, width_px=width_px,
                   duration_s=duration_s, progress=False)
        assert main(["calibrate", str(out / "calibration.tif"), "--forces",
                     str(out / "calibration.csv"), "--scene", str(out / "scene.toml"),
                     "--out", str(out / "calibration.toml")]) == 0
        return out
    return make
