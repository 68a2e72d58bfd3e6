"""POST /v1/reconstruct: one photo (and its masks, or none) -> the human mesh, the object's R and T,
and the GLB. The request's path: admission (before any decoding), decode and crop (off the event
loop), the micro-batcher, the answer in the photo's camera, the refinement, the GLB; one deadline
over all of it."""
from __future__ import annotations

import asyncio
import json
import time
from dataclasses import dataclass
from typing import Annotated, Literal, Optional, Union

from fastapi import APIRouter, Depends, File, Form, Query, Request, UploadFile
from fastapi.responses import JSONResponse, Response
from pydantic import BeforeValidator
from starlette.exceptions import HTTPException

from hoitg.core.bundle.catalog import UnknownObjectError
from hoitg.core.common.errors import InputError
from hoitg.core.request.request import FieldError
from hoitg.core.request.request import Request as ReconstructRequest
from hoitg.core.fit.refine import RefineMode
from hoitg.core.answer.results import b64, mask_png
from hoitg.core.reconstructor import photo_masks
from hoitg.service.batcher import QueueFull
from hoitg.service.http import GLB, JSON, error, error_responses, negotiate
from hoitg.service.schemas import Answer
from hoitg.service.state import StateDep

router = APIRouter(tags=["reconstruct"])
Include = Literal["glb", "vertices"]


def _split_commas(v):
    """``include=glb,vertices`` (one value, comma-separated) as well as ``include=glb&include=vertices``."""
    if v is None:
        return None
    return [x.strip() for item in (v if isinstance(v, list) else [v]) for x in str(item).split(",") if x.strip()]


@dataclass
class ReconstructForm:
    """The multipart form of POST /v1/reconstruct and /v1/reconstruct/glb (one dependency, two operations)."""

    image: object
    object: str
    human_mask: object = None
    object_mask: object = None
    instances: str | None = None
    bbox: str | None = None
    object_box: str | None = None
    keypoints: str | None = None
    refine: RefineMode | None = None
    contact: str | None = None
    camera: dict | None = None

    def to_request(self, image: bytes, human_mask: bytes | None, object_mask: bytes | None,
                   refine: str | None) -> ReconstructRequest:
        """The form as core's Request: the files' bytes (read under the upload limit) and the fields as sent
        (core parses and checks them); ``refine``: the query's mode, else the form's."""
        return ReconstructRequest(image, self.object, human_mask, object_mask, self.instances, self.bbox,
                                  self.object_box, self.keypoints, refine, self.camera or {}, self.contact)


def reconstruct_form(
    image: Annotated[Union[UploadFile, str], File(description="JPEG or PNG photo (a file part; a plain form part "
                                                              "holding the bytes is read too)")],
    object: Annotated[str, Form(min_length=1, description="catalog name (e.g. chairblack) or id")],
    human_mask: Annotated[Optional[Union[UploadFile, str]], File(description="mask of the person, image-sized")] = None,
    object_mask: Annotated[Optional[Union[UploadFile, str]], File(description="mask of the object, image-sized")] = None,
    instances: Annotated[Optional[str], Form(description="Detectron2/COCO-style instances JSON")] = None,
    bbox: Annotated[Optional[str], Form(description="[x, y, w, h] of the interaction region")] = None,
    object_box: Annotated[Optional[str], Form(description="[x, y, w, h] around the object: its mask is cut "
                                                          "out of the box by GrabCut when no object mask is sent")] = None,
    keypoints: Annotated[Optional[str], Form(description="the person's 2D landmarks, JSON [[x, y, score], ...]: "
                                                         "17 (COCO) or 33 (BlazePose) rows, photo px")] = None,
    refine: Annotated[Optional[RefineMode], Form(description="which fits run after the network (the query's "
                                                             "refine wins; default: the server's)")] = None,
    contact: Annotated[Optional[str], Form(description="the body parts that touch the object, comma-separated: "
                                                       "hands, left_hand, right_hand, pelvis, back, feet (or none); "
                                                       "without it they are found from the photo")] = None,
    focal_px: Annotated[Optional[str], Form(description="the photo camera's focal length, px: f or [fx, fy] "
                                                        "(the answer is then in that camera)")] = None,
    intrinsics: Annotated[Optional[str], Form(description="[fx, fy, cx, cy] of the photo's camera, px")] = None,
    focal_35mm: Annotated[Optional[str], Form(description="35 mm-equivalent focal length, mm (as phones "
                                                          "report it)")] = None,
) -> ReconstructForm:
    return ReconstructForm(image, object, human_mask, object_mask, instances, bbox, object_box, keypoints, refine,
                           contact, {"focal_px": focal_px, "intrinsics": intrinsics, "focal_35mm": focal_35mm})


