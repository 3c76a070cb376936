"""``photoimpact synth``: one synthetic impact, from the world to the files of SPEC.md.

The pieces: the truth trajectory (:mod:`~photoimpact.synth.dynamics`), the packing
(:mod:`~photoimpact.synth.bed`), the collisions and chains
(:mod:`~photoimpact.synth.chains`) and the camera (:mod:`~photoimpact.synth.render`).
This module runs them frame by frame and writes, into ``DIR``:

* ``frames.tif`` - the recording (12-bit values in uint16, one page per frame);
* ``truth.csv`` - the columns of SPEC's ``trajectory.csv`` with true values, plus
  extra columns after them (:data:`EXTRA_COLUMNS`);
* ``scene.toml`` - the scene used, with the command line's overrides;
* ``calibration.tif`` and ``calibration.csv`` - frames of short force chains in the
  bed under known loads (``frame,force_N``, the frame's total load: the sum over
  the loaded grains of the load each carries);
* ``world.json`` - every world parameter and the derived constants (for tests and
  benchmarks; the pipeline never reads it).

Everything is written into a temporary folder next to ``DIR`` and moved into
place at the end, so a failed run leaves nothing behind. The same seed gives the
same files byte for byte.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import InputError
from ..outputs import usual_mode
from ..geometry import IntruderGeometry, rotation_matrix
from ..model import ModelParameters, predict, shape_factor_exact
from ..scene import Bed, Camera, Scene, dumps_scene
from .bed import Packing, make_packing
from .chains import ChainWorld
from .dynamics import Trajectory, WorldParameters, nose_aspect_ratio, simulate

#: Frame size of the paper's camera (Photron SA5 at 40 kHz: 256 x 584 px, Sec. III A);
#: the long side is vertical, along the impact.
DEFAULT_HEIGHT_PX = 584
DEFAULT_WIDTH_PX = 256
#: Intruder outlines averaged per frame for the motion blur.
BLUR_SAMPLES = 4
#: Exposure as a fraction of the frame interval (a high-speed camera's open shutter).
EXPOSURE_FRACTION = 1.0
#: The intruder's axis at impact is placed within +-this many pixels of the frame centre.
CENTRE_JITTER_PX = 0.5
#: Unloaded calibration frames at the start of ``calibration.tif``.
CALIBRATION_ZERO_FRAMES = 2
#: Loads per grain of the calibration frames [N]: the impact's chain forces
#: (0.05-5 N) and beyond, up to where G^2 saturates (~10-20 N).
CALIBRATION_FORCES_N = tuple(float(f) for f in np.round(np.geomspace(0.03, 30.0, 16), 4))
#: Smallest frame side [px].
MIN_FRAME_PX = 16

#: Columns of truth.csv: SPEC's trajectory.csv, in order ...
TRUTH_COLUMNS = ("frame", "t_s", "x_m", "z_m", "theta_rad", "vx_m_s", "vz_m_s", "az_m_s2",
                 "omega_rad_s", "F_left_N", "F_right_N", "F_tip_N", "F_z_N", "cluster_size")
#: ... then these (true values the pipeline does not report): horizontal and angular
#: acceleration, the force law's h(z) and f(z), active chains, tail-wall force,
#: the centre of mass in pixels, whether the intruder is at rest, and the part of
#: F_z_N whose chains cannot be seen (no visible grain at the contact, e.g. below the
#: frame's bottom).
EXTRA_COLUMNS = ("ax_m_s2", "alpha_rad_s2", "h_kg_m", "f_N", "n_chains", "F_tail_N",
                 "u_com_px", "r_com_px", "at_rest", "F_z_unseen_N")


@dataclass(frozen=True)
class SynthResult:
    """What one ``synth`` run produced.

    Attributes
    ----------
    out_dir : Path
    n_frames : int
    impact_frame : int
        First frame at or after impact.
    t_stop_s, z_stop_m : float
        Rest time and depth (NaN if the intruder did not stop within the duration).
    theta_end_rad : float
        Tilt at the last frame.
    """

    out_dir: Path
    n_frames: int
    impact_frame: int
    t_stop_s: float
    z_stop_m: float
    theta_end_rad: float


def scene_with_overrides(scene: Scene, *, fps: float | None = None,
                         m_per_px: float | None = None,
                         surface_row: float | None = None) -> Scene:
    """The scene with the command line's camera and bed overrides."""
    camera = Camera(fps=float(fps) if fps is not None else scene.camera.fps,
                    m_per_px=float(m_per_px) if m_per_px is not None else scene.camera.m_per_px)
    bed = Bed(surface_row=float(surface_row) if surface_row is not None
              else scene.bed.surface_row, grain_diameter_m=scene.bed.grain_diameter_m,
              gravity_m_s2=scene.bed.gravity_m_s2)
    return Scene(camera=camera, bed=bed, intruder=scene.intruder,
                 photoelastic=scene.photoelastic, source=scene.source)


