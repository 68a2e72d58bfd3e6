"""A large JPEG with restart markers decoded in two bands of rows at once, on two cores.

A baseline JPEG's pixels are one Huffman-coded stream, which a decoder must read from its start: libjpeg-turbo
does it on one core, and at 48 MP that alone takes ~100 ms even at 1/8 of the size (most of a request). Where
the encoder wrote restart markers (a DRI segment, then RST0-RST7 every so many MCUs; phone cameras' hardware
encoders write them, Samsung's for one), the stream restarts at each marker: the DC predictions are reset and
the bits start on a byte, so the rows after a marker decode without those before it. The file is then cut at a
marker near the middle into two JPEGs of their own (the same header with the band's height, the band's coded
rows, an end marker), decoded by libjpeg-turbo side by side (simplejpeg releases the GIL), and stacked.

The bands overlap by one MCU row each way and the rows next to each cut are taken from the band they are not at
the edge of, so the chroma upsampling of every kept row sees the same neighbours as in the whole decode: the
pixels equal the whole decode's bit for bit (tests/test_decode.py checks 4:2:0, 4:2:2, 4:4:4 and gray, at 1/1 to
1/8). Anything else (no restart markers, progressive or arithmetic coding, several scans, markers that do not
fall on MCU rows, a stream whose markers do not add up) answers None and the caller decodes the file whole."""
from __future__ import annotations

import re
import struct
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

MIN_PIXELS = 4_000_000  # below this the whole decode is quick and the second thread would gain little
# above this many pixels out, stacking the bands (and faulting in their memory) costs more than the second core
# saves (a 48 MP photo decoded at full size: 0.3-0.5 s whole, 0.8-1.5 s in bands)
MAX_OUT_PIXELS = 13_000_000
_BAND_POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="jpeg-band")


