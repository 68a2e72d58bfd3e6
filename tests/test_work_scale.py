"""Large photos worked at 1/2-1/8 of their size (hoitg.core.decode.work_scale): the masks read only at the rows
the reduction keeps, the photo averaged down (or decoded reduced), and the answer put back in the photo's
pixels. The reference for each: OpenCV's full decode, numpy's block mean, and the same request at the size
the reduction makes."""
import io

import cv2
import numpy as np
import pytest

from hoitg.core.decode.image import brightest_channel
from hoitg.core.decode.png_rows import PngRows
from hoitg.core.decode.work_scale import WorkScale, choose_scale, reduce_image, sample_indices, sample_mask


def _png(a, writer="cv2"):
    if writer == "cv2":
        return cv2.imencode(".png", a)[1].tobytes()
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(a).save(buf, "PNG")
    return buf.getvalue()


def _masks(rng):
    """Binary, soft-edged, colour and alpha masks of odd sizes, as clients write them."""
    h, w = int(rng.integers(40, 300)), int(rng.integers(40, 300))
    m = np.zeros((h, w), np.uint8)
    cv2.ellipse(m, (w // 2, h // 2), (w // 3, h // 4), float(rng.uniform(0, 180)), 0, 360, 255, -1)
    soft = cv2.GaussianBlur(m, (0, 0), 3)
    colour = np.zeros((h, w, 3), np.uint8)
    colour[..., int(rng.integers(0, 3))] = m
    rgba = np.dstack([colour, rng.integers(0, 256, (h, w), dtype=np.uint8)])
    return [m, soft, colour, rgba]


def test_png_rows_give_opencvs_pixels_at_the_rows_they_read():
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(8):
        for a in _masks(rng):
            for writer in ("cv2", "pil"):
                data = _png(a if writer == "cv2" or a.ndim == 2 else a[..., ::-1].copy() if a.shape[2] == 3
                            else a[..., [2, 1, 0, 3]].copy(), writer)
                want = brightest_channel(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED))
                rows = PngRows.open(data)
                assert rows is not None and (rows.height, rows.width) == want.shape
                for k in (1, 2, 4, 8):
                    got = rows.sampled(sample_indices(want.shape[0], k), k)
                    if got is None:  # PIL filters rows with Up and Paeth too: those files are decoded in full
                        assert writer == "pil"
                        continue
                    assert np.array_equal(got, sample_mask(want, k)), (writer, a.shape, k)
                    checked += 1
    assert checked >= 96  # every OpenCV-written file at every scale (what OpenCV writes is Sub on every row)


def test_png_rows_refuse_what_they_cannot_read():
    m = np.zeros((30, 40), np.uint8)
    m[5:20, 5:30] = 255
    good = _png(m)
    assert PngRows.open(good) is not None
    assert PngRows.open(_png(m.astype(np.uint16) * 257)) is None  # 16-bit samples
    broken = bytearray(good)
    broken[40] ^= 0xFF  # a byte of the compressed rows: the chunk's CRC no longer holds
    assert PngRows.open(bytes(broken)) is None
    assert PngRows.open(good[:60]) is None  # truncated
    assert PngRows.open(b"not a png") is None
    # chunks that hold, around a compressed stream cut short: the header reads, the rows do not
    import struct
    import zlib

    n = struct.unpack(">I", good[33:37])[0]
    assert good[37:41] == b"IDAT"
    cut = good[41:41 + n][: n // 2]
    short = good[:33] + struct.pack(">I", len(cut)) + b"IDAT" + cut + struct.pack(">I", zlib.crc32(cut, zlib.crc32(b"IDAT"))) + good[45 + n:]
    rows = PngRows.open(short)
    assert rows is not None and rows.sampled(sample_indices(30, 2), 2) is None
    assert PngRows.open(good).sampled(sample_indices(30, 2), 2) is not None


def test_a_reduced_photo_is_its_block_means():
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    for k in (2, 4, 8):
        got = reduce_image(img, k)
        ph, pw = -(-37 // k) * k, -(-53 // k) * k
        padded = np.pad(img.astype(np.float64), ((0, ph - 37), (0, pw - 53), (0, 0)), mode="edge")
        want = padded.reshape(ph // k, k, pw // k, k, 3).mean((1, 3))
        assert got.shape == want.shape and np.array_equal(got, np.rint(want)), k  # (numpy rounds halves to even)


def test_the_scale_keeps_the_crop_and_the_persons_view():
    assert choose_scale(2200, 1500, 512, 256) == 4  # 550 px of crop at 1/4, 275 of the person's view
    assert choose_scale(2200, 900, 512, 256) == 2  # the person's view decides: 225 px at 1/4
    assert choose_scale(4200, None, 512, 256) == 8
    assert choose_scale(1000, None, 512, 256) == 1
    ws = WorkScale(4, (3001, 4000))
    assert ws.hw == (751, 1000)
    assert np.allclose(ws.to_photo(ws.to_work([123.4, 2000.0])), [123.4, 2000.0])
    assert np.allclose(ws.to_photo([0, 0]), [1.5, 1.5])  # reduced pixel 0 is the block of photo pixels 0..3


@pytest.fixture(scope="module")
def reconstructor():
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.core.reconstructor import Reconstructor
    from hoitg.service.settings import default_export_dir

    rc = Reconstructor.open(Bundle.load(default_export_dir()), threads=2)
    yield rc
    rc.close()


def _repeat(a, m):
    return np.repeat(np.repeat(a, m, 0), m, 1)


def test_a_photo_at_twice_the_size_gives_the_same_answer_in_its_pixels(reconstructor):
    """The sample photo with its masks at m and 2m times its size (each pixel repeated, PNG): the larger is worked
    at 1/2, which is exactly the smaller, so the 3D answer is the same to the bit, and the answer's pixel
    quantities are the smaller's put in the larger photo's pixels (x -> 2 x + 0.5)."""
    from pathlib import Path

    from hoitg.core.crop.crop import square_crop_box, union_box
    from hoitg.core.common.work_grid import mask_box
    from hoitg.core.request.request import Request

    sample = Path(__file__).resolve().parents[1] / "docs" / "sample"
    img, hm, om = (cv2.imread(str(sample / f), flag) for f, flag in
                   (("photo.jpg", cv2.IMREAD_COLOR), ("human_mask.png", 0), ("object_mask.png", 0)))
    side = square_crop_box(union_box([mask_box(hm > 127), mask_box(om > 127)]))[2]
    m = 1 if side >= 512 else 2  # the smaller request's crop box must be at least 512 px: then it is worked at 1/1
    # the request's pixel fields name the same points in both photos (x -> 2 x + 0.5 from the smaller's)
    box = np.array(union_box([mask_box(hm > 127), mask_box(om > 127)])) * m + [-20, -10, 40, 20]
    intrinsics = np.array([1500.0 * m, 1500.0 * m, 300.0 * m, 250.0 * m])
    answers = []
    for size in (m, 2 * m):
        r = size // m
        req = Request(_png(_repeat(img, size)), "stool", human_mask=_png(_repeat(hm, size)),
                      object_mask=_png(_repeat(om, size)), refine="all",
                      bbox=[float(v) for v in np.concatenate([box[:2] * r + (r - 1) / 2, box[2:] * r])],
                      camera={"intrinsics": [float(v) for v in np.concatenate(
                          [intrinsics[:2] * r, intrinsics[2:] * r + (r - 1) / 2])]})
        res, masks = reconstructor(req, return_masks=True)
        assert masks[0].shape == (hm.shape[0] * size, hm.shape[1] * size)
        assert np.array_equal(masks[1], _repeat(om, size) > 127)
        answers.append(res)
    a, b = answers
    assert np.array_equal(a.rotation, b.rotation) and np.array_equal(a.translation, b.translation)
    assert np.array_equal(a.human_vertices, b.human_vertices) and np.array_equal(a.joints, b.joints)
    ja, jb = a.to_answer(), b.to_answer()
    assert np.allclose(jb["camera"]["focal_px"], np.multiply(ja["camera"]["focal_px"], 2))
    assert np.allclose(jb["camera"]["principal_px"], np.multiply(ja["camera"]["principal_px"], 2) + 0.5)
    assert jb["camera"]["image_size"] == [2 * v for v in ja["camera"]["image_size"]]
    assert np.allclose(jb["crop_box_px"][:2], np.multiply(ja["crop_box_px"][:2], 2) + 0.5)
    assert np.isclose(jb["crop_box_px"][2], 2 * ja["crop_box_px"][2])
    la, lb = np.array(ja["person"]["landmarks_px"]), np.array(jb["person"]["landmarks_px"])
    assert np.allclose(lb[:, :2], 2 * la[:, :2] + 0.5, atol=0.03) and np.array_equal(la[:, 2], lb[:, 2])
    assert np.isclose(jb["human"]["landmark_error_px"], 2 * ja["human"]["landmark_error_px"], atol=0.03)
    for term, pair in ja["refine"]["pose_stage"]["terms"].items():
        assert np.allclose(jb["refine"]["pose_stage"]["terms"][term], np.multiply(pair, 2), atol=0.03), term
    assert ja["agreement"] == jb["agreement"] and ja["refine"]["object_fit"] == jb["refine"]["object_fit"]
    assert (ja["masks"]["work_scale"], jb["masks"]["work_scale"]) == (1, 2)
    drop = lambda d: {k: v for k, v in d.items() if k not in ("segment_ms", "work_scale")}  # noqa: E731 (a time)
    assert drop(ja["masks"]) == drop(jb["masks"]) and ja["warnings"] == jb["warnings"]


def _jpeg(a, quality=90, restart_mcus=0, sampling=None, progressive=False):
    opts = [cv2.IMWRITE_JPEG_QUALITY, quality, cv2.IMWRITE_JPEG_RST_INTERVAL, restart_mcus,
            cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive)]
    if sampling is not None:
        opts += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, sampling]
    return cv2.imencode(".jpg", a, opts)[1].tobytes()


def _textured(h, w, seed=0):
    """A photo-like image: blurred noise with detail, so every MCU row codes to a different length."""
    rng = np.random.default_rng(seed)
    a = cv2.resize(cv2.GaussianBlur(rng.integers(0, 256, (h // 6, w // 6, 3), dtype=np.uint8), (0, 0), 1.0), (w, h))
    return (a.astype(np.int16) + rng.integers(-10, 10, a.shape)).clip(0, 255).astype(np.uint8)


def test_jpegs_with_restart_markers_decode_in_bands_to_the_whole_decodes_pixels(monkeypatch):
    """A JPEG with restart markers is cut at one near the middle and decoded in two bands at once
    (hoitg.core.decode.jpeg_bands): the pixels are the whole decode's (simplejpeg's, which are OpenCV's), bit for
    bit, for every chroma subsampling, gray, restart intervals of one or several MCU rows or of part of a row, a
    height that ends inside an MCU row, at 1/1 to 1/8."""
    import simplejpeg

    from hoitg.core.decode import jpeg_bands

    monkeypatch.setattr(jpeg_bands, "MIN_PIXELS", 0)  # the logic is the same at any size: small files, quick test
    dec = lambda b, mw: simplejpeg.decode_jpeg(b, colorspace="RGB", min_width=mw, min_height=1)  # noqa: E731
    h, w = 730, 1000  # 730 rows end inside an MCU row of 16 (and of 8)
    a = _textured(h, w)
    cases = [(cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, 16), (cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422, 16),
             (cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444, 8), ("gray", 8)]  # the MCU's width
    banded = 0
    for sampling, mcu in cases:
        img = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY) if sampling == "gray" else a
        per_row = -(-w // mcu)
        part = next(d for d in (25, 21) if per_row % d == 0)  # a row in 3 or 5 intervals
        for restart in (per_row, 3 * per_row, part):
            data = _jpeg(img, restart_mcus=restart, sampling=None if sampling == "gray" else sampling)
            for k in (1, 2, 4, 8):
                want = simplejpeg.decode_jpeg(data, colorspace="RGB", min_width=-(-w // k), min_height=-(-h // k))
                got = jpeg_bands.decode_in_bands(data, dec, k)
                assert got is not None, (sampling, restart, k)
                assert got.shape == want.shape and np.array_equal(got, want), (sampling, restart, k)
                banded += 1
    assert banded == 48


def test_jpegs_that_cannot_be_cut_are_decoded_whole(monkeypatch):
    """No restart markers, progressive coding, a marker out of turn (a damaged file), a file cut short: the band
    decoder declines (None), and the service's decode gives what it gave before (OpenCV's pixels; the damaged
    and the cut-short file as simplejpeg or OpenCV read them, not a half-decoded band)."""
    import simplejpeg

    from hoitg.core.common.errors import InputError
    from hoitg.core.decode import jpeg_bands
    from hoitg.core.decode.image import decode_image

    monkeypatch.setattr(jpeg_bands, "MIN_PIXELS", 0)
    dec = lambda b, mw: simplejpeg.decode_jpeg(b, colorspace="RGB", min_width=mw, min_height=1)  # noqa: E731
    a = _textured(480, 640, seed=1)
    plain, progressive = _jpeg(a), _jpeg(a, restart_mcus=40, progressive=True)
    marked = bytearray(_jpeg(a, restart_mcus=40))
    assert jpeg_bands.layout(bytes(marked)) is not None and jpeg_bands.layout(plain) is None
    assert jpeg_bands.layout(progressive) is None
    for data in (plain, progressive):
        assert jpeg_bands.decode_in_bands(data, dec, 2) is None
        want = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_COLOR_2), cv2.COLOR_BGR2RGB)
        assert np.array_equal(decode_image(data, reduce=2), want)
    lay = jpeg_bands.layout(bytes(marked))
    first = bytes(marked).find(b"\xff\xd0", lay.data_start)
    marked[first + 1] = 0xD3  # RST3 where RST0 belongs
    assert jpeg_bands.decode_in_bands(bytes(marked), dec, 2) is None
    short = _jpeg(a, restart_mcus=40)
    short = short[: len(short) * 2 // 3]
    assert jpeg_bands.decode_in_bands(short, dec, 2) is None
    try:
        got = decode_image(short, reduce=2)
    except InputError as e:  # what the decoders make of a file cut short, as before
        assert e.status == 400
    else:
        assert got.shape == (240, 320, 3)


def test_a_large_turned_jpeg_with_restart_markers_is_decoded_in_bands_as_opencv_decodes_it():
    """At the sizes the bands are for (a 12 MP phone photo, EXIF-turned), through the service's decode: OpenCV's
    pixels, turned as OpenCV turns them, at 1/4."""
    from PIL import Image

    from hoitg.core.decode import jpeg_bands
    from hoitg.core.decode.image import decode_image

    a = _textured(3000, 4000, seed=2)
    im = Image.fromarray(a)
    exif = im.getexif()
    exif[0x0112] = 6
    buf = io.BytesIO()
    im.save(buf, "JPEG", exif=exif.tobytes(), quality=90, restart_marker_rows=1)
    data = buf.getvalue()
    assert jpeg_bands.layout(data) is not None and jpeg_bands.layout(data).interval == 250
    want = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_COLOR_4), cv2.COLOR_BGR2RGB)
    got = decode_image(data, reduce=4)
    assert got.shape == want.shape == (1000, 750, 3) and np.array_equal(got, want)


def test_large_jpegs_decoded_reduced_move_answers_below_the_rounding_of_their_pixels(tiny_data, reconstructor):
    """A scene upscaled to 12 MP is worked at 1/2-1/4: its JPEG decoded at that scale in the DCT domain against
    decoded in full and averaged down. The gap is measured against the floor the issue sets (the same photo
    re-encoded at quality 95) and against the 8-bit rounding of the reduced photo itself; docs/SERVICE.md
    ("Large photos") has the 20-scene numbers (floor 0.20 mm, reduced 0.43 mm, rounding 0.46 mm)."""
    from hoitg.core.request.request import Request
    from hoitg.model.data.dataset import SynthDataset

    full = replace_reconstructor(reconstructor, reduced_decode=False)
    ds = SynthDataset(tiny_data)
    enc = lambda a: cv2.imencode(".jpg", a, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()  # noqa: E731
    floor, reduced, scales = [], [], []
    for i in range(4):
        img, hm, om, gt = ds.load_raw(i)
        size = (4000, 3000)
        photo = enc(cv2.cvtColor(cv2.resize(img, size, interpolation=cv2.INTER_CUBIC), cv2.COLOR_RGB2BGR))
        again = enc(cv2.imdecode(np.frombuffer(photo, np.uint8), cv2.IMREAD_COLOR))
        masks = [_png(cv2.resize(m.astype(np.uint8) * 255, size, interpolation=cv2.INTER_NEAREST)) for m in (hm, om)]
        req = lambda data: Request(data, str(int(gt["object_id"])), human_mask=masks[0], object_mask=masks[1],  # noqa: E731
                                   refine="none")

        def answer(rc, data):
            p = rc.prepare(req(data))
            out = rc.runtime.run(p.prep.crop[None], np.array([p.object_id]))
            return rc.finish(p, {k: v[0] for k, v in out.items()}), p.info["work_scale"]

        ref, at = answer(full, photo)
        moved = lambda r: float(np.linalg.norm(r.human_vertices - ref.human_vertices, axis=1).mean() * 1000)  # noqa: E731
        floor.append(moved(answer(full, again)[0]))
        fast, at_fast = answer(reconstructor, photo)
        assert at_fast == at
        reduced.append(moved(fast))
        scales.append(at)
    assert sum(s > 1 for s in scales) >= 3, scales  # the reduction ran
    # measured on these four: floor 0.04-0.23 mm, reduced 0.17-0.57 mm (the old reduction beside a bilinear crop
    # of the full photo: 1.7-7.3 mm)
    assert np.mean(reduced) < 4 * np.mean(floor) + 0.3 and max(reduced) < 2.0, (floor, reduced, scales)


def replace_reconstructor(rc, **changes):
    """The same bundle, runtime and chain with other settings (the threads are its own)."""
    from hoitg.core.reconstructor import Reconstructor

    kw = dict(refine=rc.refine, max_megapixels=rc.max_megapixels, reduced_decode=rc.reduced_decode)
    kw.update(changes)
    return Reconstructor(rc.bundle, rc.runtime, rc.chain, **kw)


def test_mask_warnings_of_a_reduced_photo_count_the_photos_pixels():
    from hoitg.core.masks.checks import mask_warnings

    hm, om = np.zeros((300, 400), bool), np.zeros((300, 400), bool)
    hm[100:200, 50:100] = True
    om[10:12, 300:303] = True  # 6 px, far from the person
    w1 = mask_warnings([hm, om], ["given", "given"], [1.0, 1.0], hm.shape)
    w4 = mask_warnings([hm, om], ["given", "given"], [1.0, 1.0], hm.shape, scale=4)
    assert any("tiny (6 px" in w for w in w1) and any("tiny (96 px" in w for w in w4)
    assert any("more than 15 px apart" in w for w in w1) and any("more than 60 px apart" in w for w in w4)


def test_a_turned_photo_worked_reduced_takes_its_masks_either_way(reconstructor):
    """A large JPEG stored sideways with EXIF orientation 6, decoded reduced in the DCT domain: masks drawn on the
    upright photo (read at the kept rows) and masks of the stored layout (decoded whole and turned like the photo)
    give the same answer to the bit, in the upright photo's pixels."""
    from pathlib import Path

    from PIL import Image

    from hoitg.core.request.request import Request

    sample = Path(__file__).resolve().parents[1] / "docs" / "sample"
    up = _repeat(cv2.imread(str(sample / "photo.jpg"))[..., ::-1], 4)  # 2560 x 1920, upright
    hm, om = (_repeat(cv2.imread(str(sample / f), 0), 4) for f in ("human_mask.png", "object_mask.png"))
    im = Image.fromarray(np.ascontiguousarray(np.rot90(up, 1)))  # stored a quarter turn back
    exif = im.getexif()
    exif[0x0112] = 6
    buf = io.BytesIO()
    im.save(buf, "JPEG", quality=95, exif=exif.tobytes())
    answers = []
    for h, o in ((hm, om), (np.rot90(hm, 1), np.rot90(om, 1))):
        p = reconstructor.prepare(Request(buf.getvalue(), "stool", human_mask=_png(np.ascontiguousarray(h)),
                                          object_mask=_png(np.ascontiguousarray(o)), refine="none"))
        assert p.info["work_scale"] > 1
        out = reconstructor.runtime.run(p.prep.crop[None], np.array([p.object_id]))
        answers.append(reconstructor.finish(p, {k: v[0] for k, v in out.items()}))
    a, b = answers
    assert np.array_equal(a.human_vertices, b.human_vertices) and np.array_equal(a.translation, b.translation)
    assert a.to_answer()["camera"]["image_size"] == [2560, 1920]


def test_instances_are_worked_reduced_as_mask_files_are(reconstructor):
    """The same masks as COCO instances (RLE) and as PNG files, on a photo whose crop box allows 1/2: the same scale
    and the same answer to the bit."""
    import json
    from pathlib import Path

    from hoitg.core.masks.instances import rle_encode
    from hoitg.core.request.request import Request

    sample = Path(__file__).resolve().parents[1] / "docs" / "sample"
    img = _repeat(cv2.imread(str(sample / "photo.jpg")), 2)
    hm, om = (_repeat(cv2.imread(str(sample / f), 0), 2) > 127 for f in ("human_mask.png", "object_mask.png"))
    inst = json.dumps([{"label": "person", "score": 0.9, "segmentation": rle_encode(hm)},
                       {"label": "stool", "score": 0.8, "segmentation": rle_encode(om)}])
    answers = []
    for fields in ({"instances": inst}, {"human_mask": _png(hm.astype(np.uint8) * 255),
                                         "object_mask": _png(om.astype(np.uint8) * 255)}):
        p = reconstructor.prepare(Request(_png(img), "stool", refine="none", **fields))
        out = reconstructor.runtime.run(p.prep.crop[None], np.array([p.object_id]))
        answers.append((reconstructor.finish(p, {k: v[0] for k, v in out.items()}), p.info["work_scale"]))
    (a, ka), (b, kb) = answers
    assert ka == kb == 2
    assert np.array_equal(a.human_vertices, b.human_vertices) and np.array_equal(a.rotation, b.rotation)


def test_the_persons_mask_with_an_object_box_is_worked_reduced(reconstructor):
    """The person's mask as a file and ``object_box``: the scale is chosen from the mask and the box, GrabCut cuts
    the object from the reduced photo; at twice the size (each pixel repeated, the box mapped) the answer is the
    same to the bit and the returned object mask is the smaller one's, each pixel repeated."""
    from pathlib import Path

    from hoitg.core.common.work_grid import mask_box
    from hoitg.core.request.request import Request

    sample = Path(__file__).resolve().parents[1] / "docs" / "sample"
    img = cv2.imread(str(sample / "photo.jpg"))
    hm, om = (cv2.imread(str(sample / f), 0) for f in ("human_mask.png", "object_mask.png"))
    box = mask_box(om > 127) + [-6, -6, 12, 12]
    answers = []
    for r in (1, 2):
        req = Request(_png(_repeat(img, r)), "stool", human_mask=_png(_repeat(hm, r)), refine="none",
                      object_box=[float(v) for v in np.concatenate([box[:2] * r + (r - 1) / 2, box[2:] * r])])
        res, masks = reconstructor(req, return_masks=True)
        answers.append((res, masks))
    (a, ma), (b, mb) = answers
    assert a.masks["object"] == b.masks["object"] == "object_box" and (a.masks["work_scale"], b.masks["work_scale"]) == (1, 2)
    assert np.array_equal(a.human_vertices, b.human_vertices) and np.array_equal(a.translation, b.translation)
    assert np.array_equal(mb[1], _repeat(ma[1], 2))


def _astronaut(w=1920, h=1080):
    from hoitg.core.bundle.probe import person_photo

    return cv2.imdecode(np.frombuffer(person_photo(w, h), np.uint8), cv2.IMREAD_COLOR)


def test_a_large_photo_without_masks_is_worked_at_the_guessed_scale(reconstructor):
    """A photo only, and a photo with ``object_box`` (no mask sent): a large one is worked at the scale guessed
    from its size before any mask exists (the person model, GrabCut and the U-Net see views smaller than either).
    The 1080p astronaut at twice its size (each pixel repeated, PNG) is worked at 1/2, exactly the 1080p photo: the
    masks the chain finds, the 3D answer and the fits are the 1080p request's to the bit, the pixel fields mapped
    x -> 2 x + 0.5."""
    from hoitg.core.request.request import Request

    img = _astronaut()
    box = np.array([560.0, 600.0, 300.0, 300.0])
    for fields in ({}, {"object_box": box}):
        answers = []
        for r in (1, 2):
            kw = {k: [float(v) for v in np.concatenate([b[:2] * r + (r - 1) / 2, b[2:] * r])] for k, b in fields.items()}
            res, masks = reconstructor(Request(_png(_repeat(img, r)), "backpack", refine="all", **kw), return_masks=True)
            answers.append((res, masks))
        (a, ma), (b, mb) = answers
        assert (a.masks["work_scale"], b.masks["work_scale"]) == (1, 2)
        assert a.masks["source"] == b.masks["source"] and "given" not in a.masks["source"]
        assert all(np.array_equal(y, _repeat(x, 2)) for x, y in zip(ma, mb))
        assert np.array_equal(a.rotation, b.rotation) and np.array_equal(a.translation, b.translation)
        assert np.array_equal(a.human_vertices, b.human_vertices) and np.array_equal(a.joints, b.joints)
        ja, jb = a.to_answer(), b.to_answer()
        assert np.allclose(jb["crop_box_px"][:2], np.multiply(ja["crop_box_px"][:2], 2) + 0.5)
        assert np.isclose(jb["crop_box_px"][2], 2 * ja["crop_box_px"][2])
        la, lb = np.array(ja["person"]["landmarks_px"]), np.array(jb["person"]["landmarks_px"])
        assert np.allclose(lb[:, :2], 2 * la[:, :2] + 0.5, atol=0.03)
        assert ja["agreement"] == jb["agreement"] and ja["refine"]["object_fit"] == jb["refine"]["object_fit"]


def test_a_person_too_small_for_the_guessed_scale_is_worked_again_at_the_scale_the_masks_allow(reconstructor):
    """A 2400x2100 photo only, the person small in it: the guessed scale (1/2, from a crop box of half the photo's
    shorter side) would leave the person's crop box under the network's 512 px, so the photo is worked again at
    the scale the masks found allow (here 1/1): the answer is the one of the photo decoded and worked in full, to
    the bit."""
    from hoitg.core.request.request import Request

    canvas = np.full((2100, 2400, 3), 150, np.uint8)  # a plain wall, the person about 550 px tall on it
    canvas[1400:1950, 1500:2050] = _astronaut(550, 550)
    photo = _png(canvas)
    res, masks = reconstructor(Request(photo, "backpack", refine="none"), return_masks=True)
    full, full_masks = replace_reconstructor(reconstructor, reduced_decode=False)(
        Request(photo, "backpack", refine="none"), return_masks=True)
    assert res.masks["work_scale"] == full.masks["work_scale"] == 1
    assert res.crop_box[2] / 2 < 512  # at the guessed 1/2 the crop box would be under the network's input
    assert np.array_equal(res.human_vertices, full.human_vertices) and np.array_equal(res.translation, full.translation)
    assert all(np.array_equal(x, y) for x, y in zip(masks, full_masks))
