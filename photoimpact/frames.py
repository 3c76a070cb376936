"""Lazy, chunked readers for high-speed frame stacks (SPEC.md, "Frame stacks").

:func:`open_frames` returns a :class:`FrameStack`, a lazy, sliceable sequence of
grayscale frames in the file's own dtype, in the style of pims::

    with open_frames("run1/frames.tif") as stack:
        stack.n_frames, stack.shape, stack.dtype, stack.full_scale
        first = stack[0]                      # (H, W)
        for start, chunk in stack.chunks(256):
            ...                               # chunk: (n, H, W), frames start .. start + n - 1

Formats
-------
- **Multi-page TIFF** (one grayscale page per frame). When the pixel data are
  uncompressed and in native byte order the file is memory-mapped: a frame is
  a zero-copy, read-only view of the page cache, so reading costs one page
  fault per 4 kB the caller actually touches. Contiguous series (tifffile,
  ImageJ) map as one ``(N, H, W)`` array; pages scattered through the file are
  mapped one by one. Compressed (or big-endian) pages are decoded page by page
  with tifffile.
- **Folder of single-frame TIFF or PNG files**, frame order = sorted file names
  (SPEC.md). Every file's header is checked when the folder is opened, so a
  frame of another size is reported before any work starts.
- **Photron recording**: a ``.cihx``/``.cih`` header (parsed with pyMRAW) with
  its ``.mraw`` beside it. 8- and 16-bit MRAW are memory-mapped; packed 12-bit
  MRAW is unpacked chunk by chunk (pyMRAW's own reader unpacks the whole file
  into memory at once, which a stack larger than memory cannot afford), or only
  the rows a caller needs (:meth:`FrameStack.read_rows`).

Full scale
----------
``full_scale`` is the largest value the camera can record: 255 (uint8), 65535
(uint16), 1.0 (float32), or 4095 for 12-bit data stored in uint16. 12-bit data
are recognised from the Photron header's effective bit depth, the TIFF
``MaxSampleValue`` tag or a PNG ``sBIT`` chunk, and otherwise from the data:
when no value in a sample of frames spread over the stack exceeds 4095 the
stack is taken to be 12-bit. A header that claims 12 bits is overruled by data
above 4095.

Memory
------
:meth:`FrameStack.chunks` never holds the stack: decoded chunks are fresh
arrays, and for memory-mapped stacks the pages of a chunk are dropped from the
process's mapping (``madvise(MADV_DONTNEED)``; the data stay in the page cache)
once the consumer asks for the next chunk, so the resident set stays flat
however long the stack is.

Rows only
---------
:meth:`FrameStack.read_rows` serves a caller that needs only some rows of each
frame (the pose and force passes of ``photoimpact process``: the rows around the
intruder): a memory-mapped stack reads them with one positional read (``pread``) a
frame into the caller's buffer, and maps nothing (a packed 12-bit MRAW reads the
rows' packed bytes the same way and unpacks them into the buffer). Mapping a page
of the page cache costs about as much as copying it, often more (the kernel's
page-table and accounting work, then the release): on this 2-core machine, reading
every byte of a 584 x 256 uint16 frame took 55-80 us memory-mapped and 28-42 us by
positional reads in most runs, 31.5 and 39.1 us in one.

Errors
------
Every problem with the input raises :class:`~photoimpact.errors.InputError`
with a one-line message ``"PATH: what is wrong"``: missing path, not a frame
stack, truncated or corrupt TIFF, frames of different sizes in a folder,
colour frames, an empty folder, an unsupported dtype.
"""

from __future__ import annotations

import io
import logging
import math
import mmap
import os
import struct
import sys
import threading
import warnings
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["FrameStack", "open_frames", "SUPPORTED_DTYPES", "DEFAULT_CHUNK_SIZE"]

#: dtypes a frame stack may have (SPEC.md, "Frame stacks").
SUPPORTED_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.float32))
#: Frames per chunk in :meth:`FrameStack.chunks`: 256 frames of 256x584 uint16
#: are 77 MB, small against memory and large against per-chunk overheads.
DEFAULT_CHUNK_SIZE = 256
#: Full-scale value of 12-bit data stored in uint16 (most high-speed cameras,
#: e.g. Photron SA/NOVA series, digitise at 12 bits).
FULL_SCALE_12BIT = 4095
#: Number of frames, spread evenly over the stack, whose maximum decides whether
#: a uint16 stack without a bit-depth tag holds 12-bit data.
N_FRAMES_BIT_DEPTH_PROBE = 16

TIFF_SUFFIXES = (".tif", ".tiff")
PNG_SUFFIXES = (".png",)
PHOTRON_HEADER_SUFFIXES = (".cihx", ".cih")
_TIFF_MAGIC = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_FULL_SCALE = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0,
               np.dtype(np.float32): 1.0}
