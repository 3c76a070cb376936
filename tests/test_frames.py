"""Frame stack readers: round trips for every format and dtype, laziness, bad input."""

from __future__ import annotations

import mmap
import pickle
import struct
import zlib

import cv2
import numpy as np
import pyMRAW
import pytest
import tifffile

from photoimpact.errors import InputError
from photoimpact.frames import FrameStack, open_frames

N, H, W = 11, 24, 40


def make_frames(dtype, n=N, h=H, w=W, seed=0, high=None):
    rng = np.random.default_rng(seed)
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        return rng.random((n, h, w), dtype=np.float32)
    top = high if high is not None else np.iinfo(dtype).max
    return rng.integers(0, top + 1, (n, h, w)).astype(dtype)


def maps_file(arr: np.ndarray) -> bool:
    """True when ``arr`` is a view of a memory map (no copy of the file was made)."""
    base = arr
    while base is not None:
        if isinstance(base, mmap.mmap):
            return True
        base = getattr(base, "base", None) if not isinstance(base, memoryview) else base.obj
    return False


def one_line_error(path, exc_info):
    msg = str(exc_info.value)
    assert str(path) in msg, msg
    assert "\n" not in msg, msg
    return msg


# ---------------------------------------------------------------------------------------------
# multi-page TIFF


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_contiguous_tiff_round_trip_is_memory_mapped(tmp_path, dtype):
    data = make_frames(dtype)
    path = tmp_path / "stack.tif"
    tifffile.imwrite(path, data)
    with open_frames(path) as stack:
        assert isinstance(stack, FrameStack)
        assert (len(stack), stack.n_frames, stack.shape, stack.dtype) == (N, N, (H, W),
                                                                          np.dtype(dtype))
        assert stack.backend == "memmap"
        np.testing.assert_array_equal(stack[:], data)
        frame = stack[3]
        np.testing.assert_array_equal(frame, data[3])
        # a view of the file, not a copy, and read-only
        assert maps_file(frame) and maps_file(stack[2:9])
        assert not frame.flags.writeable


def test_tiff_written_page_by_page_maps_each_page(tmp_path):
    data = make_frames(np.uint16)
    path = tmp_path / "pages.tif"
    with tifffile.TiffWriter(path) as tw:
        for f in data:                         # an IFD between every two pages
            tw.write(f, metadata=None, contiguous=False)
    with open_frames(path) as stack:
        assert stack.backend == "memmap"
        np.testing.assert_array_equal(stack[:], data)
        np.testing.assert_array_equal(stack[[5, 0, 5]], data[[5, 0, 5]])
        assert maps_file(stack[4])


@pytest.mark.parametrize("how", ["writer loop", "append"])
def test_tiff_with_one_series_per_page_is_one_stack(tmp_path, how):
    """Frames written one at a time with tifffile's defaults (each page its own shaped
    series, as a lab's acquisition loop writes them) are one stack of all the pages."""
    data = make_frames(np.uint16)
    path = tmp_path / "loop.tif"
    if how == "writer loop":
        with tifffile.TiffWriter(path) as tw:
            for f in data:
                tw.write(f)
    else:
        for f in data:
            tifffile.imwrite(path, f, append=True)
    with tifffile.TiffFile(path) as tif:
        assert len(tif.series) == len(data)         # what makes it a case of its own
    with open_frames(path) as stack:
        assert len(stack) == len(data)
        np.testing.assert_array_equal(stack[:], data)
        np.testing.assert_array_equal(stack[[5, 0, 5]], data[[5, 0, 5]])


def test_imagej_tiff_is_memory_mapped(tmp_path):
    data = make_frames(np.uint16)
    path = tmp_path / "ij.tif"
    tifffile.imwrite(path, data, imagej=True)
    with open_frames(path) as stack:
        assert stack.backend == "memmap"
        np.testing.assert_array_equal(stack[:], data)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_compressed_tiff_is_decoded_page_by_page(tmp_path, dtype, monkeypatch):
    data = make_frames(dtype)
    path = tmp_path / "zlib.tif"
    tifffile.imwrite(path, data, compression="zlib")
    decoded = []
    real = tifffile.TiffPage.asarray

    def counting(self, *args, **kwargs):
        decoded.append(self.index)
        return real(self, *args, **kwargs)

    with open_frames(path) as stack:
        assert stack.backend == "pages"
        monkeypatch.setattr(tifffile.TiffPage, "asarray", counting)
        np.testing.assert_array_equal(stack[7], data[7])
        assert decoded == [7]                   # one page read for one frame
        monkeypatch.setattr(tifffile.TiffPage, "asarray", real)
        np.testing.assert_array_equal(stack[:], data)
        assert stack[0].dtype == np.dtype(dtype)


