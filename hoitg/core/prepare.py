"""The request's first half: bytes -> decoded photo and masks -> the mask chain for what is missing -> the
crop (``prepare_inputs``). Every field is checked before any mask is made or segmenter runs."""
from __future__ import annotations

import time

import numpy as np

from hoitg.core.bundle.bundle import PAPER_PREPROCESSING
from hoitg.core.common.errors import InputError
from hoitg.core.common.work_grid import mask_box, mask_boxes
from hoitg.core.crop.crop import interaction_box, prepare, square_crop_box
from hoitg.core.decode.image import (
    binarise_mask,
    check_pixels,
    decode_image,
    decode_reduced,
    image_header,
)
from hoitg.core.decode.jpeg_bands import can_cut
from hoitg.core.decode.png_rows import PngRows
from hoitg.core.decode.work_scale import WorkScale, choose_scale, reduce_image, sample_indices, sample_mask
from hoitg.core.masks.checks import (
    combine_sources,
    find_landmarks,
    mask_warnings,
    person_summary,
)
from hoitg.core.request.fields import parse_box, parse_camera, parse_keypoints

EARLY_DECODE_MAX_SIDE = 2048  # a JPEG larger than this may be decoded reduced (below, it would save little)
SPECULATED_CROP = 0.5  # of the photo's shorter side: the crop box the reduced decoding starts from


class _Inline:
    """``prepare_inputs``' executor where the caller gives none: each task runs at once on the calling
    thread (no threads, nothing to shut down); a Reconstructor passes its own pool."""

    @staticmethod
    def submit(fn, *args):
        from concurrent.futures import Future

        f = Future()
        try:
            f.set_result(fn(*args))
        except BaseException as e:  # noqa: BLE001 - handed to the caller by result(), as a pool would
            f.set_exception(e)
        return f