_PAGE = mmap.PAGESIZE


def _dtype_or_error(path: Path, dtype) -> np.dtype:
    dtype = np.dtype(dtype)
    if dtype.newbyteorder("=") not in SUPPORTED_DTYPES:
        raise InputError(f"{path}: unsupported pixel type {dtype.name} "
                         "(expected uint8, uint16 or float32 grayscale)")
    return dtype.newbyteorder("=")


class FrameStack:
    """A lazy, sliceable sequence of grayscale frames.

    Obtain one with :func:`open_frames`. Indexing with an integer gives one
    ``(H, W)`` frame, with a slice or a sequence of integers a ``(n, H, W)``
    array, in the file's dtype (never converted). Arrays from memory-mapped
    stacks are read-only views of the file.

    Attributes
    ----------
    path : Path
        What was opened (file or folder).
    n_frames : int
        Number of frames.
    shape : tuple of int
        Frame shape ``(H, W)`` [px].
    dtype : numpy.dtype
        uint8, uint16 or float32.
    full_scale : float
        Largest recordable value: 255, 4095 (12-bit in uint16), 65535 or 1.0.
    backend : str
        How frames are read: ``"memmap"`` (zero-copy views of the file),
        ``"pages"`` (decoded page by page), ``"files"`` (one file per frame) or
        ``"mraw12"`` (packed 12-bit unpacked on the fly).
    fps : float or None
        Frame rate recorded in the file header (Photron), else None.
    """

    backend = "?"

    def __init__(self, path: Path, n_frames: int, shape: tuple[int, int], dtype: np.dtype,
                 fps: float | None = None):
        self.path = Path(path)
        self.n_frames = int(n_frames)
        self.shape = (int(shape[0]), int(shape[1]))
        self.dtype = np.dtype(dtype)
        self.fps = fps
        self.full_scale = _FULL_SCALE[self.dtype]
        self._closed = False

    # -- public API ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.n_frames

    def __getitem__(self, key) -> np.ndarray:
        self._check_open()
        if isinstance(key, (int, np.integer)):
            i = int(key)
            if i < 0:
                i += self.n_frames
            if not 0 <= i < self.n_frames:
                raise IndexError(f"frame {int(key)} out of range for {self.n_frames} frames")
            return self._read_range(i, i + 1)[0]
        if isinstance(key, slice):
            start, stop, step = key.indices(self.n_frames)
            if step == 1:
                return self._read_range(start, max(start, stop))
            return self._read_indices(np.arange(start, stop, step))
        if isinstance(key, tuple):
            raise TypeError("index frames first, then pixels: stack[i][rows, cols]")
        idx = np.asarray(key)
        if idx.dtype == bool:
            if idx.shape != (self.n_frames,):
                raise IndexError("boolean index must have one value per frame")
            idx = np.flatnonzero(idx)
        if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
            raise TypeError(f"cannot index frames with {key!r}")
        idx = np.where(idx < 0, idx + self.n_frames, idx)
        if idx.size and (idx.min() < 0 or idx.max() >= self.n_frames):
            raise IndexError(f"frame index out of range for {self.n_frames} frames")
        return self._read_indices(idx)

    def __iter__(self) -> Iterator[np.ndarray]:
        for _, chunk in self.chunks():
            yield from chunk

    def chunks(self, chunk_size: int = DEFAULT_CHUNK_SIZE, start: int = 0,
               stop: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Iterate over consecutive blocks of frames.

        Parameters
        ----------
        chunk_size : int
            Frames per block (the last block may be shorter).
        start, stop : int
            Frame range ``[start, stop)``; ``stop=None`` means the end.

        Yields
        ------
        start_index : int
            Index of the block's first frame.
        frames : ndarray, shape (n, H, W)
            The block, in the stack's dtype.

        Notes
        -----
        The stack is never held in memory: a block is read when it is asked
        for, and the pages of a memory-mapped block are released from the
        process's mapping when the next block is asked for (the data stay in
        the page cache, and an array kept by the caller stays valid).
        """
        self._check_open()
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        start, stop, _ = slice(start, stop).indices(self.n_frames)
        i = start
        while i < stop:
            j = min(i + chunk_size, stop)
            yield i, self._read_range(i, j)
            self._release(i, j)
            i = j

    def read_rows(self, start: int, stop: int, rows: slice, out: np.ndarray) -> np.ndarray:
        """Frames ``[start, stop)`` of which only the rows ``rows`` are needed.

        Parameters
        ----------
        start, stop : int
            Frame range.
        rows : slice
            The rows the caller will look at (step 1, within the frame).
        out : ndarray, shape (>= stop - start, H, W)
            A buffer in the stack's dtype that the frames may be read into; it is
            reused from call to call.

        Returns
        -------
        ndarray, shape (stop - start, H, W)
            Rows ``rows`` of the frames; the other rows are whatever the stack found
            cheapest to return (stale rows of ``out``, or the frames' own). A
            memory-mapped stack reads the rows alone into ``out`` (one ``pread`` a
            frame: no page of the file is mapped, so nothing needs releasing), and so
            does a packed 12-bit MRAW (its rows unpacked into ``out``) when a row is a
            whole number of bytes; the other readers return whole frames.
        """
        self._check_open()
        frames = self._read_range(start, stop)
        self._release(start, stop)       # (a packed 12-bit MRAW unpacks from a map)
        return frames

    def close(self) -> None:
        """Release the file. Arrays handed out earlier stay valid."""
        self._closed = True

    def __enter__(self) -> "FrameStack":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __reduce__(self):
        # a stack travels between processes (local pool, Dask) as its path and is reopened
        return (open_frames, (str(self.path),))

    def __repr__(self) -> str:
        return (f"<{type(self).__name__} {str(self.path)!r}: {self.n_frames} frames "
                f"{self.shape[0]}x{self.shape[1]} {self.dtype.name} full_scale={self.full_scale:g} "
                f"({self.backend})>")

    # -- for subclasses -----------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: frame stack is closed")

    def _read_range(self, i: int, j: int) -> np.ndarray:
        raise NotImplementedError

    def _read_indices(self, idx: np.ndarray) -> np.ndarray:
        out = np.empty((len(idx),) + self.shape, self.dtype)
        for k, i in enumerate(idx):
            out[k] = self._read_range(int(i), int(i) + 1)[0]
        return out

    def _release(self, i: int, j: int) -> None:
        """Forget frames [i, j) (memory-mapped stacks drop their pages)."""

    def _probe_frames(self) -> np.ndarray:
        n = min(self.n_frames, N_FRAMES_BIT_DEPTH_PROBE)
        idx = np.unique(np.linspace(0, self.n_frames - 1, n).round().astype(int))
        return self._read_indices(idx)

    def _set_full_scale(self, bits: int | None = None) -> None:
        """Decide ``full_scale`` from a declared bit depth and the data."""
        if self.dtype != np.uint16 or self.n_frames == 0:
            return
        probe_max = int(self._probe_frames().max())
        if bits is not None and 8 < bits < 16 and probe_max <= 2 ** bits - 1:
            self.full_scale = float(2 ** bits - 1)
        elif bits is None and probe_max <= FULL_SCALE_12BIT:
            self.full_scale = float(FULL_SCALE_12BIT)
        else:
            self.full_scale = 65535.0


class _MappedStack(FrameStack):
    """Frames that are views of a memory-mapped file."""

    backend = "memmap"

    def __init__(self, path: Path, file_path: Path, frame_offsets: np.ndarray,
                 shape: tuple[int, int], dtype: np.dtype, fps: float | None = None):
        super().__init__(path, len(frame_offsets), shape, dtype, fps)
        self._file_path = file_path
        frame_bytes = shape[0] * shape[1] * self.dtype.itemsize
        size = file_path.stat().st_size
        offsets = np.asarray(frame_offsets, dtype=np.int64)
        if len(offsets) and offsets.max() + frame_bytes > size:
            n_ok = int(np.sum(offsets + frame_bytes <= size))
            raise InputError(f"{file_path}: truncated: holds {n_ok} of {len(offsets)} frames "
                             f"({size} bytes, {int(offsets.max()) + frame_bytes} needed)")
        if size == 0:
            raise InputError(f"{file_path}: empty file")
        with open(file_path, "rb") as fh:
            self._mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        self._file = open(file_path, "rb", buffering=0)   # read_rows' positional reads
        # every view is built on this byte array, which holds a buffer export of the
        # map: the map cannot be closed under an array still in use
        self._bytes = np.frombuffer(self._mm, np.uint8)
        self._frame_bytes = frame_bytes
        self._offsets = offsets
        steps = np.diff(offsets)
        self._stride = int(steps[0]) if len(steps) else frame_bytes
        if (len(steps) and not np.all(steps == self._stride)) or self._stride <= 0:
            self._stride = None          # scattered pages: one view per frame
            self._views = [np.ndarray(shape, self.dtype, self._bytes, int(o)) for o in offsets]
        else:
            # a regularly spaced run of pages is one strided (N, H, W) view, no copy
            self._array = np.ndarray((self.n_frames,) + self.shape, self.dtype, self._bytes,
                                     int(offsets[0]) if len(offsets) else 0,
                                     (self._stride, shape[1] * self.dtype.itemsize,
                                      self.dtype.itemsize))

    def _read_range(self, i, j):
        if self._stride is not None:
            return self._array[i:j]
        if j - i == 1:
            return self._views[i][None]
        return np.stack(self._views[i:j])

    def _read_indices(self, idx):
        if self._stride is not None:
            return self._array[idx]
        return super()._read_indices(idx)

    def read_rows(self, start, stop, rows, out):
        self._check_open()
        r0, r1, step = rows.indices(self.shape[0])
        n = stop - start
        if step != 1 or not hasattr(os, "preadv") or out.dtype != self.dtype \
                or out.shape[1:] != self.shape or len(out) < n or not out.flags.c_contiguous:
            return FrameStack.read_rows(self, start, stop, rows, out)
        row_bytes = self.shape[1] * self.dtype.itemsize
        self._pread(start, stop, r0 * row_bytes, (r1 - r0) * row_bytes,
                    memoryview(out.reshape(-1).view(np.uint8)), self._frame_bytes,
                    r0 * row_bytes)
        return out[:n]

    def _pread(self, start: int, stop: int, skip: int, nbytes: int, dst: memoryview,
               dst_stride: int, dst_skip: int = 0) -> None:
        """Bytes ``[skip, skip + nbytes)`` of each frame ``[start, stop)`` into ``dst``
        (frame k at ``k * dst_stride + dst_skip``), one positional read a frame: mapping
        a page costs about as much as copying it, often more (the kernel's page-table and
        accounting work, then the release), and this copies only what is asked for."""
        fd = self._file.fileno()
        for k in range(stop - start):
            a = k * dst_stride + dst_skip
            if os.preadv(fd, [dst[a:a + nbytes]],
                         int(self._offsets[start + k]) + skip) != nbytes:
                raise InputError(f"{self._file_path}: frame {start + k} could not be read "
                                 "(the file changed since it was opened)")

    def _release(self, i, j):
        if not hasattr(mmap, "MADV_DONTNEED") or j <= i:
            return
        a = int(self._offsets[i]) // _PAGE * _PAGE
        b = int(self._offsets[j - 1]) + self._frame_bytes
        try:
            self._mm.madvise(mmap.MADV_DONTNEED, a, b - a)
        except (OSError, ValueError):   # pragma: no cover - advisory only
            pass

    def close(self):
        super().close()
        self._array = self._views = self._bytes = None
        if self._file is not None:
            self._file.close()
            self._file = None
        try:
            self._mm.close()
        except BufferError:
            pass  # arrays handed out still use the map; it closes when they are gone


class _TiffPageStack(FrameStack):
    """Multi-page TIFF decoded page by page (compressed or non-native byte order)."""

    backend = "pages"

    def __init__(self, path, tif, pages, shape, dtype):
        super().__init__(path, len(pages), shape, dtype)
        self._tif = tif
        self._pages = pages
        self._lock = threading.Lock()      # one file handle: reads are serialised

    def _decode(self, k: int, out: np.ndarray) -> None:
        try:
            data = self._pages[k].asarray()
            out[...] = data.reshape(self.shape)
        except InputError:
            raise
        except Exception as exc:  # tifffile/zlib raise many types on corrupt data
            raise InputError(f"{self.path}: page {k} is corrupt ({_short(exc)})") from None

    def _read_range(self, i, j):
        return self._read_indices(np.arange(i, j))

    def _read_indices(self, idx):
        out = np.empty((len(idx),) + self.shape, self.dtype)
        with self._lock:
            for n, k in enumerate(idx):
                self._decode(int(k), out[n])
        return out

    def close(self):
        super().close()
        self._tif.close()


class _FileStack(FrameStack):
    """A folder of single-frame TIFF/PNG files."""

    backend = "files"

    def __init__(self, path, files, shape, dtype):
        super().__init__(path, len(files), shape, dtype)
        self._files = files

    def _read_file(self, f: Path, out: np.ndarray) -> None:
        try:
            if f.suffix.lower() in PNG_SUFFIXES:
                import cv2
                raw = f.read_bytes()
                # libpng reports a damaged file on stderr itself, beside our one line: the
                # chunks' checksums are verified first (read once, decoded from memory)
                for _ in _png_chunks(io.BytesIO(raw), f):
                    pass
                data = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED)
                if data is None:
                    raise InputError(f"{f}: cannot decode PNG")
            else:
                import tifffile
                data = tifffile.imread(f, key=0)
        except InputError:
            raise
        except Exception as exc:
            raise InputError(f"{f}: cannot read frame ({_short(exc)})") from None
        if data.shape != self.shape or data.dtype != self.dtype:
            raise InputError(f"{f}: frame is {data.dtype.name} {'x'.join(map(str, data.shape))}, "
                             f"expected {self.dtype.name} {self.shape[0]}x{self.shape[1]}")
        out[...] = data

    def _read_range(self, i, j):
        return self._read_indices(np.arange(i, j))

    def _read_indices(self, idx):
        out = np.empty((len(idx),) + self.shape, self.dtype)
        for n, k in enumerate(idx):
            self._read_file(self._files[int(k)], out[n])
        return out


class _Mraw12Stack(FrameStack):
    """Photron MRAW with packed 12-bit pixels (two pixels in three bytes)."""

    backend = "mraw12"

    def __init__(self, path, mraw_path, n_frames, shape, fps):
        super().__init__(path, n_frames, shape, np.uint16, fps)
        if (shape[0] * shape[1]) % 2:
            raise InputError(f"{path}: 12-bit MRAW needs an even number of pixels per frame")
        self._frame_bytes = shape[0] * shape[1] * 3 // 2
        self._mapped = _MappedStack(path, mraw_path,
                                    np.arange(n_frames, dtype=np.int64) * self._frame_bytes,
                                    (1, self._frame_bytes), np.uint8)

    def _read_range(self, i, j):
        raw = self._mapped._array[i:j].reshape(-1)
        return _unpack_uint12(raw).reshape((j - i,) + self.shape)

    def _release(self, i, j):
        self._mapped._release(i, j)

    def read_rows(self, start, stop, rows, out):
        self._check_open()
        r0, r1, step = rows.indices(self.shape[0])
        n = stop - start
        w = self.shape[1]
        if step != 1 or w % 2 or r1 <= r0 or not hasattr(os, "preadv") or out.dtype != np.uint16 \
                or out.shape[1:] != self.shape or len(out) < n or not out.flags.c_contiguous:
            return FrameStack.read_rows(self, start, stop, rows, out)
        # an even row is a whole number of 3-byte pairs: the rows' packed bytes are read
        # alone (as _MappedStack.read_rows does) and unpacked into the buffer
        row_bytes = w * 3 // 2
        want = (r1 - r0) * row_bytes
        packed = np.empty(n * want, np.uint8)
        self._mapped._pread(start, stop, r0 * row_bytes, want, memoryview(packed), want)
        packed.flags.writeable = False
        out[:n, r0:r1] = _unpack_uint12(packed).reshape(n, r1 - r0, w)
        return out[:n]

    def close(self):
        super().close()
        self._mapped.close()


def _unpack_uint12(raw: np.ndarray) -> np.ndarray:
    """Unpack big-endian packed 12-bit pixels (Photron's MRAW layout) into uint16."""
    import pyMRAW
    # pyMRAW's compiled kernel does exactly this unpacking; it wants a C-contiguous
    # read-only uint8 array, which a slice of the read-only map is.
    try:
        return pyMRAW.nb_read_uint12(raw)
    except Exception:  # pragma: no cover - numba signature mismatch: plain numpy
        b = raw.reshape(-1, 3).astype(np.uint16)
        out = np.empty((b.shape[0], 2), np.uint16)
        out[:, 0] = (b[:, 0] << 4) | (b[:, 1] >> 4)
        out[:, 1] = ((b[:, 1] & 0x0F) << 8) | b[:, 2]
        return out.reshape(-1)


def _tifffile_message(log: "_TiffLog") -> str:
    text = log.messages[0].strip().splitlines()[0]
    if text.startswith("<tifffile"):          # "<tifffile.TiffPages @8> invalid page offset"
        text = text.split(">", 1)[-1].strip()
    return text[:160]


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    text = text[0] if text else ""
    return f"{type(exc).__name__}: {text}"[:160] if text else type(exc).__name__


class _TiffLog(logging.Handler):
    """Collects tifffile's warnings while a file is opened (it logs, not raises,
    when an IFD offset points outside the file: the sign of a truncated file)."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(record.getMessage())


# ---------------------------------------------------------------------------------------------
# openers


def open_frames(path: str | os.PathLike) -> FrameStack:
    """Open a frame stack lazily.

    Parameters
    ----------
    path : str or Path
        A multi-page TIFF, a folder of single-frame TIFF/PNG files, or a Photron
        ``.cihx``/``.cih`` header (or its ``.mraw``).

    Returns
    -------
    FrameStack

    Raises
    ------
    InputError
        One line naming the file: missing, not a frame stack, truncated or
        corrupt, colour frames, frames of different sizes, unsupported dtype.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if path.is_dir():
        return _open_folder(path)
    suffix = path.suffix.lower()
    if suffix in PHOTRON_HEADER_SUFFIXES:
        return _open_photron(path)
    if suffix == ".mraw":
        for ext in PHOTRON_HEADER_SUFFIXES:
            header = path.with_suffix(ext)
            if header.exists():
                return _open_photron(header)
        raise InputError(f"{path}: no .cihx or .cih header beside the .mraw file")
    try:
        with open(path, "rb") as fh:
            magic = fh.read(8)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    if magic[:4] in _TIFF_MAGIC:
        return _open_tiff(path)
    if suffix in TIFF_SUFFIXES:
        raise InputError(f"{path}: not a TIFF file (corrupt header)")
    if magic == _PNG_MAGIC or suffix in PNG_SUFFIXES:
        raise InputError(f"{path}: a single PNG image is not a frame stack "
                         "(give the folder that holds the frames)")
    raise InputError(f"{path}: not a frame stack (expected a multi-page TIFF, a folder of "
                     "TIFF/PNG frames or a Photron .cihx/.cih + .mraw)")


def _frame_geometry(path: Path, shape: tuple, axes: str, samples: int, photometric) -> tuple:
    """(n_frames, (H, W)) of a TIFF series, or InputError for colour/odd layouts."""
    if samples > 1 or "S" in axes and shape[axes.index("S")] > 1:
        raise InputError(f"{path}: colour pages ({samples} samples per pixel); "
                         "frames must be grayscale")
    if int(photometric) not in (0, 1):        # MINISWHITE, MINISBLACK
        raise InputError(f"{path}: colour pages (photometric {int(photometric)}); "
                         "frames must be grayscale")
    dims = [n for n, a in zip(shape, axes) if a != "S"]
    if len(dims) < 2:
        raise InputError(f"{path}: pages are not 2-D images (shape {shape})")
    return math.prod(dims[:-2]), (dims[-2], dims[-1])


def _open_tiff(path: Path) -> FrameStack:
    import tifffile
    log = _TiffLog()
    tlog = logging.getLogger("tifffile")
    tlog.addHandler(log)
    try:
        try:
            tif = tifffile.TiffFile(path)
        except Exception as exc:
            raise InputError(f"{path}: corrupt TIFF ({_short(exc)})") from None
        try:
            stack = _tiff_stack(path, tif, log)
        except BaseException:
            tif.close()
            raise
    finally:
        tlog.removeHandler(log)
    if stack.backend != "pages":
        tif.close()
    return stack


def _tiff_stack(path: Path, tif, log: _TiffLog) -> FrameStack:
    try:
        series = tif.series[0]
        page0 = tif.pages.first
        shape, axes = tuple(series.shape), series.axes
    except Exception as exc:
        raise InputError(f"{path}: corrupt TIFF ({_short(exc)})") from None
    n_frames, frame_shape = _frame_geometry(path, shape, axes, page0.samplesperpixel,
                                            page0.photometric)
    dtype = _dtype_or_error(path, series.dtype)
    if n_frames == 0:
        raise InputError(f"{path}: TIFF holds no frames")
    size = path.stat().st_size
    native = dtype.itemsize == 1 or tif.byteorder == ("<" if sys.byteorder == "little" else ">")
    frame_bytes = frame_shape[0] * frame_shape[1] * dtype.itemsize
    offset = series.dataoffset
    page_list = None
    if n_frames == 1 and _one_series_per_page(tif, series):
        # frames written one page at a time (tifffile's TiffWriter.write in a loop, or
        # imwrite(..., append=True)): each page is a series of its own, and the pages
        # together are the stack
        page_list = tif.pages
        n_frames, offset = len(page_list), None
    if offset is not None and native and page0.is_final:
        # uncompressed contiguous series (tifffile, ImageJ): map it whole
        if offset + n_frames * frame_bytes > size:
            n_ok = max(0, (size - offset) // frame_bytes)
            raise InputError(f"{path}: truncated TIFF: holds {n_ok} of {n_frames} frames")
        # the pixel data are complete; the page directories must be too (ImageJ
        # writes a single directory for stacks beyond 4 GB)
        try:
            n_pages = len(tif.pages)
        except Exception as exc:
            raise InputError(f"{path}: corrupt TIFF ({_short(exc)})") from None
        if log.messages:
            raise InputError(f"{path}: truncated or corrupt TIFF ({_tifffile_message(log)})")
        if n_pages != n_frames and not (series.kind == "imagej" and n_pages == 1):
            raise InputError(f"{path}: truncated or corrupt TIFF: {n_pages} page directories "
                             f"for {n_frames} frames")
        stack = _MappedStack(path, path, offset + np.arange(n_frames, dtype=np.int64)
                             * frame_bytes, frame_shape, dtype)
        stack._set_full_scale(_tiff_bits(page0))
        return stack
    try:
        pages = list(series.pages if page_list is None else page_list)
    except Exception as exc:
        raise InputError(f"{path}: corrupt TIFF ({_short(exc)})") from None
    if log.messages:
        raise InputError(f"{path}: truncated or corrupt TIFF ({_tifffile_message(log)})")
    if len(pages) != n_frames or any(p is None for p in pages):
        found = sum(p is not None for p in pages)
        raise InputError(f"{path}: truncated or corrupt TIFF: {found} readable pages "
                         f"of {n_frames}")
    offsets, uncompressed = [], True
    for k, p in enumerate(pages):
        ends = np.asarray(p.dataoffsets, np.int64) + np.asarray(p.databytecounts, np.int64)
        if len(ends) == 0 or ends.max() > size:
            raise InputError(f"{path}: truncated TIFF: page {k} of {n_frames} extends past "
                             f"the end of the file")
        if tuple(p.shape) != tuple(page0.shape):
            raise InputError(f"{path}: page {k} is {'x'.join(map(str, p.shape))}, "
                             f"page 0 is {'x'.join(map(str, page0.shape))}")
        if p.is_final and sum(p.databytecounts) >= frame_bytes:
            offsets.append(p.dataoffsets[0])
        else:
            uncompressed = False
    if uncompressed and native:
        stack = _MappedStack(path, path, np.asarray(offsets, np.int64), frame_shape, dtype)
    else:
        stack = _TiffPageStack(path, tif, pages, frame_shape, dtype)
    stack._set_full_scale(_tiff_bits(page0))
    return stack


def _one_series_per_page(tif, first) -> bool:
    """True when a TIFF's pages are each a series of one 2-D frame, all alike in shape
    and type (a stack written page by page), rather than one series of frames."""
    try:
        if len(tif.pages) < 2:
            return False
        return all(len(s.pages) == 1 and s.shape == first.shape and s.dtype == first.dtype
                   for s in tif.series) and len(tif.series) == len(tif.pages)
    except Exception:       # a corrupt directory: left to the checks that name it
        return False


def _tiff_bits(page) -> int | None:
    """Declared bit depth of a TIFF page (MaxSampleValue / BitsPerSample), else None."""
    for tag in ("MaxSampleValue", "SMaxSampleValue"):
        t = page.tags.get(tag)
        if t is not None:
            value = np.max(t.value)
            if 0 < value < 65535:
                return int(math.ceil(math.log2(float(value) + 1)))
    bps = page.bitspersample
    if 8 < bps < 16:
        return int(bps)
    return None


def _png_chunks(fh, f: Path, stop=(b"IEND",)):
    """The chunks of the PNG open in ``fh`` as ``(type, data)``, checksums verified, up to
    the first of type in ``stop`` (yielded with its data unread, ``None``).

    InputError for a file that is not a PNG, is truncated, or has a chunk whose checksum
    does not match (named by its type).
    """
    if fh.read(8) != _PNG_MAGIC:
        raise InputError(f"{f}: not a PNG file")
    while True:
        hdr = fh.read(8)
        if len(hdr) < 8:
            raise InputError(f"{f}: truncated PNG")
        length, ctype = struct.unpack(">I4s", hdr)
        if ctype in stop:
            yield ctype, None
            return
        data = fh.read(length)
        crc = fh.read(4)
        if len(data) < length or len(crc) < 4 or \
                zlib.crc32(ctype + data) != struct.unpack(">I", crc)[0]:
            raise InputError(f"{f}: corrupt PNG ({ctype.decode(errors='replace')} chunk)")
        yield ctype, data


def _png_header(f: Path) -> tuple[tuple[int, int], np.dtype, int | None]:
    """Shape, dtype and significant bits (sBIT) of a grayscale PNG, from its chunks.

    Read by hand because cv2 cannot read a PNG's header without decoding the
    whole image, and checking every file of a large folder must be cheap (the chunks
    before the image data only).
    """
    shape = dtype = sbit = None
    try:
        with open(f, "rb") as fh:
            for ctype, data in _png_chunks(fh, f, stop=(b"IDAT", b"IEND")):
                if ctype == b"IHDR":
                    w, h, depth, colour = struct.unpack(">IIBB", data[:10])
                    if colour != 0:
                        raise InputError(f"{f}: colour PNG (colour type {colour}); "
                                         "frames must be grayscale")
                    if depth not in (8, 16):
                        raise InputError(f"{f}: unsupported pixel type ({depth}-bit PNG; "
                                         "expected 8 or 16 bits)")
                    shape, dtype = (h, w), np.dtype(np.uint8 if depth == 8 else np.uint16)
                elif ctype == b"sBIT" and data:
                    sbit = data[0]
    except OSError as exc:
        raise InputError(f"{f}: cannot read ({exc.strerror})") from None
    if shape is None:
        raise InputError(f"{f}: corrupt PNG (no IHDR chunk)")
    return shape, dtype, sbit


def _tiff_file_header(f: Path) -> tuple[tuple[int, int], np.dtype, int | None]:
    import tifffile
    try:
        with tifffile.TiffFile(f) as tif:
            series = tif.series[0]
            page0 = tif.pages.first
            n, shape = _frame_geometry(f, tuple(series.shape), series.axes,
                                       page0.samplesperpixel, page0.photometric)
            dtype = _dtype_or_error(f, series.dtype)
            bits = _tiff_bits(page0)
            n_pages = len(tif.pages)
            ends = np.asarray(page0.dataoffsets) + np.asarray(page0.databytecounts)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"{f}: corrupt TIFF ({_short(exc)})") from None
    if n != 1 or n_pages != 1:
        raise InputError(f"{f}: holds {max(n, n_pages)} frames; a folder must hold one "
                         "frame per file")
    if len(ends) == 0 or ends.max() > f.stat().st_size:
        raise InputError(f"{f}: truncated TIFF")
    return shape, dtype, bits


def _open_folder(path: Path) -> FrameStack:
    files = sorted(f for f in path.iterdir()
                   if f.is_file() and not f.name.startswith(".")
                   and f.suffix.lower() in TIFF_SUFFIXES + PNG_SUFFIXES)
    if not files:
        raise InputError(f"{path}: folder holds no TIFF or PNG frames")
    first = None
    declared_bits = set()
    for f in files:
        if f.suffix.lower() in PNG_SUFFIXES:
            shape, dtype, bits = _png_header(f)
        else:
            shape, dtype, bits = _tiff_file_header(f)
        declared_bits.add(bits)
        if first is None:
            first = (f, shape, dtype)
        elif (shape, dtype) != first[1:]:
            raise InputError(f"{f}: frame is {dtype.name} {shape[0]}x{shape[1]}, but "
                             f"{first[0].name} is {first[2].name} {first[1][0]}x{first[1][1]}")
    stack = _FileStack(path, files, first[1], first[2])
    bits = declared_bits.pop() if len(declared_bits) == 1 else None
    stack._set_full_scale(bits)
    return stack


def _open_photron(header: Path) -> FrameStack:
    import pyMRAW
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cih = pyMRAW.get_cih(str(header))
    except Exception as exc:
        raise InputError(f"{header}: cannot read Photron header ({_short(exc)})") from None

    def get(key, kind):
        if key not in cih:
            raise InputError(f"{header}: Photron header lacks '{key}'")
        try:
            return kind(cih[key])
        except (TypeError, ValueError):
            raise InputError(f"{header}: Photron header: bad '{key}' {cih[key]!r}") from None

    if str(cih.get("File Format", "MRaw")).lower() != "mraw":
        raise InputError(f"{header}: Photron file format {cih.get('File Format')!r} is not "
                         "supported (expected MRaw)")
    if str(cih.get("Color Type", "Mono")).lower() != "mono":
        raise InputError(f"{header}: colour recording ({cih.get('Color Type')}); "
                         "frames must be grayscale")
    n_frames = get("Total Frame", int)
    h, w = get("Image Height", int), get("Image Width", int)
    bit = get("Color Bit", int)
    fps = float(cih["Record Rate(fps)"]) if "Record Rate(fps)" in cih else None
    effective = int(cih.get("EffectiveBit Depth", bit))
    side = str(cih.get("EffectiveBit Side", "Lower")).lower()
    if n_frames < 1 or h < 1 or w < 1:
        raise InputError(f"{header}: Photron header: {n_frames} frames of {h}x{w} px")
    mraw = header.with_suffix(".mraw")
    if not mraw.exists():
        raise InputError(f"{mraw}: no such file (the recording beside {header.name})")
    if bit in (8, 16):
        dtype = np.dtype(np.uint8 if bit == 8 else np.uint16)
        stack = _MappedStack(header, mraw, np.arange(n_frames, dtype=np.int64) * h * w * (bit // 8),
                             (h, w), dtype, fps)
        stack._set_full_scale(effective if side == "lower" and bit == 16 else 16)
        return stack
    if bit == 12:
        stack = _Mraw12Stack(header, mraw, n_frames, (h, w), fps)
        stack.full_scale = float(FULL_SCALE_12BIT)
        return stack
    raise InputError(f"{header}: unsupported pixel type ({bit}-bit MRAW; expected a grayscale "
                     "8, 12 or 16-bit recording)")
