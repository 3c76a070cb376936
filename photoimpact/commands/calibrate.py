"""``photoimpact calibrate``: fit the G^2 -> force calibration from frames of loaded grains.

Example::

    photoimpact calibrate run1/calibration.tif --forces run1/calibration.csv \\
        --scene run1/scene.toml --out run1/cal.toml

``CAL.csv`` has the columns ``frame,force_N`` (one row per frame of the stack;
``force_N`` is the sum of the loads of the frame's loaded grains, 0 for the unloaded
frames). ``CAL.toml`` gets a ``[photoelastic]`` table (``newton_per_g2``, the
non-linear curve ``curve_g2``/``curve_force_N``, its range ``g2_range`` and the
patch size ``patch_px``) that ``process --calibration`` reads
(:func:`photoimpact.scene.load_calibration`). Method: :mod:`photoimpact.calibration`.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..scene import dumps_tables, load_calibration, load_scene


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``photoimpact calibrate``."""
    parser.add_argument("frames", metavar="CAL_FRAMES",
                        help="calibration frames (multi-page TIFF, folder of frames, Photron)")
    parser.add_argument("--forces", required=True, metavar="CAL.csv",
                        help="CSV with columns frame,force_N (total load of each frame [N])")
    parser.add_argument("--scene", required=True, metavar="SCENE.toml",
                        help="scene file (camera scale, grain diameter, bed surface)")
    parser.add_argument("--out", required=True, metavar="CAL.toml",
                        help="calibration file to write ([photoelastic] table)")


def read_forces_csv(path: str | Path, n_frames: int) -> np.ndarray:
    """Loads per frame from ``frame,force_N`` rows, checked against the stack.

    Parameters
    ----------
    path : str or Path
    n_frames : int
        Frames in the calibration stack.

    Returns
    -------
    ndarray (n_frames,)
        ``force_N`` of frame 0, 1, ...

    Raises
    ------
    InputError
        Missing or unreadable file, missing columns, values that are not numbers,
        frames missing, repeated or beyond the stack.
    """
    path = Path(path)
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
            fields = rows[0].keys() if rows else []
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, expected a CSV file") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path}: cannot read ({exc})") from None
    if not rows:
        raise InputError(f"{path}: no rows (expected a header frame,force_N and one row "
                         "per frame)")
    for col in ("frame", "force_N"):
        if col not in fields:
            raise InputError(f"{path}: missing column {col!r} (header must be frame,force_N)")
    forces = np.full(n_frames, np.nan)
    for line, row in enumerate(rows, start=2):
        try:
            frame_f = float(row["frame"])
            force = float(row["force_N"])
        except (TypeError, ValueError):
            raise InputError(f"{path}: line {line}: frame and force_N must be numbers, got "
                             f"{row['frame']!r}, {row['force_N']!r}") from None
        if not frame_f.is_integer():
            raise InputError(f"{path}: line {line}: frame {row['frame']!r} is not an integer")
        frame = int(frame_f)
        if not 0 <= frame < n_frames:
            raise InputError(f"{path}: line {line}: frame {frame} is not in the stack "
                             f"(frames 0 to {n_frames - 1})")
        if not math.isfinite(force) or force < 0:
            raise InputError(f"{path}: line {line}: force_N must be finite and >= 0, got "
                             f"{row['force_N']!r}")
        if not np.isnan(forces[frame]):
            raise InputError(f"{path}: line {line}: frame {frame} appears twice")
        forces[frame] = force
    missing = np.flatnonzero(np.isnan(forces))
    if len(missing):
        raise InputError(f"{path}: {len(rows)} rows for {n_frames} frames; no load for frame "
                         f"{int(missing[0])}" + (f" and {len(missing) - 1} more"
                                                 if len(missing) > 1 else ""))
    return forces


def _read_frames(path: str) -> np.ndarray:
    """The whole calibration stack (a few dozen frames) as one array."""
    from ..frames import open_frames

    with open_frames(path) as stack:
        return np.asarray(stack[0:len(stack)])


def write_calibration(out: Path, photo, report, scene) -> None:
    """Write ``CAL.toml`` atomically and check that it reads back.

    Raises
    ------
    InputError
        When the folder cannot be written.
    """
    table = {
        "newton_per_g2": photo.newton_per_g2,
        "bright_threshold": photo.bright_threshold,
        "curve_g2": list(photo.curve_g2),
        "curve_force_N": list(photo.curve_force_N),
        "g2_range": list(photo.g2_range),
        "patch_px": photo.patch_px,
    }
    header = ["# G2 -> force calibration written by `photoimpact calibrate`",
              "# (summed G2 of one grain-sized patch of flattened frames against its load)"]
    header += ["# " + line.strip() for line in report.summary().splitlines()]
    text = "\n".join(header) + "\n\n" + dumps_tables({"photoelastic": table})
    out = Path(out)
    folder = out.parent if str(out.parent) else Path(".")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise InputError(f"{out}: cannot write ({exc.strerror or exc})") from None
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        load_calibration(tmp, scene)           # reads back as process will
        os.replace(tmp, out)
    except OSError as exc:
        raise InputError(f"{out}: cannot write ({exc.strerror or exc})") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def run(args: argparse.Namespace) -> int:
    """Fit the calibration, write ``CAL.toml`` and print a short summary."""
    from ..calibration import fit_calibration

    scene = load_scene(args.scene)
    frames = _read_frames(args.frames)
    if frames.ndim != 3:
        raise InputError(f"{args.frames}: expected a stack of grayscale frames")
    forces = read_forces_csv(args.forces, frames.shape[0])
    photo, report = fit_calibration(
        frames, forces, grain_diameter_m=scene.bed.grain_diameter_m,
        m_per_px=scene.camera.m_per_px, surface_row=scene.bed.surface_row,
        bright_threshold=scene.photoelastic.bright_threshold, source=str(args.frames))
    write_calibration(Path(args.out), photo, report, scene)
    print(report.summary())
    print(f"-> {args.out}")
    return 0