FormDep = Annotated[ReconstructForm, Depends(reconstruct_form)]
RefineQuery = Annotated[Optional[RefineMode], Query(description="which fits run after the network, to the masks and "
                                                                "landmarks (default: the server's, HOITG_REFINE)")]
IncludeQuery = Annotated[Optional[list[Include]], BeforeValidator(_split_commas),
                         Query(description="'glb' embeds the GLB (base64) in the JSON; 'vertices' adds both meshes' "
                                           "vertices (faces: /v1/objects/{name}/mesh, /v1/body/faces); repeat the "
                                           "parameter or separate with commas")]
MasksQuery = Annotated[bool, Query(description="return the masks used, as base64 PNG")]
OCTETS = "application/octet-stream"
ERRORS = error_responses(400, 401, 404, 406, 408, 413, 415, 422, 500, 503)


@router.post("/v1/reconstruct", summary="reconstruct the human and the object from one image (JSON)",
             responses={200: {"model": Answer, "description": "the answer: the object's R and T, the human's "
                                                              "joints, the camera, the masks used, the fit's report "
                                                              "(the GLB itself: /v1/reconstruct/glb)"}, **ERRORS})
async def reconstruct(
    request: Request, s: StateDep, form: FormDep, refine: RefineQuery = None,
    format: Annotated[Optional[Literal["json", "glb"]], Query(
        deprecated=True, description="glb answers with the GLB instead (kept for curl and older clients: "
                                     "POST /v1/reconstruct/glb is the GLB's own operation); so does an Accept "
                                     "header that prefers model/gltf-binary")] = None,
    include: IncludeQuery = None, return_masks: MasksQuery = False,
):
    answer_type = (GLB if format == "glb" else JSON) if format is not None else negotiate(
        request.headers.get("accept"))
    if answer_type is None:
        return error(406, f"cannot answer as {request.headers.get('accept')!r}: this endpoint gives "
                           f"{JSON} or {GLB} (or send format=json|glb)")
    includes = set(include or ())
    out = await run(s, form, refine, answer_type == GLB or "glb" in includes, includes, return_masks)
    return _v1_answer(out, answer_type == GLB)


@router.post("/v1/reconstruct/glb", summary="reconstruct the human and the object from one image (GLB)",
             response_class=Response,
             responses={200: {"content": {GLB: {"schema": {"type": "string", "format": "binary"}},
                                          OCTETS: {"schema": {"type": "string", "format": "binary"}}},
                              "description": "both meshes as one GLB (glTF's frame, the photo's camera, R and T in "
                                             "its extras); R and T also in the X-HOITG-Rotation / "
                                             "X-HOITG-Translation headers"}, **ERRORS})
async def reconstruct_glb(request: Request, s: StateDep, form: FormDep, refine: RefineQuery = None):
    out = _v1_answer(await run(s, form, refine, True, set(), False), True)
    accept = (request.headers.get("accept") or "").lower()
    if out.status_code == 200 and OCTETS in accept and GLB not in accept:
        # the same bytes, labelled for clients (and generators) that know only octet streams
        out.headers["content-type"] = OCTETS
    return out


@dataclass
class Outcome:
    """One request's answer (the JSON's dict), its GLB (when asked for) and the typed result behind both."""

    answer: dict
    glb: bytes | None
    result: object  # hoitg.core.answer.results.Result


def _v1_answer(out: Outcome, want_glb: bool) -> Response:
    answer = out.answer
    if want_glb:
        return Response(out.glb, media_type=GLB,
                        headers={"X-HOITG-Rotation": json.dumps(answer["object"]["rotation"]),
                                 "X-HOITG-Translation": json.dumps(answer["object"]["translation"])})
    # the answer as its typed model (the OpenAPI schema), sent with exactly the fields it was given
    return JSONResponse(Answer.model_validate(answer).model_dump(mode="json", exclude_unset=True))


