"""Read-only floor of a frame stack and the cost of background flattening.

Writes a 5,000-frame stack of the paper's 256 x 584 px uint16 frames (584 rows x
256 columns, as ``photoimpact synth`` renders them; 12-bit values from the
synthetic renderer: grains, lit background, intruder, noise) to a folder in
/tmp, warms the page cache, and prints, best of ``--repeats`` passes:

* the **read-only floor**: frames/s for one pass that reads every byte of every
  frame through :func:`photoimpact.frames.open_frames` (memory-mapped chunks,
  each summed as uint64 words so that every byte is loaded and nothing is
  written; also with two threads, copied into a buffer, and the cost of the page
  faults alone), the same by positional reads into one reused buffer
  (:meth:`~photoimpact.frames.FrameStack.read_rows`, 16 and 128 frames at a time;
  ``photoimpact bench`` takes the faster of these and the mapped pass as its
  floor) and of half the rows only (the window the pose and force passes read), a
  plain ``readinto`` of the file for comparison, and **page by
  page** (tifffile decoding every page of the same uncompressed file, and our
  reader on a deflate-compressed copy);
* the resident memory before and after the memory-mapped pass (flat: chunks
  are released as the pass goes);
* the **flatten** cost per frame: ``estimate_background`` once, then
  ``flatten`` and ``bright_mask`` on a 40 x 200 px window (a side band of the
  nose) and on the whole frame, frames read from the memory-mapped stack.

Usage::

    /tmp/venv/bin/python benchmarks/bench_read.py [--frames 5000] [--dir /tmp/photoimpact_bench]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import tifffile  # noqa: E402

from photoimpact.frames import open_frames  # noqa: E402
from photoimpact.stages.flatten import bright_mask, estimate_background, flatten  # noqa: E402

#: The paper's camera frame (Clark, Petersen & Behringer, Sec. III A), portrait.
HEIGHT_PX, WIDTH_PX, M_PER_PX = 584, 256, 5.0e-4
SURFACE_ROW = 120.0
#: Distinct rendered frames cycled through the stack (rendering all would take minutes).
N_DISTINCT = 32
#: Window of the flatten benchmark: a band 40 px wide along 200 px of the nose's side.
WINDOW = (slice(300, 340), slice(28, 228))
CHUNK = 256


def rss_mb() -> float:
    """Current resident set size [MB]."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def render_frames(n: int) -> np.ndarray:
    """``n`` distinct synthetic frames: bed, lit background, a dark intruder falling."""
    from photoimpact.geometry import IntruderGeometry
    from photoimpact.scene import Intruder
    from photoimpact.synth.bed import make_packing
    from photoimpact.synth.render import Optics, Renderer

    geom = IntruderGeometry(Intruder("triangle", 0.0965, 0.0107, 0.219, slope=1.5,
                                     tip_radius_m=0.0015))
    packing = make_packing(WIDTH_PX, HEIGHT_PX, SURFACE_ROW, M_PER_PX, np.random.default_rng(1))
    renderer = Renderer(HEIGHT_PX, WIDTH_PX, packing, SURFACE_ROW, Optics.for_scale(M_PER_PX),
                        "dark", seed=1)
    rng = np.random.default_rng(2)
    body = geom.outline_body / M_PER_PX
    com0 = np.array([WIDTH_PX / 2, SURFACE_ROW - geom.lowest_depth_m(0.0) / M_PER_PX - 20])
    empty = np.zeros(0, np.int64)
    return np.array([renderer.render([body + com0 + [0, 0.5 * k]], empty, np.zeros(0),
                                     np.zeros(0), rng) for k in range(n)])