def prepare_inputs(data: bytes, hm_bytes: bytes | None, om_bytes: bytes | None, instances: str | None, bbox,
                   object_name: str, max_megapixels: float = 20.0, object_id: int = 0, segmenter=None,
                   object_box=None, keypoints=None, want_landmarks: bool = False, reduced_decode: bool = True,
                   camera: dict | None = None, pre=None, pool=None):
    """Request bytes -> (Prepared, [human_mask, object_mask], mask info, time after decoding).

    Every field is checked (boxes, ``keypoints``, mask sizes) before masks are made or any
    segmenter runs; the parsed keypoints are in ``info["keypoints"]``. ``camera``: the request's
    intrinsics fields (``intrinsics``, ``focal_px``, ``focal_35mm``, as sent); with them, or an EXIF
    35 mm-equivalent focal length, ``info["camera"]`` is the real camera the answer is put in. ``want_landmarks`` (the
    refinement will use them): without ``keypoints`` the person model runs for its landmarks even
    when both masks were given (its mask is then not used).

    The one path from uploaded files to the network input: the service and the batch CLI use it
    (``hoitg evaluate`` runs the same MaskChain on its scenes' photos). Masks, in this order: given masks, given instances, then for the
    masks still missing the chain of ``segmenter`` (a ``hoitg.core.masks.segment.MaskChain``: the
    external segmenter, the person model, GrabCut in ``object_box``, the bundled U-Net), else
    none (a zero mask channel). Mask info: ``{"source", "human", "object", "confidence",
    "segment_ms", "warnings", "person"}``. A photo-only request in which the person model finds
    no person is refused (422): the answer would have nothing to do with the photo.
    """
    from hoitg.core.masks.segment import MaskChain, MaskState

    pre = pre or PAPER_PREPROCESSING
    header = image_header(data, "image")
    kind, (sw, sh), orient, exif_f35 = header
    check_pixels(sw, sh, "image", max_megapixels)
    shape = (sw, sh) if orient in (5, 6, 7, 8) else (sh, sw)  # (h, w) upright
    obox = parse_box(object_box, "object_box", shape)
    box = parse_box(bbox, "bbox", shape)
    real_camera = parse_camera(camera or {}, shape, exif_f35)
    try:
        kps = parse_keypoints(keypoints, shape[:2])
    except ValueError as e:
        raise InputError(422, str(e)) from None
    st = MaskState()
    img, ws = _photo_and_masks(st, pool or _Inline, data, header, hm_bytes, om_bytes, instances, object_name,
                               shape, box, max_megapixels, pre, reduced_decode, obox)
    photo = (shape, box, obox, kps, real_camera)  # in the photo's pixels
    shape, box, obox, kps, real_camera = _to_work(ws, *photo)
    t_decode = time.perf_counter()
    pm = getattr(segmenter, "person_model", None)
    wants_person = want_landmarks and kps is None and pm is not None
    chain = segmenter if segmenter is not None else MaskChain()
    seg_s, landmark_warning = _segment(chain, img, st, object_id, object_name, obox, pm if wants_person else None)
    if ws.k > 1 and "given" not in st.sources and "instances" not in st.sources:
        # the scale was guessed before any mask existed (a photo only, or object_box): where the masks the chain
        # found need a larger crop of the photo than that scale keeps, the photo is worked again at the scale
        # they allow (the models' own inputs are smaller than either: the masks come out alike)
        k = _scale_masks_allow(st.masks, ws.k, photo[0], photo[1], pre, photo[2])
        if k < ws.k:
            t = time.perf_counter()
            ws, st = WorkScale(k, tuple(photo[0][:2])), MaskState()
            img = decode_reduced(data, header, ws, max_megapixels)
            shape, box, obox, kps, real_camera = _to_work(ws, *photo)
            landmark_warning = _segment(chain, img, st, object_id, object_name, obox, pm if wants_person else None)[1]
            seg_s += time.perf_counter() - t  # the second decoding counts as the masks' work
    boxes = mask_boxes(st.masks)
    if st.masks[0] is None and st.person_model_ran:
        raise InputError(422, "no person found in the photo: the person model saw none. Send the person's mask "
                              "(human_mask) or instances with a person, or a photo in which the person is visible")
    info = _mask_info(st, shape, boxes, seg_s, landmark_warning, ws.k)
    info.update(keypoints=kps, work_scale=ws.k, camera=real_camera)
    if st.sources[1] == "object_box":  # the box the object's mask was cut from: evidence for the object fit too
        info["object_box"] = [float(v) for v in obox]
    prep = prepare(img, st.masks[0], st.masks[1], box, shape, pre, boxes)
    prep.scale = ws
    return prep, st.masks, info, t_decode


def _to_work(ws: WorkScale, shape, box, obox, kps, camera):
    """The request's pixel fields (photo px) in the photo reduced by ``ws.k``: from there on the reduced photo is
    the photo; the answer is put back in the photo's pixels (``Result.to_photo_pixels``)."""
    if ws.k == 1:
        return shape, box, obox, kps, camera
    return ws.hw, ws.box_to_work(box), ws.box_to_work(obox), _keypoints_to_work(kps, ws), _camera_to_work(camera, ws)


def _segment(chain, img, st, object_id: int, object_name: str, obox, person_model=None):
    """The masks still missing, from ``chain`` (without segmenters it still runs GrabCut in ``obox``), and the
    person model's landmarks where ``person_model`` is given and the chain did not run it -> (seconds, the
    landmarks' warning or None)."""
    seg_s, warning = 0.0, None
    if any(m is None for m in st.masks):
        seg_s = chain.run(img, st, object_id, object_name, obox)
    if person_model is not None and st.person is None and not st.person_model_ran:
        t = time.perf_counter()
        st.person, warning = find_landmarks(person_model, img, st.masks[0])
        seg_s += time.perf_counter() - t
    return seg_s, warning


def _scale_masks_allow(masks, k: int, shape, bbox, pre, object_box=None) -> int:
    """The work scale (at most ``k``) the masks found in the photo reduced by ``k`` allow; ``k`` where no person's
    mask was found (nothing to go by)."""
    if masks[0] is None or not masks[0].any():
        return k
    boxes = [mask_box(m) * k for m in masks if m is not None and m.any()]  # photo px, to a block
    if object_box is not None:
        boxes.append(np.asarray(object_box, np.float64))
    return min(k, _boxes_allow(boxes, shape, bbox, pre))


