"""``photoimpact model``: the collisional model's predictions for one or more intruders.

Examples
--------
::

    photoimpact model --scene pipelines/triangle_s1.toml
    photoimpact model --scene pipelines/triangle_s1.toml --scene pipelines/circle.toml --csv
    photoimpact model --scene pipelines/triangle_s2.toml --b0 7.2 --tip-a 0.18
"""

from __future__ import annotations

import argparse
import csv
import math
import sys

from ..errors import InputError
from ..geometry import GeometryError, IntruderGeometry
from ..model import (MODEL_COLUMNS, PAPER_B0_KG_M2, PAPER_TIP_A_KG_M, PAPER_TIP_B,
                     ModelParameters, TipLaw, predict)
from ..scene import load_scene

#: Significant digits of the numbers in ``--csv`` output.
CSV_DIGITS = 12

#: Columns of the human summary: (model.csv key, heading, unit, scale to the shown unit, format).
SUMMARY_COLUMNS = (
    ("I_m", "I", "mm", 1e3, ".2f"),
    ("h0_model_kg_m", "h0", "kg/m", 1.0, ".4f"),
    ("J1_m2", "J1", "cm^2", 1e4, ".3f"),
    ("I_mom_kg_m2", "I_mom", "g m^2", 1e3, ".4f"),
    ("gamma_per_m2", "Gamma", "1/m^2", 1.0, ".2f"),
    ("gamma_no_tip_per_m2", "Gamma(no tip)", "1/m^2", 1.0, ".2f"),
    ("lambda_plus_per_m", "lambda+", "1/m", 1.0, ".3f"),
    ("lambda_minus_per_m", "lambda-", "1/m", 1.0, ".3f"),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``photoimpact model``."""
    parser.add_argument("--scene", action="append", required=True, metavar="SCENE.toml",
                        help="scene file of an intruder (repeat for several)")
    parser.add_argument("--b0", type=float, default=PAPER_B0_KG_M2, metavar="KG_M2",
                        help=f"collisional constant B0 [kg/m^2] (default {PAPER_B0_KG_M2}, "
                             "Clark et al. Fig. 8b)")
    parser.add_argument("--tip-a", type=float, default=PAPER_TIP_A_KG_M, metavar="KG_M",
                        help="tip law h_tip = a (1 - exp(-b s)): amplitude a [kg/m] "
                             f"(default {PAPER_TIP_A_KG_M})")
    parser.add_argument("--tip-b", type=float, default=PAPER_TIP_B, metavar="B",
                        help=f"tip law rate b (default {PAPER_TIP_B})")
    parser.add_argument("--no-tip", action="store_true",
                        help="leave the tip force out (the paper's 'without tip')")
    parser.add_argument("--csv", action="store_true",
                        help="print model.csv: a header and one row per scene")


def _parameters(args: argparse.Namespace) -> ModelParameters:
    """Model parameters from the options, checked (InputError on a bad value)."""
    if not (math.isfinite(args.b0) and args.b0 > 0):
        raise InputError(f"--b0: must be a finite number > 0, got {args.b0:g}")
    for name, value in (("--tip-a", args.tip_a), ("--tip-b", args.tip_b)):
        if not (math.isfinite(value) and value >= 0):
            raise InputError(f"{name}: must be a finite number >= 0, got {value:g}")
    tip = None if args.no_tip else TipLaw(a_kg_m=args.tip_a, b=args.tip_b)
    return ModelParameters(b0_kg_m2=args.b0, tip=tip)


def _csv_value(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.{CSV_DIGITS}g}"
    return str(value)


def format_csv(rows: list[dict]) -> str:
    """``model.csv`` text: the header line and one line per row of :func:`predict`."""
    out = [",".join(MODEL_COLUMNS)]
    for row in rows:
        out.append(",".join(_csv_value(row[c]) for c in MODEL_COLUMNS))
    return "\n".join(out) + "\n"


def format_summary(names: list[str], rows: list[dict], params: ModelParameters) -> str:
    """Aligned human table of the main predictions, with units."""
    tip = ("no tip force" if params.tip is None else
           f"h_tip = {params.tip.a_kg_m:g} (1 - exp(-{params.tip.b:g} s)) kg/m")
    head = [["intruder", ""]] + [[h, f"[{u}]"] for _, h, u, _, _ in SUMMARY_COLUMNS] \
        + [["stable", ""]]
    body = []
    for name, row in zip(names, rows):
        cells = [name] + [format(row[k] * scale, fmt) for k, _, _, scale, fmt in SUMMARY_COLUMNS]
        cells.append("yes" if row["stable"] else "no")
        body.append(cells)
    widths = [max(len(h[0]), len(h[1]), *(len(b[i]) for b in body))
              for i, h in enumerate(head)]

    def line(cells):
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                         for i, (c, w) in enumerate(zip(cells, widths))).rstrip()

    lines = [f"collisional model: B0 = {params.b0_kg_m2:g} kg/m^2, {tip}",
             line([h[0] for h in head]), line([h[1] for h in head])]
    lines += [line(b) for b in body]
    lines.append("Gamma > 0: unstable to small tilts, theta grows like exp(lambda+ z) "
                 "with depth z.")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    """Load every scene, predict, print the summary or ``model.csv``."""
    params = _parameters(args)
    names, rows = [], []
    for path in args.scene:
        scene = load_scene(path)
        try:
            geom = IntruderGeometry(scene.intruder)
        except GeometryError as exc:  # load_scene checks this; keep the one-line contract
            raise InputError(f"{path}: intruder: {exc}") from None
        names.append(scene.intruder.label())
        try:
            rows.append(predict(geom, params))
        except ValueError as exc:     # e.g. --b0 1e308: h0 and Gamma overflow
            raise InputError(f"{path}: no finite prediction with --b0 {params.b0_kg_m2:g} "
                             f"({exc})") from None
    if args.csv:
        sys.stdout.write(format_csv(rows))
    else:
        sys.stdout.write(format_summary(names, rows, params))
    return 0
