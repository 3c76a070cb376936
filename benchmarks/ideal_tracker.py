"""What an ideal tracker at the measured pose noise gives f(z), for one group of a study.

For each run of the group in a study's output folder (``study ... --out DIR``, whose
``stacks/<run>/truth.csv`` hold the synthetic world's truth), the true depth plus white
noise at the pose noise the run measured (the RMS of the tracked depth about the truth,
its median removed, before the impact and from it to rest separately) goes through the same
differentiation as ``process`` (:func:`photoimpact.kinematics.differentiate`, local cutoff,
knots at impact and rest, the free fall known) and the group is fitted with
``photoimpact fit``. Printed per noise draw: the first bins' f(z) error against the
world's static force at the bin's depth, the first bin's standard error, and the bins
with at least 4 trajectories and f > 0.5 N within 10 % (the study report's check).

``--noise-scale`` multiplies the measured noise (0: the truth itself). Last run, on the
paper-scale study's flat nose (``--group triangle_s0_``; ten runs, 7–15 mpx of pose
noise after the impact, 3–4 before), the first bin (0–5 mm) over six draws:
+12.0 ± 9.0 % at the measured noise (two draws of six within 10 %), +6.7 ± 5.5 % at half
of it (four of six), against +19 % (this script's truth interpolation; the report's
+25 %) from the video.

Usage::

    /tmp/venv/bin/python benchmarks/ideal_tracker.py STUDY_DIR --group triangle_s0_ \\
        [--draws 6] [--noise-scale 1.0] [--work /tmp/photoimpact_ideal]
"""

from __future__ import annotations

import argparse
import json
import contextlib
import io
import shutil
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from photoimpact.cli import main as photoimpact_main
from photoimpact.kinematics import differentiate
from photoimpact.process import DEPTH_OUTLIER_PX
from photoimpact.scene import STANDARD_GRAVITY_M_S2
from photoimpact.study import F_CHECK_MIN_N, F_CHECK_MIN_TRAJECTORIES, F_CHECK_REL

#: Seed of the first noise draw (draw k uses SEED + k).
SEED = 100


def noisy_run(run_dir: Path, truth: pd.DataFrame, out_dir: Path, rng, noise_scale: float):
    """Write ``run_dir``'s run with its depth replaced by the truth plus white noise."""
    run = json.loads((run_dir / "run.json").read_text())
    tr = pd.read_csv(run_dir / "trajectory.csv")
    cam = run["scene"]["camera"]
    fps, m_per_px = cam["fps"], cam["m_per_px"]
    gravity = run["scene"]["bed"].get("gravity_m_s2", STANDARD_GRAVITY_M_S2)
    impact = run["impact_frame"]
    breaks = [impact] + ([impact + run["t_stop_s"] * fps] if np.isfinite(run["t_stop_s"]) else [])
    z_true = truth.z_m.to_numpy()
    z_true = z_true - np.interp(impact, np.arange(len(z_true)), z_true)
    err = tr.z_m.to_numpy() - z_true
    t_s = truth.t_s.to_numpy()
    after = t_s > 0
    moving = after & (t_s < run["t_stop_s"]) if np.isfinite(run["t_stop_s"]) else after
    sigma = {side: np.std(err[m] - np.median(err[m])) * noise_scale
             for side, m in (("after", moving), ("before", ~after))}
    z = z_true + rng.standard_normal(len(z_true)) * np.where(after, sigma["after"],
                                                               sigma["before"])
    _, vz, az = differentiate(tr.t_s.to_numpy(), z, fps, None, breaks=breaks,
                              local_cutoff=True, outlier_bound=DEPTH_OUTLIER_PX * m_per_px,
                              first_break_accel=gravity)
    d = out_dir / run_dir.name
    d.mkdir(parents=True)
    (d / "run.json").write_text((run_dir / "run.json").read_text())
    tr = tr.assign(z_m=z, vz_m_s=vz, az_m_s2=az)
    tr.to_csv(d / "trajectory.csv", index=False)
    return {k: v / m_per_px * 1e3 for k, v in sigma.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", type=Path, help="a study's output folder (runs/, stacks/)")
    ap.add_argument("--group", required=True, help="run-name prefix, e.g. triangle_s0_")
    ap.add_argument("--draws", type=int, default=6)
    ap.add_argument("--noise-scale", type=float, default=1.0)
    ap.add_argument("--work", type=Path, default=Path("/tmp/photoimpact_ideal"))
    args = ap.parse_args()
    runs = sorted(p for p in (args.study / "runs").glob(f"{args.group}*") if p.is_dir())
    if not runs:
        print(f"{args.study}: no run named {args.group}*", file=sys.stderr)
        return 2
    truths = {r.name: pd.read_csv(args.study / "stacks" / r.name / "truth.csv") for r in runs}
    ref = truths[runs[-1].name]
    ref = ref[ref.t_s >= 0]
    first = []
    for k in range(args.draws):
        rng = np.random.default_rng(SEED + k)
        work = args.work / f"draw{k}"
        shutil.rmtree(args.work / f"draw{k}", ignore_errors=True)
        shutil.rmtree(args.work / f"fit{k}", ignore_errors=True)
        for r in runs:
            sig = noisy_run(r, truths[r.name], work, rng, args.noise_scale)
            if k == 0:
                print(f"  {r.name}: pose noise {sig['after']:.1f} mpx after the impact, "
                      f"{sig['before']:.1f} before (x {args.noise_scale})")
        with contextlib.redirect_stdout(io.StringIO()):
            status = photoimpact_main(["fit", *map(str, sorted(work.iterdir())),
                                       "--out", str(args.work / f"fit{k}")])
        if status:
            return status
        law = pd.read_csv(args.work / f"fit{k}" / "forcelaw.csv")
        f_true = np.interp(law.z_m, ref.z_m - ref.z_m.iloc[0], ref.f_N)
        err = (law.f_N - f_true) / f_true * 100.0
        checked = (law.n >= F_CHECK_MIN_TRAJECTORIES) & (f_true > F_CHECK_MIN_N)
        within = int((abs(err[checked]) <= 100.0 * F_CHECK_REL).sum())
        print(f"draw {k}: first bins' f error {np.round(err[:4].to_numpy(), 1)} %, first "
              f"bin's sigma {law.f_err_N[0] / f_true[0] * 100:.1f} %; within 10 %: "
              f"{within} of {int(checked.sum())}")
        first.append(err.iloc[0])
    print(f"first bin over {args.draws} draws: {np.mean(first):+.1f} +- {np.std(first):.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
