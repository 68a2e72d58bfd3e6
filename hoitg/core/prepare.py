"""The request's first half: bytes -> decoded photo and masks -> the mask chain for what is missing -> the
crop (``prepare_inputs``). Every field is checked before any mask is made or segmenter runs."""
from __future__ import annotations

import time

from hoitg.core.bundle.bundle import PAPER_PREPROCESSING
from hoitg.core.common.errors import InputError
from hoitg.core.common.work_grid import mask_boxes
from hoitg.core.crop.crop import interaction_box, prepare, square_crop_box
from hoitg.core.decode.image import (
    binarise_mask,
    check_pixels,
    decode_image,
    image_header,
    jpeg_reduction,
)
from hoitg.core.masks.checks import (
    combine_sources,
    find_landmarks,
    mask_warnings,
    person_summary,
)
from hoitg.core.request.fields import parse_box, parse_camera, parse_keypoints

EARLY_DECODE_MAX_SIDE = 2048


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
                   object_box=None, keypoints=None, want_landmarks: bool = False, reduced_decode: bool = False,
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
    # the photo decodes at once, beside the masks, unless a reduced decode may apply (it needs the
    # masks' box first; below 2048 px it would save at most a 1/2 reduction)
    pool = pool or _Inline  # the caller's (a Reconstructor's), else one after the other here
    early = pool.submit(decode_image, data, "image", max_megapixels, False, header) \
        if max(sw, sh) <= EARLY_DECODE_MAX_SIDE or not reduced_decode else None
    _given_masks(st, pool, hm_bytes, om_bytes, instances, object_name, shape, orient, max_megapixels, pre)
    pm = getattr(segmenter, "person_model", None)
    wants_person = want_landmarks and kps is None and pm is not None
    if early is not None:
        img, reduce, boxes = early.result(), 1, None
    else:
        img, reduce, boxes = _late_decode(data, header, st, box, shape, max_megapixels, pre,
                                          reduced_decode and kind == "jpeg", wants_person)
    t_decode = time.perf_counter()
    seg_s = 0.0
    if any(m is None for m in st.masks):  # without segmenters the chain still runs GrabCut in object_box
        seg_s = (segmenter if segmenter is not None else MaskChain()).run(img, st, object_id, object_name, obox)
    landmark_warning = None
    if wants_person and st.person is None and not st.person_model_ran:
        t = time.perf_counter()
        st.person, landmark_warning = find_landmarks(pm, img, st.masks[0], reduce)
        seg_s += time.perf_counter() - t
    if boxes is None:  # the masks are final now (where the reduction found both, they were then)
        boxes = mask_boxes(st.masks)
    if st.masks[0] is None and st.person_model_ran:
        raise InputError(422, "no person found in the photo: the person model saw none. Send the person's mask "
                              "(human_mask) or instances with a person, or a photo in which the person is visible")
    info = _mask_info(st, shape, boxes, seg_s, landmark_warning)
    info.update(keypoints=kps, decoded_at=f"1/{reduce}", camera=real_camera)
    if st.sources[1] == "object_box":  # the box the object's mask was cut from: evidence for the object fit too
        info["object_box"] = [float(v) for v in obox]
    return prepare(img, st.masks[0], st.masks[1], box, reduce, shape, pre, boxes), st.masks, info, t_decode


def _given_masks(st, pool, hm_bytes, om_bytes, instances, object_name, shape, orient, max_megapixels, pre) -> None:
    """The masks a request sends (PNG files, else COCO instances) into the mask state ``st``."""
    from hoitg.core.masks import instances as inst

    if hm_bytes is not None or om_bytes is not None:
        given = [(k, raw, what) for k, (raw, what) in enumerate(((hm_bytes, "human_mask"), (om_bytes, "object_mask")))
                 if raw is not None]
        # two PNG masks decode at once (OpenCV lets go of the GIL): ~6 ms each at 1080p
        decode = lambda g: binarise_mask(decode_image(g[1], g[2], max_megapixels, grayscale=True), shape,  # noqa: E731
                                         g[2], orient, pre.mask_threshold)
        # the first on the pool (beside the photo), the last here: three decodes on two cores, none waiting
        pending = [pool.submit(decode, g) for g in given[:-1]]
        last = decode(given[-1])
        decoded = [f.result() for f in pending] + [last]
        for (k, _, _), m in zip(given, decoded):
            st.set(k, m, "given", 1.0)
    elif instances:
        found = list(inst.pick_masks(inst.parse_instances(instances), object_name, shape))
        if found[0] is None and found[1] is None:
            raise InputError(422, "instances hold neither a person nor an object mask")
        for k in range(2):
            if found[k] is not None:
                st.set(k, found[k], "instances", 1.0)


def _late_decode(data, header, st, box, shape, max_megapixels, pre, may_reduce: bool, wants_person: bool):
    """The photo decoded after the masks -> (RGB, reduction, the masks' boxes or None). With ``reduced_decode``
    (off by default), where both masks are known and so the crop box is, a JPEG larger than 2048 px is decoded
    in the DCT domain at 1/2, 1/4 or 1/8 of its size while the network's input still gets REDUCTION_MARGIN x its
    size from it, and the person model (when it runs, for the landmarks) as much as its own input of the person.
    It saves little beside the exact decode, and moves the answers about 4x what re-encoding the photo does
    (docs/SERVICE.md, "Large photos")."""
    reduce, boxes = 1, None
    if may_reduce and all(m is not None for m in st.masks):
        boxes = mask_boxes(st.masks)
        side = square_crop_box(interaction_box(shape, *st.masks, box, boxes), pre.box_expansion)[2]
        reduce = jpeg_reduction(side, pre.crop_px)
        if wants_person:  # BlazePose's landmark crop: the person's box, squared and expanded 1.25x
            _, _, pw, ph = boxes[0]
            from hoitg.core.masks.person import LANDMARK_PX, ROI_SCALE

            reduce = min(reduce, jpeg_reduction(ROI_SCALE * max(pw, ph), LANDMARK_PX))
    return decode_image(data, "image", max_megapixels, header=header, reduce=reduce), reduce, boxes


def _mask_info(st, shape, boxes, seg_s: float, landmark_warning) -> dict:
    """The answer's ``masks`` facts from the final mask state: sources, confidence, time, warnings, person."""
    info = {"source": combine_sources(st.sources), "human": st.sources[0], "object": st.sources[1],
            "confidence": {"human": st.confidence[0], "object": st.confidence[1]},
            "segment_ms": round(seg_s * 1000, 2),
            "warnings": mask_warnings(st.masks, st.sources, st.confidence, shape, boxes)}
    info["warnings"].extend(st.notes)
    if landmark_warning:
        info["warnings"].append(landmark_warning)
    if st.person_fallback:
        info["warnings"].insert(0, "the person model found no person; the person's mask comes from the bundled "
                                   "segmenter instead: check it (return_masks=1) or send human_mask")
    if st.person is not None:
        info["person"] = person_summary(st.person)
    return info
