"""A faster decoder for the PNG layouts RGB-D sequences use: 8-bit RGB, 8-bit and 16-bit grey.

Decoding a 640x480 frame with OpenCV (libpng over zlib 1.2) is 80-85 % zlib inflate. Here the
IDAT stream is inflated with libdeflate (the ``deflate`` package, 2-2.5x faster than zlib on these
images) and the scanline filters are undone by a compiled loop (PNG specification, ISO/IEC 15948,
section 9). The pixels are the same bits libpng gives: the decoding is fully specified (tests
compare every frame of TUM and synthetic sequences against OpenCV).

Only the plain case is handled: bit depth 8 colour type 2, bit depth 8 or 16 colour type 0,
no interlacing, and no chunk that could change what OpenCV returns (transparency, gamma, colour
profiles, EXIF orientation, animation, palettes). For anything else, and whenever the stream is
not exactly one image's worth of data, ``decode`` returns None and the caller decodes with
OpenCV as before, so damaged files get the same errors. Without the ``deflate`` package installed
it always returns None.
"""

from __future__ import annotations

import struct
import threading

import numpy as np

from dynslam.jit import LazyKernel

__all__ = ["available", "decode"]

try:  # optional: the decoder falls back to OpenCV without it
    import deflate as _deflate
except ImportError:  # pragma: no cover - deflate is a dependency
    _deflate = None

# Chunks that say nothing about the pixels (text, time, physical pixel size): with any other
# ancillary chunk the file goes to OpenCV.
_INERT = frozenset((b"tEXt", b"zTXt", b"iTXt", b"tIME", b"pHYs"))
_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def available() -> bool:
    """True when the fast path can run (the ``deflate`` package is installed)."""
    return _deflate is not None


def _unfilter(data, height, rowbytes, bpp, out):
    """Undo the per-scanline filters of ``data`` (height rows of 1 filter byte + rowbytes) into
    ``out`` (height x rowbytes uint8); returns 0, or 1 + the row of an unknown filter type.

    a, b, c = the reconstructed byte bpp to the left, above, above-left (0 outside the image).
    Sub runs one channel at a time so that its running sum stays in a register.
    """
    stride = rowbytes + 1
    for y in range(height):
        base = y * stride + 1
        kind = data[base - 1]
        row = out[y]
        if kind == 2 and y == 0:
            kind = 0  # Up on the first row: nothing above
        if kind == 4 and y == 0:
            kind = 1  # Paeth on the first row: b = c = 0, so the prediction is a (Sub)
        if kind == 0:
            for x in range(rowbytes):
                row[x] = data[base + x]
        elif kind == 1:  # Sub: + a
            for k in range(min(bpp, rowbytes)):
                a = 0
                for x in range(k, rowbytes, bpp):
                    a = (data[base + x] + a) & 0xFF
                    row[x] = a
        elif kind == 2:  # Up: + b
            up = out[y - 1]
            for x in range(rowbytes):
                row[x] = (data[base + x] + up[x]) & 0xFF
        elif kind == 3:  # Average: + floor((a + b) / 2)
            for x in range(rowbytes):
                a = np.int32(row[x - bpp]) if x >= bpp else np.int32(0)
                b = np.int32(out[y - 1, x]) if y > 0 else np.int32(0)
                row[x] = (np.int32(data[base + x]) + ((a + b) >> 1)) & 0xFF
        elif kind == 4:  # Paeth: + whichever of a, b, c is nearest p = a + b - c (ties: a, then b)
            up = out[y - 1]
            for x in range(min(bpp, rowbytes)):  # a = c = 0: the prediction is b
                row[x] = (data[base + x] + up[x]) & 0xFF
            for x in range(bpp, rowbytes):
                a = np.int32(row[x - bpp])
                b = np.int32(up[x])
                c = np.int32(up[x - bpp])
                pa = abs(b - c)
                pb = abs(a - c)
                pc = abs(a + b - 2 * c)
                if pa <= pb and pa <= pc:
                    pred = a
                elif pb <= pc:
                    pred = b
                else:
                    pred = c
                row[x] = (np.int32(data[base + x]) + pred) & 0xFF
        else:
            return y + 1
    return 0


_UNFILTER = LazyKernel(_unfilter, boundscheck=False)


def _layout(buf) -> tuple[int, int, int, int, list] | None:
    """(width, height, bit depth, colour type, IDAT payloads) of a plain PNG, else None."""
    data = memoryview(buf)
    n = len(data)
    if n < 33 or bytes(data[:8]) != _SIGNATURE or bytes(data[12:16]) != b"IHDR":
        return None
    width, height, depth, colour, compression, filtering, interlace = struct.unpack_from(">IIBBBBB", data, 16)
    if compression or filtering or interlace or width == 0 or height == 0:
        return None
    if not ((colour == 2 and depth == 8) or (colour == 0 and depth in (8, 16))):
        return None
    pos, idat = 33, []
    while pos + 12 <= n:
        (length,) = struct.unpack_from(">I", data, pos)
        kind = bytes(data[pos + 4:pos + 8])
        if pos + 12 + length > n:
            return None
        if kind == b"IDAT":
            idat.append(data[pos + 8:pos + 8 + length])
        elif kind == b"IEND":
            return (width, height, depth, colour, idat) if idat else None
        elif kind not in _INERT:
            return None
        pos += 12 + length
    return None


_LOCAL = threading.local()


def _joined(parts) -> memoryview:
    """The IDAT payloads back to back, in a buffer the calling thread keeps for the next image
    (a fresh 0.4 MB copy per frame costs more in page faults than the copy itself)."""
    total = sum(len(p) for p in parts)
    buf = getattr(_LOCAL, "buf", None)
    if buf is None or len(buf) < total:
        buf = _LOCAL.buf = bytearray(total + total // 4)
    view, pos = memoryview(buf), 0
    for p in parts:
        view[pos:pos + len(p)] = p
        pos += len(p)
    return view[:total]


def decode(buf, rgb: bool = False) -> np.ndarray | None:
    """The image of PNG bytes ``buf`` as OpenCV's imdecode gives it: a grey image as with
    IMREAD_UNCHANGED (HxW uint8 / uint16, native byte order) and, with ``rgb``, an 8-bit RGB image
    as with IMREAD_COLOR_RGB (HxWx3 uint8 in RGB order). None when the file is not one of these
    plain layouts (without ``rgb``: not grey) or its data does not decode to exactly one image;
    the caller then uses OpenCV. The chunks' CRCs are not checked here (dynslam.io.tum does that
    before)."""
    if _deflate is None:
        return None
    layout = _layout(buf)
    if layout is None:
        return None
    width, height, depth, colour, idat = layout
    if colour == 2 and not rgb:
        return None
    bpp = (3 if colour == 2 else 1) * depth // 8
    rowbytes = width * bpp
    size = height * (rowbytes + 1)
    stream = idat[0] if len(idat) == 1 else _joined(idat)
    try:
        raw = _deflate.zlib_decompress(stream, size)
    except (_deflate.DeflateError, ValueError, MemoryError):
        return None
    if len(raw) != size:
        return None
    if depth == 16:
        out = np.empty((height, width), np.uint16)
        rows = out.view(np.uint8).reshape(height, rowbytes)
    else:
        out = np.empty((height, width, 3) if colour == 2 else (height, width), np.uint8)
        rows = out.reshape(height, rowbytes)
    if _UNFILTER(np.frombuffer(raw, np.uint8), height, rowbytes, bpp, rows) != 0:
        return None
    if depth == 16 and np.little_endian:
        out.byteswap(inplace=True)  # PNG stores 16-bit samples big-endian
    return out
