"""Photoelastic forces, calibration and low-pass kinematics on realistic synthetic stacks.

For each synthetic impact (noise and uneven light on; made with ``photoimpact synth``
unless ``--stack DIR`` gives existing ones: six intruders, s = 0, 0.5, 1, 2, 3 and a
circle, at the default study's camera, 0.75 mm/px, and at the paper's, 0.5 mm/px, both
at 20 kHz) this prints:

* the calibration fitted from the stack's ``calibration.tif``: the curve's shape
  (G^2 ~ F^p at low load, slope ratio, saturation), the linear factor's errors;
* F_z from G^2 against the truth, both low-passed (250 Hz), for v > 2.5 m/s: the
  slope through the origin and the correlation, with the calibration curve applied
  per grain-sized patch (``peaks``: patches on the G^2 peaks; ``tiles``: fixed tiles
  one grain long) and with a single ``newton_per_g2``; the mean of each section;
* each section's low-passed force (left, right, tip, F_z) against v^2 for v > 2.5 m/s,
  slope through the origin, measured over true (the photoelastic drag's input; the
  truth's F_z less the part whose chains cannot be seen, ``F_z_unseen_N``);
* the mean cluster size against the truth's mean chain length;
* the low-pass kinematics on the true trajectory plus 0.05 and 0.1 px of pose noise
  (v0, vz and az errors, the issue's targets);
* time per frame of the force stage (regions + window flattening + G^2 + forces) and
  of the cluster stage, on impact frames.

The regions are placed from the *true* pose, so the force numbers measure the force
stage alone (the tracked pose adds its own error; see the process benchmark).

Usage::

    python benchmarks/bench_g2.py                      # synthesize 12 stacks into a temp dir
    python benchmarks/bench_g2.py --stack DIR [DIR ...]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import tifffile
from scipy import signal

from photoimpact.calibration import fit_calibration
from photoimpact.geometry import IntruderGeometry
from photoimpact.kinematics import differentiate
from photoimpact.scene import Photoelastic, load_scene
from photoimpact.stages.clusters import frame_cluster_sizes, mean_cluster_size
from photoimpact.stages.flatten import estimate_background
from photoimpact.stages.g2 import (MEDIAN_VARIANCE_FACTOR, G2ToForce, fit_noise_model,
                                   frame_forces, g2_floor_map)

#: The stacks made when none is given: scene, impact speed, seed ...
DEFAULT_RUNS = (("triangle_s0", 4.5, 4), ("triangle_s0.5", 4.5, 5), ("triangle_s1", 4.5, 2),
                ("triangle_s2", 4.5, 6), ("triangle_s3", 4.5, 3), ("circle", 4.5, 7))
#: ... at these cameras: m_per_px, frame height and width [px], surface row, fps (the
#: default study's and the paper's scale; 20 kHz keeps the run short).
CAMERAS = ((7.5e-4, 420, 176, 100.0, 20000.0), (5.0e-4, 630, 264, 150.0, 20000.0))
#: Low-pass of F_z before the comparison [Hz] (the paper low-passes the "strongly
#: fluctuating" photoelastic force, Fig. photodrag).
FZ_LOWPASS_HZ = 250.0
#: Only frames faster than this enter the F_z slope (the paper's v > 2.5 m/s).
FAST_M_S = 2.5
#: Frames after impact in a made stack [s].
DURATION_S = 0.06


def _slope(fps, measured, true, fast):
    sos = signal.butter(4, FZ_LOWPASS_HZ, fs=fps, output="sos")
    lm = signal.sosfiltfilt(sos, np.nan_to_num(measured))
    lt = signal.sosfiltfilt(sos, true)
    return (float((lm[fast] * lt[fast]).sum() / (lt[fast] ** 2).sum()),
            float(np.corrcoef(lm[fast], lt[fast])[0, 1]))


def _v2_slope_ratio(fps, measured, true, v2, fast):
    """Slope of the low-passed measured force against v^2 over the truth's (v > 2.5 m/s)."""
    sos = signal.butter(4, FZ_LOWPASS_HZ, fs=fps, output="sos")
    lm = signal.sosfiltfilt(sos, np.nan_to_num(measured))
    lt = signal.sosfiltfilt(sos, true)
    x = v2[fast]
    return float((x * lm[fast]).sum() / (x * lt[fast]).sum())