@dataclass(frozen=True)
class Layout:
    """Where a baseline JPEG's parts are: the SOF segment's offset, the size, the MCU's size, the restart interval
    (MCUs), where the coded data starts (after SOS) and ends (the EOI marker)."""

    sof: int
    width: int
    height: int
    mcu_w: int
    mcu_h: int
    interval: int
    data_start: int
    data_end: int

    @property
    def mcus_per_row(self) -> int:
        return -(-self.width // self.mcu_w)

    @property
    def mcu_rows(self) -> int:
        return -(-self.height // self.mcu_h)


def layout(data: bytes) -> Layout | None:
    """The file's layout, or None where it is not one sequential Huffman scan with a restart interval."""
    if data[:2] != b"\xff\xd8":
        return None
    pos, sof, ri = 2, None, 0
    try:
        while pos + 4 <= len(data):
            if data[pos] != 0xFF:
                return None
            m = data[pos + 1]
            if m == 0xFF:  # fill byte
                pos += 1
                continue
            (n,) = struct.unpack(">H", data[pos + 2:pos + 4])
            if m in (0xC0, 0xC1):  # baseline / extended sequential, Huffman
                _, h, w, nc = struct.unpack(">BHHB", data[pos + 4:pos + 10])
                sampling = [data[pos + 11 + 3 * i] for i in range(nc)]
                hs, vs = [s >> 4 for s in sampling], [s & 15 for s in sampling]
                # one component is coded block by block whatever its sampling factors say
                sof = (pos, w, h, 8 * max(hs) if nc > 1 else 8, 8 * max(vs) if nc > 1 else 8, nc)
            elif 0xC2 <= m <= 0xCF and m not in (0xC4, 0xC8, 0xCC):  # progressive, lossless, arithmetic
                return None
            elif m == 0xDD:
                (ri,) = struct.unpack(">H", data[pos + 4:pos + 6])
            elif m == 0xDA:
                if sof is None or not ri or data[pos + 4] != sof[5] or sof[1] == 0 or sof[2] == 0:
                    return None  # a scan of some components only (more scans follow), or no restarts
                end = data.rfind(b"\xff\xd9")
                if end < pos + 2 + n:
                    return None
                return Layout(sof[0], sof[1], sof[2], sof[3], sof[4], ri, pos + 2 + n, end)
            pos += 2 + n
    except (struct.error, IndexError):
        return None
    return None


_RST = re.compile(rb"\xff[\xd0-\xd7]")  # in coded data a 0xFF byte is followed by 0x00 unless it is a marker


def restart_markers(data: bytes, lay: Layout, count: int) -> list | None:
    """The byte offsets of the coded data's first ``count`` RST markers (read no further than the last of them);
    None where there are fewer or their numbers are out of turn (a damaged file: the whole decode reports it as it
    always has)."""
    out = []
    for m in _RST.finditer(data, lay.data_start, lay.data_end):
        if data[m.start() + 1] - 0xD0 != len(out) % 8:
            return None
        out.append(m.start())
        if len(out) == count:
            return out
    return None


def _band(data: bytes, lay: Layout, rst: list, row0: int, row1: int) -> bytes:
    """A JPEG of MCU rows [row0, row1): the header with the band's height, the coded intervals of those rows, EOI.
    ``row0``'s first interval is a multiple of 8 (its first marker is then RST0, as a decoder expects)."""
    i0, i1 = _interval(lay, row0), _interval(lay, row1)
    start = lay.data_start if i0 == 0 else rst[i0 - 1] + 2
    end = lay.data_end if row1 >= lay.mcu_rows else rst[i1 - 1]
    head = bytearray(data[:lay.data_start])
    struct.pack_into(">H", head, lay.sof + 5, min(lay.height, row1 * lay.mcu_h) - row0 * lay.mcu_h)
    return b"".join((head, memoryview(data)[start:end], b"\xff\xd9"))


def _interval(lay: Layout, row: int) -> int:
    """The index of the restart interval that MCU row ``row`` starts (rows at which one starts only)."""
    return row * lay.mcus_per_row // lay.interval


def _cut_row(lay: Layout) -> int | None:
    """The MCU row the second band starts at: the nearest to the middle whose first MCU starts an interval whose
    index is a multiple of 8; None where there is none in the middle half."""
    rows, mpr, ri = lay.mcu_rows, lay.mcus_per_row, lay.interval
    for off in range(rows // 4):
        for r in (rows // 2 - off, rows // 2 + off):
            if 2 <= r <= rows - 3 and (r * mpr) % ri == 0 and ((r * mpr) // ri) % 8 == 0:
                return r
    return None


def _cut_for(lay: Layout | None, reduce: int) -> int | None:
    """Where a file of this layout decoded at 1/``reduce`` is cut (``_cut_row``), or None where it is not."""
    if (lay is None or lay.width * lay.height < MIN_PIXELS or lay.mcu_h % reduce
            or lay.width * lay.height > MAX_OUT_PIXELS * reduce * reduce):
        return None
    return _cut_row(lay)


def can_cut(data: bytes) -> bool:
    """Whether ``decode_in_bands`` will cut this file (at 1/2 or less of its size): a quick look at its header."""
    return _cut_for(layout(data), 2) is not None


def decode_in_bands(data: bytes, decode, reduce: int = 1):
    """The JPEG decoded in two bands at once -> RGB [H/reduce, W/reduce, 3] as stored (no EXIF turn), or None where
    it cannot be cut (see the module's docstring). ``decode(jpeg_bytes, min_width)``: libjpeg-turbo's decode
    (simplejpeg's), at the DCT scale that keeps ``min_width``; it must raise on a damaged band (then None)."""
    lay = layout(data)
    rb = _cut_for(lay, reduce)
    if rb is None:
        return None
    cut = rb + 1  # rows before it from the first band, from it on from the second
    ra = cut + 1  # the first band ends after the row below the cut, where an interval ends
    while ra < lay.mcu_rows and (ra * lay.mcus_per_row) % lay.interval:
        ra += 1
    rst = restart_markers(data, lay, max(_interval(lay, rb), _interval(lay, ra) if ra < lay.mcu_rows else 0))
    if rst is None:
        return None
    min_w = -(-lay.width // reduce)
    top = _BAND_POOL.submit(decode, _band(data, lay, rst, 0, ra), min_w)
    try:
        bottom = decode(_band(data, lay, rst, rb, lay.mcu_rows), min_w)
    except (ValueError, RuntimeError):
        top.exception()
        return None
    try:
        upper = top.result()
    except (ValueError, RuntimeError):
        return None
    per = lay.mcu_h // reduce
    out = np.concatenate([upper[:cut * per], bottom[(cut - rb) * per:]])
    return out if out.shape[0] == -(-lay.height // reduce) and out.shape[1] == min_w else None