async def run(s, form: ReconstructForm, refine, want_glb: bool, includes: set, return_masks: bool):
    """One reconstruction as the service runs it (/v1 and the Open Inference Protocol's /v2 infer): admission
    (before any decoding; the Guard asked the same before the upload was read, and it may have filled since:
    requests being prepared, queued or inferred count), then the request under its deadline. -> an
    :class:`Outcome`; a refusal is an HTTPException, which the app answers in the path's error shape
    (``{"detail"}`` on /v1, ``{"error"}`` on /v2)."""
    if not s.ready:
        raise HTTPException(503, f"not ready yet: {s.phase}", {"Retry-After": "1"})
    busy = s.busy()
    if busy:
        raise HTTPException(503, busy, {"Retry-After": "1"})
    s.admitted += 1
    s.before_inference += 1
    ticket = {"inferred": False}
    mode = refine or form.refine
    try:
        return await _reconstruct(s, form, mode.value if mode else None, want_glb, includes, return_masks, ticket)
    except asyncio.TimeoutError:
        raise HTTPException(503, f"the request took longer than {s.settings.request_timeout_s:g} s; retry later",
                            {"Retry-After": "5"}) from None
    finally:
        s.admitted -= 1
        if not ticket["inferred"]:
            s.before_inference -= 1
        if s.admitted == 0:
            s.trim_memory()


async def _reconstruct(s, form: ReconstructForm, refine: str | None, want_glb: bool, includes: set,
                       return_masks: bool, ticket: dict):
    """The request through the server's Reconstructor (hoitg.core.reconstructor): its first half off the event
    loop, the micro-batcher for the network, its second half off the loop again; then the GLB, the extras the
    query asked for and the timings."""
    t0 = time.perf_counter()
    st = s.settings
    deadline = t0 + st.request_timeout_s
    left = lambda: max(0.001, deadline - time.perf_counter())  # noqa: E731
    limit = int(st.max_upload_mb * 1024 * 1024)
    data = await _read(form.image, "image", limit)
    # an empty file part (a form submitted without choosing a mask) means "no mask"
    hm = (await _read(form.human_mask, "human_mask", limit) or None) if form.human_mask is not None else None
    om = (await _read(form.object_mask, "object_mask", limit) or None) if form.object_mask is not None else None
    rc = s.reconstructor
    req = form.to_request(data, hm, om, refine)
    try:  # decoding and warping take tens of ms on a photo: off the event loop
        p = await s.off_loop(left(), rc.prepare, req)
    except UnknownObjectError as e:
        raise HTTPException(404, str(e)) from None
    except FieldError as e:
        raise HTTPException(422, str(e)) from None
    t_decode, mask_info = p.decoded, p.info
    t_pre = time.perf_counter()
    try:
        out, batch = await asyncio.wait_for(s.batcher.submit(p.prep.crop, p.object_id), left())
    except QueueFull as e:
        raise HTTPException(503, f"{e}; retry shortly", {"Retry-After": "1"}) from None
    ticket["inferred"] = True
    s.before_inference -= 1
    t_inf = time.perf_counter()
    result = await s.off_loop(left(), rc.finish, p, out)
    t_ref = time.perf_counter()
    glb = await s.off_loop(left(), result.glb) if want_glb else None
    pngs = {k: (b64(mask_png(m)) if m is not None else None)
            for k, m in zip(("human_png", "object_png"), photo_masks(p))} if return_masks else None
    t_post = time.perf_counter()
    t_ort = min(batch.inference_s, t_inf - t_pre)
    timings = {"decode": t_decode - t0, "segment": mask_info["segment_ms"] / 1000,
               "preprocess": t_pre - t_decode - mask_info["segment_ms"] / 1000,
               "queue_wait": t_inf - t_pre - t_ort, "inference": t_ort,
               "refine": t_ref - t_inf, "postprocess": t_post - t_ref, "total": t_post - t0}
    for k, v in timings.items():
        s.metrics.stage.labels(k).observe(v)
    ms = {k: round(v * 1000, 2) for k, v in timings.items()}
    ms["ort_batch"] = batch.size
    answer = result.to_answer(vertices="vertices" in includes, masks_png=pngs, timings_ms=ms,
                              glb_base64=b64(glb) if "glb" in includes else None)
    return Outcome(answer, glb, result)


async def _read(f, what: str, limit: int) -> bytes:
    """A file field's bytes: an uploaded file part, or a plain form part (no filename), as some clients send
    them, whose bytes the form parser decoded as text (Latin-1 for anything that is not UTF-8: every JPEG and
    PNG; so encoding it back gives the bytes sent)."""
    if isinstance(f, (bytes, bytearray)):
        data = bytes(f)
    elif isinstance(f, str):
        try:
            data = f.encode("latin-1")
        except UnicodeEncodeError:
            data = f.encode("utf-8")
    else:
        data = await f.read(limit + 1)
    if len(data) > limit:
        raise InputError(413, f"{what} is larger than {limit / 2**20:g} MB: send a smaller file")
    return data
