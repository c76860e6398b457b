"""The reader thread's PNG decoding (dynslam.io.png): the same pixels as OpenCV's, or OpenCV itself.

The fast path inflates with libdeflate and undoes the scanline filters itself; it must give
exactly what cv2.imdecode gives (the frames' bits are compared by the --resume tests and every
benchmark), on real TUM frames and on PNGs built here with every filter type.
"""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from dynslam.io import png
from dynslam.io.tum import read_depth, read_rgb


@pytest.fixture
def deflate_installed():
    """The fast path needs the deflate package, a dependency of dynslam: without it these tests
    skip with the reason, and fail under CI (where it must have been installed)."""
    from conftest import fail_or_skip

    if not png.available():
        fail_or_skip("the deflate package is not installed (a dependency of dynslam: pip install -e .)")


needs_deflate = pytest.mark.usefixtures("deflate_installed")

RGB = cv2.IMREAD_COLOR_RGB | cv2.IMREAD_IGNORE_ORIENTATION


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _paeth(a, b, c):
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def _filtered(rows: np.ndarray, bpp: int, kinds) -> bytes:
    """Scanlines of ``rows`` (H x rowbytes uint8) filtered with the given filter type per row
    (PNG specification 9.2), written independently of the decoder: the encoder's direction."""
    out = []
    prev = np.zeros(rows.shape[1], np.int32)
    for row, kind in zip(rows.astype(np.int32), kinds):
        left = np.concatenate([np.zeros(bpp, np.int32), row[:-bpp]])[:row.size]
        upleft = np.concatenate([np.zeros(bpp, np.int32), prev[:-bpp]])[:row.size]
        pred = [0, left, prev, (left + prev) // 2, _paeth(left, prev, upleft)][kind]
        out.append(bytes([kind]) + ((row - pred) % 256).astype(np.uint8).tobytes())
        prev = row
    return b"".join(out)


def _png(img: np.ndarray, kinds, extra: bytes = b"", interlace: int = 0, idat_split: int = 0) -> np.ndarray:
    """PNG file bytes of ``img`` (HxW uint8/uint16 grey or HxWx3 uint8 RGB) with the given row filters."""
    h, w = img.shape[:2]
    depth = 16 if img.dtype == np.uint16 else 8
    colour = 2 if img.ndim == 3 else 0
    rows = img.astype(">u2").view(np.uint8) if depth == 16 else img
    rows = rows.reshape(h, -1)
    bpp = (3 if colour == 2 else 1) * depth // 8
    stream = zlib.compress(_filtered(rows, bpp, kinds), 6)
    parts = [stream] if not idat_split else [stream[i:i + idat_split] for i in range(0, len(stream), idat_split)]
    data = (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, interlace))
            + extra + b"".join(_chunk(b"IDAT", p) for p in parts) + _chunk(b"IEND", b""))
    return np.frombuffer(data, np.uint8)


def _images(rng):
    """Grey 8 / grey 16 / RGB images of awkward sizes (1 pixel, narrower than a pixel's bytes, odd)."""
    for h, w in ((1, 1), (2, 1), (3, 2), (7, 13), (32, 41)):
        yield rng.integers(0, 256, (h, w), dtype=np.uint8)
        yield rng.integers(0, 65536, (h, w), dtype=np.uint16)
        yield rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        # smooth images make the predictors' ties (Paeth's a / b / c order) frequent
        ramp = (np.add.outer(np.arange(h), np.arange(w)) * 3 % 256).astype(np.uint8)
        yield np.dstack([ramp, ramp, 255 - ramp])
        yield (ramp.astype(np.uint16) * 257)


@needs_deflate
def test_every_filter_type_gives_opencvs_pixels(rng):
    for img in _images(rng):
        h = img.shape[0]
        for kinds in ([0] * h, [1] * h, [2] * h, [3] * h, [4] * h, list(rng.integers(0, 5, h))):
            buf = _png(img, kinds, idat_split=7)
            flags = RGB if img.ndim == 3 else cv2.IMREAD_UNCHANGED
            ref = cv2.imdecode(buf, flags)
            got = png.decode(buf, rgb=True)
            assert got is not None and got.dtype == ref.dtype and got.shape == ref.shape
            assert np.array_equal(got, ref), (img.shape, img.dtype, kinds)
            assert np.array_equal(ref.reshape(img.shape), img)  # the test's encoder is right too