def kinematics_errors(truth, fps, m_per_px):
    """Issue-4 kinematics targets on the true z plus pose noise (0.05 and 0.1 px), with
    the low-pass `process` uses (per-sample cutoff)."""
    t = truth.t_s.to_numpy()
    z = truth.z_m.to_numpy()
    v = truth.vz_m_s.to_numpy()
    a = truth.az_m_s2.to_numpy()
    impact = float(np.interp(0.0, t, np.arange(len(t))))
    rest = truth.at_rest.to_numpy() > 0
    stop = float(np.argmax(rest)) if rest.any() else None
    breaks = [impact] + ([stop] if stop is not None else [])
    t_stop = t[int(stop)] if stop is not None else t[-1]
    moving = (t >= 0) & (t < t_stop)
    inner = (t > 0.002) & (t < t_stop - 0.002)
    v0 = float(np.interp(0.0, t, v))
    a_peak = float(np.abs(a[moving]).max())
    out = []
    rng = np.random.default_rng(0)
    for noise_px in (0.05, 0.1):
        zn = z + rng.normal(0, noise_px * m_per_px, len(z))
        _, vz, az, info = differentiate(t, zn, fps, breaks=breaks, local_cutoff=True,
                                        return_info=True)
        k0 = int(math.floor(impact))
        v0m = vz[k0] + (impact - k0) * (vz[k0 + 1] - vz[k0])
        out.append(dict(noise_px=noise_px, cutoff_hz=info["cutoff_hz"],
                        v0_rel_err=abs(v0m - v0) / v0,
                        vz_rms_rel=float(np.sqrt(np.mean((vz[moving] - v[moving]) ** 2)) / v0),
                        az_rms_rel=float(np.sqrt(np.mean((az[inner] - a[inner]) ** 2)) / a_peak)))
    return out


def bench_stack(d: Path) -> dict:
    scene = load_scene(d / "scene.toml")
    geom = IntruderGeometry(scene.intruder)
    fps, mpp, grain = scene.camera.fps, scene.camera.m_per_px, scene.bed.grain_diameter_m
    truth = pd.read_csv(d / "truth.csv")
    cal = tifffile.imread(d / "calibration.tif")
    loads = pd.read_csv(d / "calibration.csv").force_N.to_numpy()
    t0 = time.perf_counter()
    photo, rep = fit_calibration(cal, loads, grain_diameter_m=grain, m_per_px=mpp,
                                 surface_row=scene.bed.surface_row)
    t_cal = time.perf_counter() - t0
    frames = tifffile.memmap(d / "frames.tif")
    impact = int(np.argmax(truth.t_s.to_numpy() >= 0))
    rest = truth.at_rest.to_numpy() > 0
    stop = int(np.argmax(rest)) if rest.any() else len(truth)
    pre = np.asarray(frames[:impact - 1])
    bg = estimate_background(pre, surface_row=scene.bed.surface_row, grain_px=grain / mpp)
    floor = g2_floor_map(bg.static, bg.illumination, fit_noise_model(pre),
                         static_variance_factor=MEDIAN_VARIANCE_FACTOR / len(pre))
    sel = slice(impact, stop)
    chunk = np.asarray(frames[sel])
    u, r, th = (truth[c].to_numpy()[sel] for c in ("u_com_px", "r_com_px", "theta_rad"))
    kw = dict(geom=geom, m_per_px=mpp, grain_diameter_m=grain, background=bg,
              surface_row=scene.bed.surface_row)
    res = {}
    variants = (("curve, peaks", G2ToForce(photo), "peaks"),
                ("curve, tiles", G2ToForce(photo), "tiles"),
                ("linear", G2ToForce(Photoelastic(newton_per_g2=photo.newton_per_g2)), "region"))
    frame_forces(chunk[:3], u[:3], r[:3], th[:3], calibration=variants[0][1],
                 g2_floor=floor, **kw)                      # compile
    for name, conv, method in variants:
        t0 = time.perf_counter()
        ff = frame_forces(chunk, u, r, th, calibration=conv, g2_floor=floor, method=method, **kw)
        dt = (time.perf_counter() - t0) / len(u)
        res[name] = (ff, dt)
    frame_cluster_sizes(chunk[:3], u[:3], r[:3], th[:3],
                        bright_threshold=scene.photoelastic.bright_threshold, **kw)
    t0 = time.perf_counter()
    sizes = frame_cluster_sizes(chunk, u, r, th,
                                bright_threshold=scene.photoelastic.bright_threshold, **kw)
    t_cl = (time.perf_counter() - t0) / len(u)
    tr = truth.iloc[sel]
    fast = tr.vz_m_s.to_numpy() > FAST_M_S
    out = dict(name=d.name, label=scene.intruder.label(), m_per_px=mpp, frames=len(u),
               fast=int(fast.sum()),
               rep=rep, t_cal=t_cal, forces={}, t_cluster_ms=1e3 * t_cl,
               cluster=(mean_cluster_size(sizes), float(np.nanmean(tr.cluster_size))),
               kin=kinematics_errors(truth, fps, mpp))
    v2 = tr.vz_m_s.to_numpy() ** 2
    true_fz = tr.F_z_N.to_numpy() - tr.F_z_unseen_N.to_numpy()
    for name, (ff, dt) in res.items():
        slope, corr = _slope(fps, ff.F_z_N, true_fz, fast)
        ratios = {}
        for s in ("left", "right", "tip", "z"):
            if s == "tip" and not geom.has_tip:
                continue
            true = true_fz if s == "z" else tr[f"F_{s}_N"].to_numpy()
            ratios[s] = _v2_slope_ratio(fps, getattr(ff, f"F_{s}_N"), true, v2, fast)
        sections = {s: (float(np.nanmean(getattr(ff, f"F_{s}_N")[fast])),
                        float(tr[f"F_{s}_N"].to_numpy()[fast].mean()))
                    for s in ("left", "right", "tip") if geom.has_tip or s != "tip"}
        out["forces"][name] = dict(slope=slope, corr=corr, ms=1e3 * dt, sections=sections,
                                   ratios=ratios,
                                   oor=float(ff.out_of_range[fast].mean()))
    return out