@pytest.mark.parametrize("compression", ["lzw", "zstd"])
def test_tiffs_compressed_as_other_programs_write_them(tmp_path, compression):
    """LZW (PIL, GIMP, Photoshop) and zstd need the imagecodecs package, a dependency."""
    data = make_frames(np.uint16)
    path = tmp_path / f"{compression}.tif"
    tifffile.imwrite(path, data, compression=compression)
    with open_frames(path) as stack:
        np.testing.assert_array_equal(stack[:], data)


def test_big_endian_tiff_reads_in_native_byte_order(tmp_path):
    data = make_frames(np.uint16)
    path = tmp_path / "be.tif"
    tifffile.imwrite(path, data, byteorder=">")
    with open_frames(path) as stack:
        out = stack[:]
        assert out.dtype == np.dtype(np.uint16) and out.dtype.isnative
        np.testing.assert_array_equal(out, data)


def test_full_scale_from_dtype_tag_and_data(tmp_path):
    cases = {
        "u8.tif": (make_frames(np.uint8), {}, 255.0),
        "u12.tif": (make_frames(np.uint16, high=4095), {}, 4095.0),
        "u16.tif": (make_frames(np.uint16), {}, 65535.0),
        "f32.tif": (make_frames(np.float32), {}, 1.0),
        # 10-bit data declared by the MaxSampleValue tag (281)
        "u10.tif": (make_frames(np.uint16, high=1023), {"extratags": [(281, "H", 1, 1023,
                                                                         False)]}, 1023.0),
    }
    for name, (data, kwargs, full_scale) in cases.items():
        tifffile.imwrite(tmp_path / name, data, **kwargs)
        with open_frames(tmp_path / name) as stack:
            assert stack.full_scale == full_scale, name
    # data above 12 bits in only one frame late in the stack still mean 16 bits
    data = make_frames(np.uint16, high=4095, n=40)
    data[-1, 0, 0] = 40000
    tifffile.imwrite(tmp_path / "late.tif", data)
    assert open_frames(tmp_path / "late.tif").full_scale == 65535.0


# ---------------------------------------------------------------------------------------------
# folders


def _png_with_sbit(path, frame, bits):
    """Write a 16-bit PNG and add an sBIT chunk (significant bits) after IHDR."""
    cv2.imwrite(str(path), frame)
    raw = path.read_bytes()
    ihdr_end = 8 + 8 + 13 + 4
    chunk = struct.pack(">I4sB", 1, b"sBIT", bits)
    chunk += struct.pack(">I", zlib.crc32(b"sBIT" + bytes([bits])))
    path.write_bytes(raw[:ihdr_end] + chunk + raw[ihdr_end:])


@pytest.mark.parametrize("dtype,ext", [(np.uint8, "png"), (np.uint16, "png"),
                                       (np.uint16, "tif"), (np.float32, "tif")])
def test_folder_round_trip_in_sorted_name_order(tmp_path, dtype, ext):
    data = make_frames(dtype, n=6)
    order = [3, 0, 5, 1, 4, 2]                  # written out of order
    for k in order:
        name = tmp_path / f"frame_{k:04d}.{ext}"
        if ext == "png":
            assert cv2.imwrite(str(name), data[k])
        else:
            tifffile.imwrite(name, data[k])
    (tmp_path / "notes.txt").write_text("not a frame")
    with open_frames(tmp_path) as stack:
        assert stack.backend == "files"
        assert (stack.n_frames, stack.shape, stack.dtype) == (6, (H, W), np.dtype(dtype))
        np.testing.assert_array_equal(stack[:], data)
        np.testing.assert_array_equal(stack[-1], data[5])


def test_png_folder_full_scale_from_sbit(tmp_path):
    data = make_frames(np.uint16, n=3, high=1023)
    for k, f in enumerate(data):
        _png_with_sbit(tmp_path / f"f{k}.png", f, 10)
    with open_frames(tmp_path) as stack:
        assert stack.full_scale == 1023.0
        np.testing.assert_array_equal(stack[:], data)


# ---------------------------------------------------------------------------------------------
# Photron