@needs_deflate
def test_real_frames_identical_to_opencv(shared):
    seq = shared("rgbd_dataset_freiburg1_rpy")
    for name in ("rgb", "depth"):
        files = sorted((seq / name).glob("*.png"))
        for path in files[:: max(1, len(files) // 12)]:
            buf = np.fromfile(path, np.uint8)
            ref = cv2.imdecode(buf, RGB if name == "rgb" else cv2.IMREAD_UNCHANGED)
            got = png.decode(buf, rgb=True)
            assert got is not None and got.dtype == ref.dtype and np.array_equal(got, ref), path


@needs_deflate
def test_written_by_opencv_identical(rng, tmp_path):
    img = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    depth = rng.integers(0, 40000, (48, 64), dtype=np.uint16)
    for level in (0, 1, 9):
        for strategy in (cv2.IMWRITE_PNG_STRATEGY_DEFAULT, cv2.IMWRITE_PNG_STRATEGY_FILTERED,
                         cv2.IMWRITE_PNG_STRATEGY_RLE):
            params = [cv2.IMWRITE_PNG_COMPRESSION, level, cv2.IMWRITE_PNG_STRATEGY, strategy]
            for a, flags in ((img, RGB), (depth, cv2.IMREAD_UNCHANGED)):
                ok, buf = cv2.imencode(".png", a[..., ::-1] if a.ndim == 3 else a, params)
                assert ok
                assert np.array_equal(png.decode(buf, rgb=True), cv2.imdecode(buf, flags))


@needs_deflate
def test_what_it_leaves_to_opencv(rng):
    img = rng.integers(0, 256, (5, 6, 3), dtype=np.uint8)
    grey = rng.integers(0, 65536, (5, 6), dtype=np.uint16)
    good = _png(img, [1] * 5)
    assert png.decode(good, rgb=True) is not None
    assert png.decode(good, rgb=False) is None  # BGR wanted (IMREAD_UNCHANGED): OpenCV's order
    assert png.decode(_png(img, [1] * 5, interlace=1), rgb=True) is None
    for kind in (b"tRNS", b"gAMA", b"sRGB", b"iCCP", b"eXIf", b"acTL", b"sBIT"):
        assert png.decode(_png(grey, [0] * 5, extra=_chunk(kind, b"\x00\x01")), rgb=True) is None, kind
    assert png.decode(_png(grey, [0] * 5, extra=_chunk(b"tEXt", b"Software\x00x")), rgb=True) is not None
    # an unknown filter type (5), a stream one byte short, a stream with a bad checksum
    data = zlib.compress(_filtered(grey.astype(">u2").view(np.uint8).reshape(5, -1), 2, [0] * 5))
    ihdr = _chunk(b"IHDR", struct.pack(">IIBBBBB", 6, 5, 16, 0, 0, 0, 0))
    bad_kind = bytearray(zlib.decompress(data))
    bad_kind[13 * 2] = 5
    short = zlib.compress(zlib.decompress(data)[:-1])
    bad_sum = data[:-1] + bytes([data[-1] ^ 1])
    for stream in (zlib.compress(bytes(bad_kind)), short, bad_sum, data[:-6]):
        buf = np.frombuffer(b"\x89PNG\r\n\x1a\n" + ihdr + _chunk(b"IDAT", stream) + _chunk(b"IEND", b""), np.uint8)
        assert png.decode(buf, rgb=True) is None


def test_readers_same_with_and_without_the_fast_path(shared, monkeypatch):
    seq = shared("rgbd_dataset_freiburg1_rpy")
    rgb = sorted((seq / "rgb").glob("*.png"))[7]
    depth = sorted((seq / "depth").glob("*.png"))[7]
    fast = read_rgb(str(rgb)), read_depth(str(depth), 5000.0, valid_range=(0.3, 4.0))
    monkeypatch.setattr(png, "_deflate", None)
    assert png.decode(np.fromfile(rgb, np.uint8), rgb=True) is None
    slow = read_rgb(str(rgb)), read_depth(str(depth), 5000.0, valid_range=(0.3, 4.0))
    for a, b in zip(fast, slow):
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
