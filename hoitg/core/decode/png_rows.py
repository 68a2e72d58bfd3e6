"""Some rows of a PNG mask, without decoding the rest: a large photo is worked at 1/2-1/8 of its size
(``hoitg.core.decode.work_scale``), and its masks are then read only at the rows that reduction samples.

A PNG's pixels are one zlib stream of rows, each with its own filter. The stream is inflated whole (zlib-ng
where installed: 7 ms for a 12 MP mask, against 19 ms for the standard library's zlib and 43 ms for OpenCV's
whole decode), then only the rows asked for are unfiltered. That works for rows filtered with None or Sub,
which depend on nothing above them: what OpenCV writes (Sub on every row) and the real photos' masks here.
Anything else (Up, Average or Paeth rows, palettes, 1/2/4/16-bit samples, interlacing, a stream whose size
or checksums do not add up) answers None, and the caller decodes the file in full as before: the same
pixels, only slower."""
from __future__ import annotations

import struct
import zlib

import numpy as np

try:  # zlib-ng: the same streams, inflated 2-3x faster
    from zlib_ng import zlib_ng as _inflater
except ImportError:  # pragma: no cover - the locks install it; the standard library's is the fallback
    _inflater = zlib

_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}  # colour type -> samples a pixel: gray, RGB, gray+alpha, RGBA
_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class PngRows:
    """An 8-bit PNG's filtered rows (inflated, not yet unfiltered): ``rows(indices)`` gives the brightest
    colour channel (alpha ignored) of those rows, as ``hoitg.core.decode.image.brightest_channel`` gives
    it of OpenCV's decode."""

    def __init__(self, raw: np.ndarray, width: int, height: int, channels: int):
        self.raw, self.width, self.height, self.channels = raw, width, height, channels

    @classmethod
    def open(cls, data: bytes) -> "PngRows | None":
        """The file's rows, or None where this reader does not apply (see the module's docstring)."""
        if data[:8] != _SIGNATURE:
            return None
        ihdr, idat, pos = None, [], 8
        try:
            while pos + 12 <= len(data):
                n, kind = struct.unpack(">I4s", data[pos:pos + 8])
                body = data[pos + 8:pos + 8 + n]
                if len(body) != n or pos + 12 + n > len(data):
                    return None
                if kind in (b"IHDR", b"IDAT"):
                    (crc,) = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])
                    if zlib.crc32(body, zlib.crc32(kind)) != crc:
                        return None
                    if kind == b"IHDR":
                        ihdr = body
                    else:
                        idat.append(body)
                elif kind == b"IEND":
                    break
                pos += 12 + n
            if ihdr is None or len(ihdr) != 13 or not idat:
                return None
            w, h, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", ihdr)
            channels = _CHANNELS.get(colour)
            if depth != 8 or channels is None or interlace != 0 or not w or not h:
                return None
            stride = 1 + w * channels
            out = _inflater.decompress(b"".join(idat))
        except (struct.error, zlib.error, ValueError, OverflowError, MemoryError):
            return None
        if len(out) < h * stride:
            return None
        return cls(np.frombuffer(out, np.uint8, h * stride).reshape(h, stride), w, h, channels)

    def sampled(self, indices, k: int) -> np.ndarray | None:
        """uint8 [len(indices), ceil(width / k)]: the brightest colour channel of those rows at columns
        min(k j + k // 2, width - 1); None where one of the rows is filtered with anything but None or Sub."""
        idx = np.asarray(indices, np.intp)
        kinds = self.raw[idx, 0]
        if np.any(kinds > 1):  # (checked before any row is copied)
            return None
        every = len(idx) == self.height and np.array_equal(idx, np.arange(self.height))
        sel = self.raw if every else self.raw[idx]
        w, c = self.width, self.channels
        px = sel[:, 1:] if c == 1 else sel[:, 1:].reshape(len(sel), w, c)  # (2-D: numpy's sums run along rows)
        n = -(-w // k)
        cols = np.minimum(np.arange(n) * k + k // 2, w - 1)
        if not kinds.any():
            out = sample_columns(px, k)
        elif 3 * n > w:  # Sub, and many columns wanted: every byte's running sum (mod 256) is the pixel
            out = sample_columns(np.cumsum(px, axis=1, dtype=np.uint8), k)
        else:  # the sums between the wanted columns, then their running sum
            starts = np.concatenate([[0], cols[:-1] + 1])
            part = px[:, :cols[-1] + 1]  # (the last sum ends at the last wanted column, not the row's end)
            out = np.cumsum(np.add.reduceat(part, starts, axis=1, dtype=np.uint8), axis=1, dtype=np.uint8)
        if kinds.any() and not kinds.all():  # a None row among Sub rows: its bytes are the pixels
            out[kinds == 0] = sample_columns(px[kinds == 0], k)
        if c == 1:
            return np.ascontiguousarray(out)
        if c == 2:
            return np.ascontiguousarray(out[..., 0])
        return out[..., :3].max(axis=2)


def sample_columns(a: np.ndarray, k: int) -> np.ndarray:
    """Columns min(k j + k // 2, width - 1) of ``a`` [rows, width, ...], j < ceil(width / k) (slices: a
    gather along a row is several times slower)."""
    w = a.shape[1]
    out = a[:, k // 2::k]
    if out.shape[1] < -(-w // k):  # the last block is too narrow to hold its middle column: its last one
        out = np.concatenate([out, a[:, w - 1:]], axis=1)
    return out