def make_stacks(folder: Path, n_frames: int, n_zlib: int) -> tuple[Path, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    plain, packed = folder / f"stack_{n_frames}.tif", folder / f"stack_{n_zlib}_deflate.tif"
    shape = (HEIGHT_PX, WIDTH_PX)
    want = n_frames * shape[0] * shape[1] * 2
    if plain.exists() and packed.exists() and plain.stat().st_size >= want:
        return plain, packed
    print(f"writing {n_frames} frames of {shape[0]}x{shape[1]} uint16 to {plain} ...",
          flush=True)
    base = render_frames(N_DISTINCT)
    tifffile.imwrite(plain, (base[k % N_DISTINCT] for k in range(n_frames)),
                     shape=(n_frames,) + shape, dtype=np.uint16)
    tifffile.imwrite(packed, (base[k % N_DISTINCT] for k in range(n_zlib)),
                     shape=(n_zlib,) + shape, dtype=np.uint16, compression="zlib")
    return plain, packed


def best_rate(fn, n_frames: int, repeats: int) -> float:
    """Best frames/s over ``repeats`` calls of ``fn`` (which handles ``n_frames``)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return n_frames / best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=5000)
    parser.add_argument("--zlib-frames", type=int, default=1000,
                        help="frames of the deflate-compressed copy")
    parser.add_argument("--dir", type=Path, default=Path("/tmp/photoimpact_bench"))
    parser.add_argument("--repeats", type=int, default=5,
                        help="passes per figure; the best is printed (the machine is shared)")
    args = parser.parse_args()

    plain, packed = make_stacks(args.dir, args.frames, args.zlib_frames)
    frame_mb = HEIGHT_PX * WIDTH_PX * 2 / 2 ** 20
    with open(plain, "rb") as fh:                          # warm the page cache
        while fh.read(1 << 24):
            pass
    stack = open_frames(plain)
    n = stack.n_frames
    print(f"stack: {stack}")
    print(f"frame {HEIGHT_PX}x{WIDTH_PX} uint16 = {frame_mb * 1024:.0f} kB; "
          f"{n} frames = {n * frame_mb / 1024:.2f} GB; chunks of {CHUNK}; page cache warm; "
          f"best of {args.repeats}\n")

    buf = np.empty((CHUNK, HEIGHT_PX, WIDTH_PX), np.uint16)

    def memmap_read():
        for _, chunk in stack.chunks(CHUNK):
            chunk.reshape(len(chunk), -1).view(np.uint64).sum()

    def memmap_copy():
        for _, chunk in stack.chunks(CHUNK):
            np.copyto(buf[:len(chunk)], chunk)

    def memmap_touch():
        step = 4096 // 2
        for _, chunk in stack.chunks(CHUNK):
            chunk.reshape(-1)[::step].sum()

    def memmap_read_2threads():
        starts = list(range(0, n, CHUNK))

        def work(k):
            part = stack[starts[k]:starts[k] + CHUNK]
            part.reshape(len(part), -1).view(np.uint64).sum()
            stack._release(starts[k], min(starts[k] + CHUNK, n))
        with ThreadPoolExecutor(2) as pool:
            list(pool.map(work, range(len(starts))))

    def positional(block, rows):
        def run():
            for i in range(0, n, block):
                c = stack.read_rows(i, min(n, i + block), rows, buf)
                c[:, rows].reshape(len(c), -1).view(np.uint64).sum()
        return run

    every_row = slice(0, HEIGHT_PX)
    half = slice(HEIGHT_PX // 4, HEIGHT_PX // 4 + HEIGHT_PX // 2)

    def plain_readinto():
        raw = memoryview(buf).cast("B")
        with open(plain, "rb", buffering=0) as fh:
            fh.seek(stack._offsets[0])
            left = n * HEIGHT_PX * WIDTH_PX * 2
            while left > 0:
                got = fh.readinto(raw[:min(left, raw.nbytes)])
                if not got:
                    break
                left -= got

    def tifffile_pages(count):
        def run():
            with tifffile.TiffFile(plain) as tif:
                for i in range(count):
                    tif.pages[i].asarray()
        return run

    packed_stack = open_frames(packed)

    def our_pages():
        for _, chunk in packed_stack.chunks(CHUNK):
            pass

    rss0 = rss_mb()
    results = [
        ("memmap, every byte read", best_rate(memmap_read, n, args.repeats)),
    ]
    rss1, peak1 = rss_mb(), peak_rss_mb()
    results += [
        ("memmap, every byte read, 2 threads", best_rate(memmap_read_2threads, n,
                                                         args.repeats)),
        ("memmap, every byte copied to a buffer", best_rate(memmap_copy, n, args.repeats)),
        ("memmap, page faults only (1 value / 4 kB)", best_rate(memmap_touch, n,
                                                               args.repeats)),
        ("positional reads, every byte, 16 frames at a time",
         best_rate(positional(16, every_row), n, args.repeats)),
        ("positional reads, every byte, 128 frames at a time",
         best_rate(positional(128, every_row), n, args.repeats)),
        ("positional reads, half the rows, 128 frames at a time",
         best_rate(positional(128, half), n, args.repeats)),
        ("plain readinto() of the file", best_rate(plain_readinto, n, args.repeats)),
        ("page by page: tifffile decodes each page (uncompressed)",
         best_rate(tifffile_pages(min(n, 2000)), min(n, 2000), args.repeats)),
        (f"page by page: our reader, deflate-compressed ({args.zlib_frames} frames)",
         best_rate(our_pages, packed_stack.n_frames, args.repeats)),
    ]
    print("read-only floor                                           frames/s    us/frame")
    for name, rate in results:
        print(f"  {name:<56s} {rate:9.0f} {1e6 / rate:10.1f}")
    print(f"\nresident memory: {rss0:.0f} MB before the memmap pass, {rss1:.0f} MB after "
          f"(peak {peak1:.0f} MB for a {n * frame_mb:.0f} MB stack)")

    # flatten ------------------------------------------------------------------------------
    t0 = time.perf_counter()
    bg = estimate_background(stack[:100], surface_row=SURFACE_ROW)
    t_bg = time.perf_counter() - t0
    print(f"\nestimate_background on 100 frames: {t_bg:.2f} s ({bg.method})")
    rows, cols = WINDOW
    win = (rows.stop - rows.start, cols.stop - cols.start)
    out_win = np.empty((CHUNK,) + win, np.float32)
    out_full = np.empty((CHUNK, HEIGHT_PX, WIDTH_PX), np.float32)

    def flat_window():
        for _, chunk in stack.chunks(CHUNK):
            flatten(chunk, bg, rows, cols, out=out_win[:len(chunk)])

    def bright_window():
        for _, chunk in stack.chunks(CHUNK):
            bright_mask(chunk, bg, 0.1, rows, cols)

    def flat_full():
        for _, chunk in stack.chunks(CHUNK):
            flatten(chunk, bg, out=out_full[:len(chunk)])

    print("flatten (one core, frames read from the memory map)        frames/s    us/frame")
    for name, fn in ((f"flatten, {win[0]}x{win[1]} px window", flat_window),
                     (f"bright_mask, {win[0]}x{win[1]} px window", bright_window),
                     (f"flatten, whole {HEIGHT_PX}x{WIDTH_PX} frame", flat_full)):
        rate = best_rate(fn, n, args.repeats)
        print(f"  {name:<56s} {rate:9.0f} {1e6 / rate:10.1f}")
    stack.close()
    packed_stack.close()
    sys.stdout.flush()


if __name__ == "__main__":
    main()