def _photo_and_masks(st, pool, data, header, hm_bytes, om_bytes, instances, object_name, shape, box,
                     max_megapixels, pre, reduced_decode: bool, obox=None):
    """The photo decoded and the given masks read into ``st`` -> (the photo at its work scale, the WorkScale).

    The photo decodes at once, beside the masks (``pool``: the caller's, a Reconstructor's). Where both masks come
    as files (or both from ``instances``, or the person's as a file and the object's ``obox``) they choose the
    scale (hoitg.core.decode.work_scale), first read at twice the scale a crop box of half the photo's shorter
    side would allow (at least 2, at most 8); with files, a large JPEG then decodes in the DCT domain at that
    guessed scale (where the masks choose a larger one, the decoded photo is averaged down further; a smaller
    one decodes it again). A large JPEG with restart markers decodes on both cores (``jpeg_bands``): then the two
    mask files are read first, side by side, and the photo decodes at the scale they chose."""
    kind, (sw, sh), orient = header[:3]
    guess = choose_scale(SPECULATED_CROP * min(shape[:2]), None, pre.crop_px, 0)
    both_files = hm_bytes is not None and om_bytes is not None
    with_box = hm_bytes is not None and om_bytes is None and not instances and obox is not None
    # no mask at all (a photo only, or object_box): the models that make them see views far smaller than the photo,
    # so it is worked at the guessed scale from the start (prepare_inputs works it again where their masks need less)
    unmasked = hm_bytes is None and om_bytes is None and not instances
    large = reduced_decode and max(sw, sh) > EARLY_DECODE_MAX_SIDE
    if large and both_files and kind == "jpeg" and can_cut(data):
        # restart markers: the JPEG decodes on both cores (hoitg.core.decode.jpeg_bands), so the masks go first (side
        # by side) and the photo then decodes at the scale they choose, not at a guess
        ws, masks = given_mask_files(pool, hm_bytes, om_bytes, shape, orient, max_megapixels, pre, box,
                                     first_look=min(8, 2 * guess))
        st.set(0, masks[0], "given", 1.0)
        st.set(1, masks[1], "given", 1.0)
        return decode_reduced(data, header, ws, max_megapixels), ws
    dct = WorkScale(guess if large and (both_files or with_box or unmasked) and kind == "jpeg" else 1, tuple(shape[:2]))
    decoding = pool.submit(decode_reduced, data, header, dct, max_megapixels)
    ws = WorkScale(guess if large and unmasked else 1, tuple(shape[:2]))
    if both_files:
        ws, masks = given_mask_files(pool, hm_bytes, om_bytes, shape, orient, max_megapixels, pre, box,
                                     first_look=min(8, 2 * guess), beside=dct.k == 1)
        st.set(0, masks[0], "given", 1.0)
        st.set(1, masks[1], "given", 1.0)
    elif with_box:
        ws, human = _person_file_beside_box(hm_bytes, obox, shape, orient, max_megapixels, pre, box,
                                            min(8, 2 * guess))
        st.set(0, human, "given", 1.0)
    else:
        _given_masks(st, hm_bytes, om_bytes, instances, object_name, shape, orient, max_megapixels, pre)
        if st.sources == ["instances", "instances"]:
            ws = _reduce_known_masks(st, shape, box, pre, min(8, 2 * guess))
    img = decoding.result()
    if ws.k % dct.k == 0:
        return reduce_image(img, ws.k // dct.k), ws
    return decode_reduced(data, header, ws, max_megapixels), ws


def _given_masks(st, hm_bytes, om_bytes, instances, object_name, shape, orient, max_megapixels, pre) -> None:
    """The masks a request sends (one PNG file, else COCO instances) into the mask state ``st``."""
    from hoitg.core.masks import instances as inst

    if hm_bytes is not None or om_bytes is not None:  # one of them (two files are read by given_mask_files)
        for k, (raw, what) in enumerate(((hm_bytes, "human_mask"), (om_bytes, "object_mask"))):
            if raw is not None:
                st.set(k, _MaskFile(raw, what, shape, orient, max_megapixels, pre.mask_threshold).full(), "given", 1.0)
    elif instances:
        found = list(inst.pick_masks(inst.parse_instances(instances), object_name, shape))
        if found[0] is None and found[1] is None:
            raise InputError(422, "instances hold neither a person nor an object mask")
        for k in range(2):
            if found[k] is not None:
                st.set(k, found[k], "instances", 1.0)


class _MaskFile:
    """A mask sent as a file, read as little as its use needs: its header at once (the size, the kind: 400,
    413, 415 as for any file), then the whole of it (``full``) or only each k x k block's middle pixel
    (``sampled``: the rows those pixels lie on, where ``PngRows`` can read them alone)."""

    def __init__(self, raw: bytes, what: str, shape, orient: int, max_megapixels: float, threshold: int):
        self.header = image_header(raw, what)
        check_pixels(*self.header[1], what, max_megapixels)
        self.raw, self.what, self.shape, self.orient = raw, what, shape, orient
        self.max_megapixels, self.threshold = max_megapixels, threshold
        # drawn on the upright photo (a mask of the stored size is turned like the photo: in full)
        self._rows = self.header[0] == "png" and tuple(self.header[1]) == (shape[1], shape[0])
        self._full = None

    def full(self) -> np.ndarray:
        """bool [H, W]; 422 where it is empty or of another size than the photo."""
        if self._full is None:
            # the rows read as a first look reads them (every row here); else OpenCV's decode
            gray = self._read(1) if isinstance(self._rows, PngRows) else None
            if gray is None:
                gray = decode_image(self.raw, self.what, self.max_megapixels, grayscale=True, header=self.header)
            self._full = binarise_mask(gray, self.shape, self.what, self.orient, self.threshold)
        return self._full

    def _read(self, k: int):
        if self._rows is True:
            self._rows = PngRows.open(self.raw)
        return self._rows.sampled(sample_indices(self.shape[0], k), k) if self._rows else None

    def sampled(self, k: int) -> np.ndarray | None:
        """bool, the photo's size reduced by ``k``: each block's middle pixel; None where that leaves nothing."""
        got = self._read(k)
        m = got >= self.threshold if got is not None else sample_mask(self.full(), k)
        return m if m.any() else None


def given_mask_files(pool, hm_bytes: bytes, om_bytes: bytes, shape, orient: int, max_megapixels: float, pre,
                     bbox=None, first_look: int = 8, beside: bool = True):
    """Both masks sent as files -> (WorkScale, [human, object] bool masks at its size). The scale is chosen from
    the masks read at every ``first_look``-th pixel (``hoitg.core.decode.work_scale``), which are the masks
    when that is the scale chosen; where they leave nothing there (a mask smaller than that), the photo is
    worked at its own size. ``beside``: the masks are read side by side (one on the pool), else one after the
    other here (where a large photo's decoding on the pool is the longer task: it keeps a core of its own)."""
    files = [_MaskFile(raw, what, shape, orient, max_megapixels, pre.mask_threshold)
             for raw, what in ((hm_bytes, "human_mask"), (om_bytes, "object_mask"))]

    def both(read):
        if not beside:
            return [read(f) for f in files]
        first = pool.submit(read, files[0])
        second = read(files[1])
        return [first.result(), second]

    looks = both(lambda f: f.sampled(first_look))
    k = _choose_k(looks, first_look, shape, bbox, pre)
    if k > 1:
        masks = looks if k == first_look else both(lambda f: f.sampled(k))
        if all(m is not None for m in masks):
            return WorkScale(k, tuple(shape[:2])), masks
        # (one look may find a mask a few pixels wide that another misses): the photo's own size
    return WorkScale(1, tuple(shape[:2])), both(lambda f: f.full())


def _choose_k(looks, first_look: int, shape, bbox, pre, object_box=None) -> int:
    """The work scale from both masks read at every ``first_look``-th pixel (None: a mask that left nothing; with
    ``object_box``, the object's box stands for its mask): the crop box from their boxes (or ``bbox``), and the
    person's landmark view from the human mask's box."""
    if any(m is None for m in looks):
        return 1
    boxes = [mask_box(m) * first_look for m in looks]  # photo px, to a block
    if object_box is not None:
        boxes = [boxes[0], np.asarray(object_box, np.float64)]
    return _boxes_allow(boxes, shape, bbox, pre)


def _boxes_allow(boxes, shape, bbox, pre) -> int:
    """The work scale that boxes (photo px; the person's first) allow: ``choose_scale`` on the crop box they (or
    ``bbox``) make and on the person's landmark view."""
    from hoitg.core.masks.person import LANDMARK_PX, ROI_SCALE

    side = square_crop_box(interaction_box(shape, None, None, bbox, boxes), pre.box_expansion)[2]
    return choose_scale(side, ROI_SCALE * max(boxes[0][2:]), pre.crop_px, LANDMARK_PX)


def _person_file_beside_box(hm_bytes: bytes, obox, shape, orient: int, max_megapixels: float, pre, bbox,
                            first_look: int):
    """The person's mask as a file and the object's ``object_box`` -> (WorkScale, the person's mask at its size):
    the scale chosen as for two mask files, the box in place of the object's mask (GrabCut then cuts it from
    the reduced photo)."""
    f = _MaskFile(hm_bytes, "human_mask", shape, orient, max_megapixels, pre.mask_threshold)
    look = f.sampled(first_look)
    k = _choose_k([look], first_look, shape, bbox, pre, obox)
    if k > 1:
        m = look if k == first_look else f.sampled(k)
        if m is not None:
            return WorkScale(k, tuple(shape[:2])), m
    return WorkScale(1, tuple(shape[:2])), f.full()


def _reduce_known_masks(st, shape, bbox, pre, first_look: int) -> WorkScale:
    """Both masks already at the photo's size (from ``instances``) -> the work scale, chosen and applied to them as
    to mask files (``given_mask_files``)."""
    some = lambda m: m if m.any() else None  # noqa: E731
    k = _choose_k([some(sample_mask(m, first_look)) for m in st.masks], first_look, shape, bbox, pre)
    if k > 1:
        small = [some(sample_mask(m, k)) for m in st.masks]
        if all(m is not None for m in small):
            st.masks[0], st.masks[1] = small
            return WorkScale(k, tuple(shape[:2]))
    return WorkScale(1, tuple(shape[:2]))


def _keypoints_to_work(kps, ws: WorkScale):
    if kps is None:
        return None
    rows, kind = kps
    return [(*(float(v) for v in ws.to_work((x, y))), sc) for x, y, sc in rows], kind


def _camera_to_work(cam: dict | None, ws: WorkScale):
    if cam is None:
        return None
    return dict(cam, focal_px=[float(f) / ws.k for f in cam["focal_px"]],
                principal_px=[float(v) for v in ws.to_work(cam["principal_px"])])


def _mask_info(st, shape, boxes, seg_s: float, landmark_warning, k: int = 1) -> dict:
    """The answer's ``masks`` facts from the final mask state: sources, confidence, time, warnings, person.
    ``k``: the photo is worked at 1/k (its warnings count the photo's pixels)."""
    info = {"source": combine_sources(st.sources), "human": st.sources[0], "object": st.sources[1],
            "confidence": {"human": st.confidence[0], "object": st.confidence[1]},
            "segment_ms": round(seg_s * 1000, 2),
            "warnings": mask_warnings(st.masks, st.sources, st.confidence, shape, boxes, k)}
    info["warnings"].extend(st.notes)
    if landmark_warning:
        info["warnings"].append(landmark_warning)
    if st.person_fallback:
        info["warnings"].insert(0, "the person model found no person; the person's mask comes from the bundled "
                                   "segmenter instead: check it (return_masks=1) or send human_mask")
    if st.person is not None:
        info["person"] = person_summary(st.person)
    return info