@pytest.mark.parametrize("bits", [8, 16])
def test_mraw_round_trip(tmp_path, bits):
    dtype = np.uint8 if bits == 8 else np.uint16
    data = make_frames(dtype, high=255 if bits == 8 else 4095)
    mraw, cih = pyMRAW.save_mraw(data, str(tmp_path / "rec" / "rec.cih"), bit_depth=bits,
                                 info_dict={"Record Rate(fps)": 40000})
    for path in (cih, mraw):                    # the header or the raw file
        with open_frames(path) as stack:
            assert stack.backend == "memmap"
            assert stack.fps == 40000.0
            assert stack.full_scale == (255.0 if bits == 8 else 4095.0)
            np.testing.assert_array_equal(stack[:], data)
            assert maps_file(stack[1])


def test_mraw_data_above_declared_depth_overrules_header(tmp_path):
    data = make_frames(np.uint16)               # pyMRAW declares 12 effective bits
    _, cih = pyMRAW.save_mraw(data, str(tmp_path / "rec.cih"), bit_depth=16)
    assert open_frames(cih).full_scale == 65535.0


def _pack12(frames: np.ndarray) -> bytes:
    flat = frames.astype(np.uint16).reshape(-1, 2)
    a, b = flat[:, 0], flat[:, 1]
    out = np.empty((flat.shape[0], 3), np.uint8)
    out[:, 0] = a >> 4
    out[:, 1] = ((a & 0x0F) << 4) | (b >> 8)
    out[:, 2] = b & 0xFF
    return out.tobytes()


def test_packed_12bit_mraw_round_trip(tmp_path):
    data = make_frames(np.uint16, high=4095)
    _, cih = pyMRAW.save_mraw(data, str(tmp_path / "rec.cih"), bit_depth=16)
    text = open(cih).read().replace("Color Bit : 16", "Color Bit : 12")
    open(cih, "w").write(text)
    (tmp_path / "rec.mraw").write_bytes(_pack12(data))
    reference, _ = pyMRAW.load_video(cih)       # pyMRAW's own (whole-file) reader
    np.testing.assert_array_equal(reference, data)
    with open_frames(cih) as stack:
        assert stack.backend == "mraw12"
        assert (stack.dtype, stack.full_scale) == (np.dtype(np.uint16), 4095.0)
        np.testing.assert_array_equal(stack[:], data)
        np.testing.assert_array_equal(stack[4], data[4])
        got = np.concatenate([c for _, c in stack.chunks(3)])
        np.testing.assert_array_equal(got, data)
        # rows asked for: those rows' packed bytes alone, unpacked into the buffer
        buf = np.full((6, H, W), 7, np.uint16)
        got = stack.read_rows(2, 7, slice(1, 4), buf)
        assert got.shape == (5, H, W) and np.shares_memory(got, buf)
        np.testing.assert_array_equal(got[:, 1:4], data[2:7, 1:4])
        assert (got[:, :1] == 7).all() and (got[:, 4:] == 7).all() and (buf[5] == 7).all()


def test_packed_12bit_mraw_of_odd_width_reads_whole_frames(tmp_path):
    """A row of an odd width ends inside a 3-byte pair: rows asked for come as whole
    frames, unpacked, and the packed map's pages are released."""
    data = make_frames(np.uint16, h=H, w=W + 1, high=4095)
    _, cih = pyMRAW.save_mraw(data, str(tmp_path / "rec.cih"), bit_depth=16)
    text = open(cih).read().replace("Color Bit : 16", "Color Bit : 12")
    open(cih, "w").write(text)
    (tmp_path / "rec.mraw").write_bytes(_pack12(data))
    with open_frames(cih) as stack:
        assert stack.backend == "mraw12" and stack.shape == (H, W + 1)
        released = []
        stack._mapped._release = lambda i, j: released.append((i, j))
        got = stack.read_rows(2, 7, slice(1, 4), np.empty((5, H, W + 1), np.uint16))
        np.testing.assert_array_equal(got, data[2:7])
        assert released == [(2, 7)]


# ---------------------------------------------------------------------------------------------
# access


@pytest.fixture(params=["memmap", "pages", "files"])
def any_stack(request, tmp_path):
    data = make_frames(np.uint16, n=13)
    if request.param == "memmap":
        tifffile.imwrite(tmp_path / "s.tif", data)
        path = tmp_path / "s.tif"
    elif request.param == "pages":
        tifffile.imwrite(tmp_path / "s.tif", data, compression="zlib")
        path = tmp_path / "s.tif"
    else:
        for k, f in enumerate(data):
            tifffile.imwrite(tmp_path / f"{k:03d}.tif", f)
        path = tmp_path
    stack = open_frames(path)
    assert stack.backend == request.param
    yield stack, data
    stack.close()