def report(r: dict) -> None:
    rep = r["rep"]
    print(f"\n== {r['name']}: {r['label']}, {r['frames']} impact frames "
          f"({r['fast']} with v > {FAST_M_S} m/s)")
    sat = f"{rep.saturation_force_N:.2g} N" if rep.saturation_force_N else "not reached"
    print(f"calibration ({r['t_cal']:.2f} s): {rep.n_grains} grains, curve "
          f"{rep.curve_force_N[0]:.3g}-{rep.curve_force_N[-1]:.3g} N, G2 ~ F^"
          f"{rep.power_law_exponent:.2f} at low load, dG2/dF high/low {rep.slope_ratio:.3g}, "
          f"saturation {sat}; linear fit R^2 {rep.linear_r2:.3f}, rms error "
          f"{100 * rep.linear_rms_rel:.0f} %")
    print(f"{'F_z (low-passed, v > 2.5)':28s} {'slope':>7s} {'corr':>6s} {'ms/frame':>9s} "
          f"{'>range':>7s}   sections: measured / true mean [N]")
    for name, f in r["forces"].items():
        sec = "  ".join(f"{s} {m:.2f}/{t:.2f}" for s, (m, t) in f["sections"].items())
        print(f"  {name:26s} {f['slope']:7.3f} {f['corr']:6.3f} {f['ms']:9.3f} "
              f"{100 * f['oor']:6.1f}%   {sec}")
    m, t = r["cluster"]
    print(f"cluster size: mean {m:.2f} vs truth's mean chain length {t:.2f} "
          f"({100 * (m / t - 1):+.0f} %), {r['t_cluster_ms']:.3f} ms/frame")
    for k in r["kin"]:
        print(f"kinematics, {k['noise_px']} px noise: cutoff {k['cutoff_hz']:.0f} Hz, v0 "
              f"{100 * k['v0_rel_err']:.3f} %, vz rms {100 * k['vz_rms_rel']:.3f} % of v0, az rms "
              f"{100 * k['az_rms_rel']:.2f} % of peak (truth's az includes the collisions' "
              f"fluctuations)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stack", nargs="*", type=Path, help="existing synth output folders")
    args = ap.parse_args(argv)
    stacks = list(args.stack or [])
    tmp = None
    if not stacks:
        from photoimpact.synth.driver import scene_with_overrides, synthesize

        tmp = tempfile.TemporaryDirectory(prefix="bench_g2.")
        root = Path(__file__).resolve().parents[1]
        for mpp, height, width, surface, fps in CAMERAS:
            for scene_name, v0, seed in DEFAULT_RUNS:
                out = Path(tmp.name) / f"{scene_name}_v{v0}_{1e3 * mpp:.2f}mm"
                print(f"synthesizing {out.name} ...", flush=True)
                scene = scene_with_overrides(load_scene(root / "pipelines" / f"{scene_name}.toml"),
                                             fps=fps, m_per_px=mpp, surface_row=surface)
                synthesize(scene, v0, seed, out, duration_s=DURATION_S, height_px=height,
                           width_px=width, progress=False)
                stacks.append(out)
    results = [bench_stack(d) for d in stacks]
    for r in results:
        report(r)
    slopes = {name: [r["forces"][name]["slope"] for r in results]
              for name in results[0]["forces"]}
    print("\nF_z slope over the stacks (target 1 +- 0.05):")
    for name, s in slopes.items():
        print(f"  {name:14s} " + "  ".join(f"{v:.3f}" for v in s)
              + f"   mean {np.mean(s):.3f}")
    print("\nsection force against v^2 (v > 2.5 m/s, low-passed), measured / true, default "
          "calibration (curve, peaks):")
    print(f"  {'stack':34s} {'mm/px':>5s} {'left':>6s} {'right':>6s} {'tip':>6s} {'F_z':>6s}")
    for r in results:
        q = r["forces"]["curve, peaks"]["ratios"]
        cells = " ".join(f"{q[s]:6.3f}" if s in q else f"{'-':>6s}"
                         for s in ("left", "right", "tip", "z"))
        print(f"  {r['label'][:34]:34s} {1e3 * r['m_per_px']:5.2f} {cells}")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
