"""Regenerate ``sample_data/``: one small ready stack with its scene, truth and calibration.

The paper's s = 1.5 triangle at v0 = 3.55 m/s (Clark, Petersen & Behringer, Fig. 6),
filmed with the paper's field of view (12.8 cm x 25.6 cm) at half its resolution
(1 mm/px, 128 x 256 px) and 5 kHz, so that the whole folder stays under 20 MB: the
frames are written with lossless deflate compression (horizontal predictor), which
every TIFF reader decodes.

Usage::

    python benchmarks/make_sample_data.py [--out sample_data] [--report]

``--report`` also prints the world's numbers at the paper's camera set-up (stop depth
and time of s = 0.5, 1.5, 2.5 at 3.55 m/s, realised lambda_+ against the model's).
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import tifffile

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from photoimpact.geometry import IntruderGeometry  # noqa: E402
from photoimpact.model import predict  # noqa: E402
from photoimpact.scene import load_scene  # noqa: E402
from photoimpact.synth.driver import scene_with_overrides, synthesize  # noqa: E402
from photoimpact.synth.dynamics import WorldParameters, simulate  # noqa: E402

#: The sample's set-up.
SCENE = REPO / "pipelines" / "triangle_s1.5.toml"
V0_M_S = 3.55
SEED = 1
FPS = 5000.0
M_PER_PX = 1.0e-3
SURFACE_ROW = 40.0
HEIGHT_PX, WIDTH_PX = 256, 128
#: The folder's size limit [bytes] (issue 3).
MAX_BYTES = 20 * 1024 * 1024


def recompress(src: Path, dst: Path) -> None:
    """Copy a TIFF stack page by page with lossless deflate compression."""
    with tifffile.TiffFile(src) as tif:
        stack = np.stack([p.asarray() for p in tif.pages])
    # one image series of N pages (what tifffile.imread and the readers return whole)
    tifffile.imwrite(dst, stack, compression="zlib", predictor=True,
                     photometric="minisblack", compressionargs={"level": 9})


def make(out: Path) -> None:
    scene = scene_with_overrides(load_scene(SCENE), fps=FPS, m_per_px=M_PER_PX,
                                 surface_row=SURFACE_ROW)
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "raw"
        res = synthesize(scene, V0_M_S, SEED, raw, height_px=HEIGHT_PX, width_px=WIDTH_PX,
                         progress=False)
        final = Path(tmp) / "final"
        final.mkdir()
        for name in ("truth.csv", "scene.toml", "calibration.csv", "world.json"):
            shutil.copy2(raw / name, final / name)
        for name in ("frames.tif", "calibration.tif"):
            recompress(raw / name, final / name)
        readme = final / "README.md"
        readme.write_text(
            "# Sample stack\n\n"
            f"A synthetic impact of the paper's s = 1.5 triangle at v0 = {V0_M_S} m/s, "
            f"{res.n_frames} frames of {HEIGHT_PX} x {WIDTH_PX} px at {FPS:g} frames/s and "
            f"{M_PER_PX * 1e3:g} mm/px (seed {SEED}); regenerate with "
            "`python benchmarks/make_sample_data.py`.\n\n"
            "- `frames.tif`: the recording, 12-bit values in uint16, deflate-compressed;\n"
            "- `scene.toml`: the scene (camera, bed, intruder);\n"
            "- `calibration.tif`, `calibration.csv`: unloaded frames, then short force "
            "chains of grains in the bed under known loads (`force_N` = the frame's total "
            "load);\n"
            "- `truth.csv`: the true trajectory and forces (columns of `trajectory.csv`, "
            "then extra truth columns);\n"
            "- `world.json`: the synthetic world's parameters (never read by the pipeline).\n\n"
            f"Impact at frame {res.impact_frame}; the intruder comes to rest at "
            f"z = {100 * res.z_stop_m:.1f} cm after {1e3 * res.t_stop_s:.1f} ms.\n")
        total = sum(p.stat().st_size for p in final.iterdir())
        if total > MAX_BYTES:
            raise SystemExit(f"sample data would be {total / 2**20:.1f} MiB > 20 MiB")
        out.mkdir(parents=True, exist_ok=True)
        for p in sorted(final.iterdir()):
            shutil.copy2(p, out / p.name)
    for p in sorted(out.iterdir()):
        print(f"{p.name:18s} {p.stat().st_size / 2**20:7.2f} MiB")
    print(f"total              {sum(p.stat().st_size for p in out.iterdir()) / 2**20:7.2f} MiB"
          f"  ({res.n_frames} frames, impact at frame {res.impact_frame}, rest at "
          f"z = {100 * res.z_stop_m:.1f} cm, t = {1e3 * res.t_stop_s:.1f} ms)")


def report() -> None:
    """The world's numbers at the paper's camera (40 kHz), printed for the README."""
    params = WorldParameters()
    print("stop depth and time at v0 = 3.55 m/s (40 kHz):")
    for s in ("0.5", "1.5", "2.5"):
        sc = load_scene(REPO / "pipelines" / f"triangle_s{s}.toml")
        geom = IntruderGeometry(sc.intruder)
        tr = simulate(geom, 3.55, params, np.random.default_rng(1), fps=sc.camera.fps,
                      grain_diameter_m=sc.bed.grain_diameter_m)
        print(f"  s = {s}: z_stop = {100 * tr.z_stop_m:5.1f} cm, t_stop = "
              f"{1e3 * tr.t_stop_s:5.1f} ms")
    print("lambda_+ from ln|theta| against z over [nose height + 1 cm, 0.8 z_stop], "
          "v0 = 5 m/s, 8 seeds (mean +- sd) against the model:")
    for s in ("1", "1.5", "2", "2.5", "3"):
        sc = load_scene(REPO / "pipelines" / f"triangle_s{s}.toml")
        geom = IntruderGeometry(sc.intruder)
        lam = predict(geom)["lambda_plus_per_m"]
        got = []
        for seed in range(8):
            tr = simulate(geom, 5.0, params, np.random.default_rng(seed), fps=10000.0,
                          grain_diameter_m=sc.bed.grain_diameter_m)
            fr = tr.frames()
            z, th = fr["z_m"], np.abs(fr["theta_rad"])
            sel = (z > geom.nose_height_m + 0.01) & (z < 0.8 * tr.z_stop_m)
            if sel.sum() >= 5:
                got.append(np.polyfit(z[sel], np.log(th[sel]), 1)[0])
        print(f"  s = {s}: realised {np.mean(got):6.2f} +- {np.std(got):4.2f} /m, model "
              f"{lam:6.2f} /m ({100 * (np.mean(got) / lam - 1):+.0f} %)")
    flat = IntruderGeometry(load_scene(REPO / "pipelines" / "triangle_s0.toml").intruder)
    grow = []
    for seed in range(8):
        tr = simulate(flat, 5.0, params, np.random.default_rng(seed), fps=10000.0)
        th = np.abs(tr.frames()["theta_rad"])
        grow.append(th[-1] / abs(tr.theta_impact_rad))
    print(f"  s = 0: |theta_end / theta_impact| = {np.mean(grow):.2f} +- {np.std(grow):.2f} "
          f"(no growth; model lambda_+ = h0/m only through an initial omega, here 0)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(REPO / "sample_data"))
    parser.add_argument("--report", action="store_true",
                        help="also print the world's stop depths/times and lambda_+")
    args = parser.parse_args(argv)
    make(Path(args.out))
    if args.report:
        report()
    return 0


if __name__ == "__main__":
    sys.exit(main())