@pytest.mark.parametrize("size", [1, 4, 13, 20])
def test_chunks_cover_the_stack_exactly(any_stack, size):
    stack, data = any_stack
    starts, parts = [], []
    for start, chunk in stack.chunks(size):
        assert chunk.shape[1:] == (H, W) and 1 <= len(chunk) <= size
        starts.append(start)
        parts.append(np.array(chunk))
    assert starts == list(range(0, 13, size))
    np.testing.assert_array_equal(np.concatenate(parts), data)
    # a sub-range
    got = list(stack.chunks(5, start=2, stop=11))
    assert [s for s, _ in got] == [2, 7]
    np.testing.assert_array_equal(np.concatenate([c for _, c in got]), data[2:11])


def test_chunks_stay_valid_after_their_pages_are_released(any_stack):
    stack, data = any_stack
    kept = [(s, c) for s, c in stack.chunks(4)]     # each chunk released after the next
    for s, c in kept:
        np.testing.assert_array_equal(c, data[s:s + len(c)])


def test_indexing(any_stack):
    stack, data = any_stack
    np.testing.assert_array_equal(stack[-2], data[-2])
    np.testing.assert_array_equal(stack[1:12:3], data[1:12:3])
    np.testing.assert_array_equal(stack[[4, 2, -1]], data[[4, 2, -1]])
    mask = np.zeros(13, bool)
    mask[[0, 7]] = True
    np.testing.assert_array_equal(stack[mask], data[mask])
    assert stack[5:5].shape == (0, H, W)
    np.testing.assert_array_equal(np.array(list(stack)), data)
    with pytest.raises(IndexError):
        stack[13]
    with pytest.raises(IndexError):
        stack[[0, 13]]


def test_read_rows_gives_the_rows_asked_for(any_stack):
    """A memory-mapped stack reads the rows alone into the buffer; the others return
    whole frames."""
    stack, data = any_stack
    buf = np.full((8, H, W), 7, stack.dtype)
    got = stack.read_rows(3, 9, slice(2, 5), buf)
    assert got.shape == (6, H, W)
    np.testing.assert_array_equal(got[:, 2:5], data[3:9, 2:5])
    if stack.backend == "memmap":
        assert np.shares_memory(got, buf)
        assert (got[:, :2] == 7).all() and (got[:, 5:] == 7).all()   # nothing else read
        assert (buf[6:] == 7).all()
    else:
        np.testing.assert_array_equal(got, data[3:9])


def test_pickle_reopens_by_path(any_stack):
    stack, data = any_stack
    again = pickle.loads(pickle.dumps(stack))
    assert again.path == stack.path and again.backend == stack.backend
    np.testing.assert_array_equal(again[6], data[6])
    again.close()


def test_closed_stack_refuses_reads_but_old_arrays_stay(tmp_path):
    data = make_frames(np.uint16)
    tifffile.imwrite(tmp_path / "s.tif", data)
    stack = open_frames(tmp_path / "s.tif")
    frame = stack[2]
    stack.close()
    np.testing.assert_array_equal(frame, data[2])
    with pytest.raises(ValueError):
        stack[0]


# ---------------------------------------------------------------------------------------------
# bad input: one line naming the file


def test_missing_path(tmp_path):
    path = tmp_path / "nope.tif"
    with pytest.raises(InputError) as e:
        open_frames(path)
    assert "no such" in one_line_error(path, e)