def check_request(scene: Scene, v0_m_s: float, height_px: int, width_px: int,
                  duration_s: float | None) -> None:
    """Raise :class:`InputError` (one line) for a request that cannot be rendered."""
    if not (isinstance(v0_m_s, (int, float)) and math.isfinite(v0_m_s) and v0_m_s > 0):
        raise InputError(f"--v0: must be a finite speed > 0 m/s, got {v0_m_s!r}")
    for name, value in (("--height", height_px), ("--width", width_px)):
        if value < MIN_FRAME_PX:
            raise InputError(f"{name}: must be at least {MIN_FRAME_PX} px, got {value}")
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise InputError(f"--duration-s: must be > 0, got {duration_s!r}")
    src = scene.source
    sr = scene.bed.surface_row
    if not (0 <= sr < height_px - 1):
        raise InputError(f"{src}: bed.surface_row: {sr:g} is outside the frame "
                         f"(0 to {height_px - 1} rows)")
    w_px = scene.intruder.width_m / scene.camera.m_per_px
    if w_px > width_px - 2:
        raise InputError(f"{src}: intruder.width_m: {scene.intruder.width_m:g} m is "
                         f"{w_px:.0f} px, wider than the frame ({width_px} px)")


def _seeds(seed: int) -> dict:
    """Independent random streams of one run, all from the seed."""
    names = ("dynamics", "packing", "chains", "renderer", "noise", "placement",
             "calibration")
    children = np.random.SeedSequence(int(seed)).spawn(len(names))
    return dict(zip(names, children))


def _truth_rows(traj: Trajectory, fr: dict, loads: list, com_px: np.ndarray) -> dict:
    law = traj.law
    n = traj.n_frames
    z = fr["z_m"]
    moving = ~((np.isfinite(traj.t_stop_s)) & (fr["t_s"] >= traj.t_stop_s))
    cols = {
        "frame": np.arange(n),
        "t_s": fr["t_s"], "x_m": fr["x_m"], "z_m": z, "theta_rad": fr["theta_rad"],
        "vx_m_s": fr["vx_m_s"], "vz_m_s": fr["vz_m_s"], "az_m_s2": fr["az_m_s2"],
        "omega_rad_s": fr["omega_rad_s"],
        "F_left_N": np.array([ld.F_left_N for ld in loads]),
        "F_right_N": np.array([ld.F_right_N for ld in loads]),
        "F_tip_N": np.array([ld.F_tip_N for ld in loads]),
        "F_z_N": np.array([ld.F_z_N for ld in loads]),
        "cluster_size": np.array([ld.cluster_size for ld in loads]),
        "ax_m_s2": fr["ax_m_s2"], "alpha_rad_s2": fr["alpha_rad_s2"],
        "h_kg_m": np.array([law.h(v) for v in z]),
        "f_N": np.array([law.f(v) for v in z]),
        "n_chains": np.array([ld.n_chains for ld in loads]),
        "F_tail_N": np.array([ld.F_tail_N for ld in loads]),
        "u_com_px": com_px[:, 0], "r_com_px": com_px[:, 1],
        "at_rest": (~moving).astype(int),
        "F_z_unseen_N": np.array([ld.F_z_unseen_N for ld in loads]),
    }
    return cols


