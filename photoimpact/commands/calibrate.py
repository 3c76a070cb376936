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


def run(args: argparse.Namespace) -> int:
    """Fit the calibration, write ``CAL.toml`` and print a short summary."""
    from ..calibration import calibrate_files

    calibrate_files(args.frames, args.forces, args.scene, args.out)
    return 0