def test_not_a_stack(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    fake = tmp_path / "fake.tif"
    fake.write_bytes(b"\x00" * 1000)
    png = tmp_path / "one.png"
    cv2.imwrite(str(png), make_frames(np.uint8)[0])
    for path, words in ((text, "not a frame stack"), (fake, "not a TIFF"),
                        (png, "single PNG")):
        with pytest.raises(InputError) as e:
            open_frames(path)
        assert words in one_line_error(path, e)


@pytest.mark.parametrize("layout", ["contiguous", "pages", "zlib"])
@pytest.mark.parametrize("keep", [0.3, 0.7, 0.97])
def test_truncated_tiff(tmp_path, layout, keep):
    data = make_frames(np.uint16, n=20)
    path = tmp_path / "cut.tif"
    if layout == "pages":
        with tifffile.TiffWriter(path) as tw:
            for f in data:
                tw.write(f, metadata=None, contiguous=False)
    else:
        tifffile.imwrite(path, data, compression="zlib" if layout == "zlib" else None)
    raw = path.read_bytes()
    path.write_bytes(raw[:int(len(raw) * keep)])
    with pytest.raises(InputError) as e:
        open_frames(path)
    assert "truncated" in one_line_error(path, e)


def test_corrupt_compressed_page(tmp_path):
    data = make_frames(np.uint16)
    path = tmp_path / "bad.tif"
    tifffile.imwrite(path, data, compression="zlib")
    with tifffile.TiffFile(path) as tif:
        off = tif.pages[5].dataoffsets[0]
    raw = bytearray(path.read_bytes())
    raw[off:off + 64] = b"\xff" * 64
    path.write_bytes(bytes(raw))
    with pytest.raises(InputError) as e:     # when the bit-depth probe or a read meets it
        open_frames(path)[:]
    assert "page 5 is corrupt" in one_line_error(path, e)


def test_folder_with_frames_of_different_sizes(tmp_path):
    for k in range(3):
        tifffile.imwrite(tmp_path / f"f{k}.tif", make_frames(np.uint16, n=1, w=W + (k == 2))[0])
    with pytest.raises(InputError) as e:
        open_frames(tmp_path)
    msg = one_line_error(tmp_path / "f2.tif", e)
    assert f"{H}x{W + 1}" in msg and f"{H}x{W}" in msg
    png = tmp_path / "png"
    png.mkdir()
    cv2.imwrite(str(png / "a.png"), make_frames(np.uint8, n=1)[0])
    cv2.imwrite(str(png / "b.png"), make_frames(np.uint16, n=1)[0])
    with pytest.raises(InputError) as e:
        open_frames(png)
    one_line_error(png / "b.png", e)


def test_colour_frames(tmp_path):
    rgb = (np.random.default_rng(0).random((4, H, W, 3)) * 255).astype(np.uint8)
    path = tmp_path / "rgb.tif"
    tifffile.imwrite(path, rgb, photometric="rgb")
    with pytest.raises(InputError) as e:
        open_frames(path)
    assert "colour" in one_line_error(path, e)
    folder = tmp_path / "png"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), rgb[0])
    with pytest.raises(InputError) as e:
        open_frames(folder)
    assert "colour" in one_line_error(folder / "a.png", e)


def test_empty_folder(tmp_path):
    (tmp_path / "readme.txt").write_text("no frames here")
    with pytest.raises(InputError) as e:
        open_frames(tmp_path)
    assert "no TIFF or PNG" in one_line_error(tmp_path, e)


@pytest.mark.parametrize("dtype", [np.int16, np.float64, np.uint32])
def test_unsupported_dtype(tmp_path, dtype):
    path = tmp_path / "odd.tif"
    tifffile.imwrite(path, np.zeros((3, H, W), dtype), photometric="minisblack")
    with pytest.raises(InputError) as e:
        open_frames(path)
    assert "unsupported pixel type" in one_line_error(path, e)


def test_bad_photron_recordings(tmp_path):
    data = make_frames(np.uint16, high=4095)
    mraw, cih = pyMRAW.save_mraw(data, str(tmp_path / "rec.cih"), bit_depth=16)
    raw = open(mraw, "rb").read()
    open(mraw, "wb").write(raw[:len(raw) // 2])
    with pytest.raises(InputError) as e:
        open_frames(cih)
    assert "truncated" in one_line_error(mraw, e)
    (tmp_path / "lonely.mraw").write_bytes(raw)
    with pytest.raises(InputError) as e:
        open_frames(tmp_path / "lonely.mraw")
    one_line_error(tmp_path / "lonely.mraw", e)
    open(mraw, "wb").write(raw)
    text = open(cih).read()
    open(cih, "w").write(text.replace("Color Type : Mono", "Color Type : Color"))
    with pytest.raises(InputError) as e:
        open_frames(cih)
    assert "colour" in one_line_error(cih, e)


def test_damaged_png_frame_is_one_line_and_libpng_stays_quiet(tmp_path, capfd):
    """A PNG whose data were damaged (a checksum that does not match) is named in one
    InputError; libpng, which used to print its own line on stderr, is never reached."""
    data = make_frames(np.uint16)[:3]
    for k, f in enumerate(data):
        cv2.imwrite(str(tmp_path / f"f{k:03d}.png"), f)
    raw = bytearray((tmp_path / "f002.png").read_bytes())
    at = raw.index(b"IDAT") + 40
    raw[at] ^= 0xFF
    (tmp_path / "f002.png").write_bytes(bytes(raw))
    with pytest.raises(InputError, match=r"f002\.png: corrupt PNG \(IDAT chunk\)"):
        with open_frames(tmp_path) as stack:      # (opening reads the last frame's data)
            stack[2]
    assert capfd.readouterr().err == ""