def write_csv(path: Path, columns: dict, order) -> None:
    """CSV with full float precision (repr), NaN as an empty field."""
    keys = list(order)
    arrays = [np.asarray(columns[k]) for k in keys]
    n = len(arrays[0])
    with open(path, "w", newline="") as fh:
        fh.write(",".join(keys) + "\n")
        for i in range(n):
            cells = []
            for a in arrays:
                v = a[i]
                if isinstance(v, (np.integer, int)) or a.dtype.kind in "iub":
                    cells.append(str(int(v)))
                elif not math.isfinite(float(v)):
                    cells.append("")
                else:
                    cells.append(repr(float(v)))
            fh.write(",".join(cells) + "\n")


def _progress(total: int, enabled: bool | None, desc: str):
    from tqdm import tqdm
    if enabled is None:
        enabled = sys.stderr.isatty()
    return tqdm(total=total, disable=not enabled, desc=desc, unit="frame", leave=False)


def synthesize(scene: Scene, v0_m_s: float, seed: int, out_dir, *,
               height_px: int = DEFAULT_HEIGHT_PX, width_px: int = DEFAULT_WIDTH_PX,
               duration_s: float | None = None, noise: bool = True,
               world: WorldParameters = WorldParameters(), optics=None,
               progress: bool | None = None) -> SynthResult:
    """Render one synthetic impact with its truth into ``out_dir``.

    Parameters
    ----------
    scene : Scene
        Intruder, camera (fps, scale) and bed (surface row, grain size); apply
        overrides with :func:`scene_with_overrides` first.
    v0_m_s : float
        Speed at impact [m/s].
    seed : int
        Seed of every random choice (same seed, same files).
    out_dir : str or Path
        Output folder (created; files in it with the same names are replaced).
    height_px, width_px : int
        Frame size [px].
    duration_s : float or None
        Time after impact to render [s]; default until rest plus
        ``world.rest_margin_s``.
    noise : bool
        Camera noise on (``False``: the noise-free image, for tests).
    world : WorldParameters
        Parameters of the synthetic world.
    optics : Optics or None
        Camera constants; default ``Optics.for_scale(m_per_px)``.
    progress : bool or None
        Progress bar; ``None``: on when stderr is a terminal.

    Returns
    -------
    SynthResult

    Raises
    ------
    InputError
        For a request that cannot be rendered or an output folder that cannot be
        written.
    """
    from .render import Optics, Renderer, write_tiff_stack

    check_request(scene, v0_m_s, height_px, width_px, duration_s)
    if int(seed) < 0:
        raise InputError(f"--seed: must be >= 0, got {seed}")
    try:
        world.validate()
    except ValueError as exc:
        raise InputError(f"world parameters: {exc}") from None
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: exists and is not a folder")
    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".tmp",
                                    dir=out_dir.parent))
    except OSError as exc:
        raise InputError(f"{out_dir}: cannot write ({exc.strerror or exc})") from None

    try:
        result = _render_into(tmp, scene, v0_m_s, seed, height_px, width_px, duration_s,
                              noise, world, optics, progress, Optics, Renderer,
                              write_tiff_stack)
        _move_into_place(tmp, out_dir)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise InputError(f"{out_dir}: cannot write ({exc.strerror or exc})") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dataclasses.replace(result, out_dir=out_dir)


def _move_into_place(tmp: Path, out_dir: Path) -> None:
    """Rename the finished folder to ``out_dir`` (or replace its files one by one).

    Temporary files are private (mode 0600/0700); the results get the usual
    permissions of new files under the user's umask.
    """
    for item in tmp.iterdir():
        usual_mode(item)
    usual_mode(tmp, folder=True)
    if not out_dir.exists():
        os.replace(tmp, out_dir)
        return
    for item in sorted(tmp.iterdir()):
        os.replace(item, out_dir / item.name)
    tmp.rmdir()


