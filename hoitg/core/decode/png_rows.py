"""Some rows of a PNG mask, without decoding the rest: a large photo is worked at 1/2-1/8 of its size
(``hoitg.core.decode.work_scale``), and its masks are then read only at the rows that reduction samples.

A PNG's pixels are one zlib stream of rows, each with its own filter. The stream is inflated a slice of rows at a
time (zlib-ng where installed), keeping only the rows asked for, which are then unfiltered: the whole image is never
in memory (a 48 MP mask inflates in 4 ms so, against 30 ms into one 48 MB buffer, 19 ms for a 12 MP one with the
standard library's zlib and 43 ms for OpenCV's whole decode). That works for rows filtered with None or Sub,
which depend on nothing above them: what OpenCV writes (Sub on every row) and the real photos' masks here.
Anything else (Up, Average or Paeth rows, palettes, 1/2/4/16-bit samples, interlacing, chunks whose CRCs do
not hold, a stream that ends before its rows do) answers None, and the caller decodes the file in full as before: the same
pixels, only slower."""
from __future__ import annotations

import struct
import zlib

import numpy as np

try:  # zlib-ng: the same streams, inflated 2-3x faster
    from zlib_ng import zlib_ng as _inflater
except ImportError:  # pragma: no cover - the locks install it; the standard library's is the fallback
    _inflater = zlib

ROWS_AT_ONCE_BYTES = 1 << 20  # inflated at a time: stays in the CPU's cache
SPARSE_BYTES = 64  # rows with fewer than one nonzero byte in this many are summed from their nonzero bytes alone
_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}  # colour type -> samples a pixel: gray, RGB, gray+alpha, RGBA
_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class PngRows:
    """An 8-bit PNG's filtered rows (inflated, not yet unfiltered): ``rows(indices)`` gives the brightest
    colour channel (alpha ignored) of those rows, as ``hoitg.core.decode.image.brightest_channel`` gives
    it of OpenCV's decode."""

    def __init__(self, stream: bytes, width: int, height: int, channels: int):
        self.stream, self.width, self.height, self.channels = stream, width, height, channels
        self.stride = 1 + width * channels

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
        except (struct.error, ValueError, OverflowError):
            return None
        return cls(b"".join(idat), w, h, channels)

    def rows(self, indices: np.ndarray) -> np.ndarray | None:
        """uint8 [len(indices), 1 + width x channels]: those rows (ascending) as the stream holds them (filter
        byte first), inflated ROWS_AT_ONCE_BYTES at a time; None where the stream is damaged or short."""
        stride, h = self.stride, self.height
        per = max(1, ROWS_AT_ONCE_BYTES // stride)
        out = np.empty((len(indices), stride), np.uint8)
        d, tail, pending, r0, j = _inflater.decompressobj(), self.stream, b"", 0, 0
        try:
            while r0 < h and j < len(indices):
                got = d.decompress(tail, min(per, h - r0) * stride - len(pending))
                tail = d.unconsumed_tail
                block = pending + got if pending else got
                n = len(block) // stride
                if not got:
                    return None  # the stream ended before the rows did
                rows = np.frombuffer(block, np.uint8, n * stride).reshape(n, stride)
                j1 = int(np.searchsorted(indices, r0 + n))
                out[j:j1] = rows[indices[j:j1] - r0]
                pending, r0, j = block[n * stride:], r0 + n, j1
        except (zlib.error, _inflater.error, ValueError, OverflowError, MemoryError):
            return None
        return out

    def sampled(self, indices, k: int) -> np.ndarray | None:
        """uint8 [len(indices), ceil(width / k)]: the brightest colour channel of those rows at columns
        min(k j + k // 2, width - 1); None where one of the rows is filtered with anything but None or Sub."""
        idx = np.asarray(indices, np.intp)
        if len(idx) == 0 or np.any(np.diff(idx) <= 0) or idx[0] < 0 or idx[-1] >= self.height:
            raise ValueError("rows must be ascending, each once, inside the image")
        sel = self.rows(idx)
        if sel is None:
            return None
        kinds = sel[:, 0]
        if np.any(kinds > 1):
            return None
        w, c = self.width, self.channels
        px = sel[:, 1:] if c == 1 else sel[:, 1:].reshape(len(sel), w, c)  # (2-D: numpy's sums run along rows)
        n = -(-w // k)
        cols = np.minimum(np.arange(n) * k + k // 2, w - 1)
        nz = _nonzero_bytes(sel) if kinds.any() else None
        if not kinds.any():
            out = sample_columns(px, k)
        elif len(nz) * SPARSE_BYTES < sel.size:  # Sub, and the rows nearly all zero (a mask's: it changes at edges)
            out = _sparse_running_sums(sel, nz, kinds, cols, c)
            out = out[..., 0] if c == 1 else out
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


def _nonzero_bytes(a: np.ndarray) -> np.ndarray:
    """The flat indices of a contiguous uint8 array's nonzero bytes, found 8 at a time (numpy's nonzero over bytes
    is several times slower than over 64-bit words)."""
    flat = a.reshape(-1)
    m = len(flat) // 8 * 8
    words = np.flatnonzero(flat[:m].view(np.uint64))
    cand = (words[:, None] * 8 + np.arange(8)).ravel()
    tail = np.arange(m, len(flat))
    cand = np.concatenate([cand, tail])
    return cand[flat[cand] != 0]


def _sparse_running_sums(sel: np.ndarray, nz: np.ndarray, kinds: np.ndarray, cols: np.ndarray, c: int) -> np.ndarray:
    """Sub-filtered rows ``sel`` [R, 1 + W c] (the filter byte, then the bytes; ``nz`` their nonzero flat indices) ->
    uint8 [R, len(cols), c]: each wanted pixel's running sum (mod 256) of its channel's bytes up to it, from the
    nonzero bytes alone: each adds its value from the first wanted column at or after it on (rows with ``kinds``
    0 are left to the caller)."""
    r, q = np.divmod(nz, sel.shape[1])
    keep = (q > 0) & (kinds[r] == 1)
    r, q = r[keep], q[keep]
    p = q - 1  # the byte's place in the row's pixels
    j0 = np.searchsorted(cols, p // c)  # the first wanted column the byte's pixel reaches
    steps = np.zeros((sel.shape[0], len(cols) + 1, c), np.uint8)
    np.add.at(steps, (r, j0, p % c), sel[r, q])
    return np.cumsum(steps[:, :-1], axis=1, dtype=np.uint8)


def sample_columns(a: np.ndarray, k: int) -> np.ndarray:
    """Columns min(k j + k // 2, width - 1) of ``a`` [rows, width, ...], j < ceil(width / k) (slices: a
    gather along a row is several times slower)."""
    w = a.shape[1]
    out = a[:, k // 2::k]
    if out.shape[1] < -(-w // k):  # the last block is too narrow to hold its middle column: its last one
        out = np.concatenate([out, a[:, w - 1:]], axis=1)
    return out
