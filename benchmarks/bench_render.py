"""Time the synthetic renderer on the paper's frame: 256 x 584 px at 0.5 mm/px.

The frame is portrait (584 rows x 256 columns), as ``photoimpact synth`` renders it,
with the bed surface at row 120 as in the paper's scenes.

Prints ms/frame for each part of a frame (static bed, force chains, intruder with
motion blur, camera = blur + light + noise) and for the whole ``Renderer.render``,
single-threaded. Each figure is the best of several batches (the machine is shared;
the best batch is the least disturbed), with the median batch and the CPU time
alongside.

Usage::

    /tmp/venv/bin/python benchmarks/bench_render.py [--frames 400] [--chains 120]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from photoimpact.geometry import IntruderGeometry, rotation_matrix  # noqa: E402
from photoimpact.scene import Intruder  # noqa: E402
from photoimpact.synth.bed import make_packing  # noqa: E402
from photoimpact.synth.photoelastic import add_loaded_grains  # noqa: E402
from photoimpact.synth.render import Optics, Renderer  # noqa: E402

#: The paper's camera (Clark, Petersen & Behringer, Sec. III A).
HEIGHT_PX, WIDTH_PX, M_PER_PX, FPS = 584, 256, 5.0e-4, 40000.0
SURFACE_ROW = 120.0
#: Sub-exposure outlines per frame (motion blur samples).
BLUR_SAMPLES = 10


def _time(fn, frames: int, batches: int = 5) -> tuple[float, float, float]:
    """Best and median wall-clock ms per call over ``batches`` batches, and the best
    CPU ms per call (process time: what the call costs when the core is shared)."""
    fn()
    per = max(1, frames // batches)
    wall, cpu = [], []
    for _ in range(batches):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(per):
            fn()
        wall.append((time.perf_counter() - t0) / per * 1e3)
        cpu.append((time.process_time() - c0) / per * 1e3)
    return min(wall), statistics.median(wall), min(cpu)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=400)
    parser.add_argument("--chains", type=int, default=120, help="loaded grains per frame")
    args = parser.parse_args()
    cv2.setNumThreads(1)

    rng = np.random.default_rng(7)
    packing = make_packing(WIDTH_PX, HEIGHT_PX, SURFACE_ROW, M_PER_PX, rng)
    geom = IntruderGeometry(Intruder("triangle", 0.0965, 0.0107, 0.219, slope=1.5,
                                     tip_radius_m=0.0015, appearance="dark"))
    body_px = geom.outline_body / M_PER_PX
    # the nose submerged, moving down at 3.5 m/s (0.175 px per 1/10 exposure)
    com = np.array([WIDTH_PX / 2 + 0.3, SURFACE_ROW + 60.0])
    step = 3.5 / FPS / M_PER_PX / BLUR_SAMPLES
    outlines = [body_px @ rotation_matrix(0.03).T + com + [0.0, k * step]
                for k in range(BLUR_SAMPLES)]
    # loaded grains: the ones nearest below the nose, loads 0.05-5 N
    tip = com + rotation_matrix(0.03) @ geom.tip_body / M_PER_PX
    below = np.flatnonzero(packing.centers_px[:, 1] > tip[1] - 40)
    near = below[np.argsort(np.hypot(*(packing.centers_px[below] - tip).T))][:args.chains]
    # a few grains on two chains at once (drawn once, under both loads)
    near = np.concatenate([near, near[:len(near) // 10]])
    forces = np.exp(rng.uniform(np.log(0.05), np.log(5.0), len(near)))
    angles = rng.uniform(0, np.pi, len(near))

    t0 = time.perf_counter()
    renderer = Renderer(HEIGHT_PX, WIDTH_PX, packing, SURFACE_ROW, Optics(), "dark", seed=3)
    static_ms = (time.perf_counter() - t0) * 1e3
    img = renderer.bed.copy()
    noise_rng = np.random.default_rng(11)

    def chains():
        renderer._sprites.draw(img, forces, angles, near, renderer.optics.photo_dn)

    def chains_direct():
        add_loaded_grains(img, 0, 0, renderer._centers, renderer._radii, forces, angles,
                          near, renderer.optics.f_sigma_N, renderer.optics.photo_dn)

    parts = {
        "static bed (copy per frame)": lambda: np.copyto(img, renderer.bed),
        f"chains ({len(near)} loads on {len(np.unique(near))} grains)": chains,
        "  the same without the sprite cache": chains_direct,
        f"intruder ({BLUR_SAMPLES} blur samples, {len(body_px)} vertices)":
            lambda: renderer._draw_intruder(img, outlines),
        "camera (blur + light + noise + 12 bit)": lambda: renderer.camera(img, noise_rng),
        "whole render()": lambda: renderer.render(outlines, near, forces, angles, noise_rng),
    }
    print(f"frame {HEIGHT_PX} x {WIDTH_PX} px, {len(packing)} grains; "
          f"static bed built once in {static_ms:.1f} ms (incl. illumination field)")
    for name, fn in parts.items():
        best, med, cpu = _time(fn, args.frames)
        print(f"  {name:<46s} {best:7.3f} ms/frame (median batch {med:.3f}, "
              f"CPU {cpu:.3f})")


if __name__ == "__main__":
    main()