def _render_into(tmp: Path, scene: Scene, v0_m_s: float, seed: int, height_px: int,
                 width_px: int, duration_s, noise: bool, world: WorldParameters, optics,
                 progress, Optics, Renderer, write_tiff_stack) -> SynthResult:
    mpp = scene.camera.m_per_px
    fps = scene.camera.fps
    bed = scene.bed
    geom = IntruderGeometry(scene.intruder)
    seeds = _seeds(seed)

    traj = simulate(geom, float(v0_m_s), world, np.random.default_rng(seeds["dynamics"]),
                    fps=fps, gravity_m_s2=bed.gravity_m_s2,
                    grain_diameter_m=bed.grain_diameter_m, duration_s=duration_s)
    packing = make_packing(width_px, height_px, bed.surface_row, mpp,
                           np.random.default_rng(seeds["packing"]))
    if optics is None:
        optics = Optics.for_scale(mpp)
    if not noise:
        optics = dataclasses.replace(optics, noise=False)
    renderer_seed = int(seeds["renderer"].generate_state(1)[0])
    renderer = Renderer(height_px, width_px, packing, bed.surface_row, optics,
                        scene.intruder.appearance, renderer_seed)
    chains = ChainWorld(geom, traj.law, packing, world, mpp, bed.surface_row,
                        bed.grain_diameter_m, np.random.default_rng(seeds["chains"]))
    place = np.random.default_rng(seeds["placement"])
    com0_px = np.array([(width_px - 1) / 2.0 + place.uniform(-CENTRE_JITTER_PX,
                                                             CENTRE_JITTER_PX),
                        bed.surface_row - traj.lowest_at_impact_m / mpp])

    fr = traj.frames()
    n = traj.n_frames
    com_px = np.stack([com0_px[0] + fr["x_m"] / mpp, com0_px[1] + fr["z_m"] / mpp], axis=1)
    frame_dt = 1.0 / fps
    offsets = ((np.arange(BLUR_SAMPLES) + 0.5) / BLUR_SAMPLES - 0.5) * EXPOSURE_FRACTION \
        * frame_dt
    bx, bz, bth = traj.pose_at((fr["t_s"][:, None] + offsets[None, :]).ravel())
    bx, bz, bth = (a.reshape(n, BLUR_SAMPLES) for a in (bx, bz, bth))
    body_px = geom.outline_body / mpp
    noise_rng = np.random.default_rng(seeds["noise"])
    loads = []

    def frames():
        bar = _progress(n, progress, "synth")
        try:
            for k in range(n):
                outlines = [body_px @ rotation_matrix(bth[k, j]).T
                            + (com0_px + np.array([bx[k, j], bz[k, j]]) / mpp)
                            for j in range(BLUR_SAMPLES)]
                here = body_px @ rotation_matrix(fr["theta_rad"][k]).T + com_px[k]
                ld = chains.step(com_px[k], fr["theta_rad"][k], fr["z_m"][k],
                                 fr["vz_m_s"][k], here)
                loads.append(ld)
                yield renderer.render(outlines, ld.grain_idx, ld.force_N, ld.load_angle_rad,
                                      noise_rng)
                bar.update(1)
        finally:
            bar.close()

    write_tiff_stack(tmp / "frames.tif", frames(), n_frames=n,
                     description=f"photoimpact {__version__} synth seed={int(seed)}")
    truth = _truth_rows(traj, fr, loads, com_px)
    write_csv(tmp / "truth.csv", truth, TRUTH_COLUMNS + EXTRA_COLUMNS)
    (tmp / "scene.toml").write_text(
        "# Scene of a synthetic impact rendered by photoimpact synth\n" + dumps_scene(scene))

    cal_chains, cal_forces = write_calibration_frames(tmp, renderer, seeds["calibration"],
                                                      write_tiff_stack)

    impact_frame = int(np.searchsorted(fr["t_s"], 0.0, side="left"))
    info = _world_info(scene, geom, traj, world, seed, v0_m_s, height_px, width_px, packing,
                       com0_px, impact_frame, cal_chains, cal_forces, noise)
    (tmp / "world.json").write_text(json.dumps(info, indent=2, sort_keys=False) + "\n")
    return SynthResult(out_dir=tmp, n_frames=n, impact_frame=impact_frame,
                       t_stop_s=traj.t_stop_s, z_stop_m=traj.z_stop_m,
                       theta_end_rad=float(fr["theta_rad"][-1]))


def write_calibration_frames(folder: Path, renderer, seed_seq, write_tiff_stack):
    """Write ``calibration.tif`` and ``calibration.csv`` of a renderer's bed into ``folder``.

    :data:`CALIBRATION_ZERO_FRAMES` unloaded frames, then one frame per load of
    :data:`CALIBRATION_FORCES_N`, every grain of the renderer's calibration chains
    (:meth:`~photoimpact.synth.render.Renderer.calibration_chains`) carrying it;
    ``force_N`` is the frame's total, the load times the number of loaded grains.

    Returns
    -------
    chains : CalibrationChains
    forces_per_grain : list of float
    """
    cal_rng = np.random.default_rng(seed_seq)
    chains = renderer.calibration_chains()
    cal_forces = [0.0] * CALIBRATION_ZERO_FRAMES + list(CALIBRATION_FORCES_N)
    write_tiff_stack(folder / "calibration.tif",
                     (renderer.render_calibration(f, cal_rng, chains) for f in cal_forces),
                     n_frames=len(cal_forces), description="photoimpact calibration")
    write_csv(folder / "calibration.csv",
              {"frame": np.arange(len(cal_forces)),
               "force_N": np.array(cal_forces) * len(chains)}, ("frame", "force_N"))
    return chains, cal_forces


def _finite(value):
    value = float(value)
    return value if math.isfinite(value) else None


def _world_info(scene, geom, traj, world, seed, v0, height_px, width_px, packing: Packing,
                com0_px, impact_frame, cal_chains, cal_forces, noise) -> dict:
    law = traj.law
    pred = predict(geom, ModelParameters(b0_kg_m2=world.b0_kg_m2, tip=world.tip_law))
    radii = packing.radii_px
    split = 0.5 * (radii.min() + radii.max()) if len(radii) else 0.0
    return {
        "version": __version__,
        "seed": int(seed),
        "v0_m_s": float(v0),
        "noise": bool(noise),
        "frame": {"height_px": int(height_px), "width_px": int(width_px),
                  "fps": scene.camera.fps, "m_per_px": scene.camera.m_per_px,
                  "n_frames": traj.n_frames, "impact_frame": impact_frame,
                  "blur_samples": BLUR_SAMPLES, "exposure_fraction": EXPOSURE_FRACTION},
        "parameters": world.to_dict(),
        "derived": {
            "h0_kg_m": law.h0,
            "h_tip_kg_m": law.h_tip,
            "h_sides_kg_m": law.h0 - law.h_tip,
            "I_m": shape_factor_exact(geom),
            "nose_aspect_ratio": nose_aspect_ratio(geom),
            "transient_amplitude_h0": law.transient_amplitude,
            "transient_length_m": law.transient_length_m,
            "f_ramp_m": law.f_ramp_m,
            "mass_kg": geom.mass_kg,
            "I_mom_kg_m2": geom.moment_of_inertia_kg_m2,
            "gamma_per_m2": pred["gamma_per_m2"],
            "lambda_plus_model_per_m": pred["lambda_plus_per_m"],
            "lambda_minus_model_per_m": pred["lambda_minus_per_m"],
        },
        "trajectory": {
            "t_stop_s": _finite(traj.t_stop_s), "z_stop_m": _finite(traj.z_stop_m),
            "theta_impact_rad": traj.theta_impact_rad,
            "com_impact_px": [float(com0_px[0]), float(com0_px[1])],
            "lowest_below_com_at_impact_m": traj.lowest_at_impact_m,
        },
        "packing": {"n_grains": int(len(radii)),
                    "n_large": int((radii >= split).sum()) if len(radii) else 0,
                    "mean_contacts": float(packing.coordination.mean()) if len(radii) else 0.0},
        "calibration": {"grains": [int(i) for i in cal_chains.grain_idx],
                        "chain": [int(i) for i in cal_chains.chain],
                        "load_angle_rad": [float(a) for a in cal_chains.load_angle_rad],
                        "force_per_grain_N": [float(f) for f in cal_forces]},
    }
