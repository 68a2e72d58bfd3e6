"""The Open Inference Protocol (KServe v2, as Triton's and KServe's clients speak it): health, metadata and
inference of the whole reconstruction (the photo in, R, T, meshes and the GLB out: not the network's raw
crop tensors, which no client could prepare). Errors on /v2 are ``{"error": "..."}``, as v2 says.

Inference: ``POST /v2/models/{name}[/versions/{v}]/infer`` with the JSON request, or with Triton's binary
tensor extension (the JSON header of ``Inference-Header-Content-Length`` bytes, then each binary input's
bytes; a BYTES element is a 4-byte little-endian length and its bytes). File inputs sent in the JSON itself
(no binary extension) are base64 strings. Outputs are JSON, or binary where the request asks for it (an
output's ``parameters.binary_data`` or the request's ``parameters.binary_data_output``); the GLB in a JSON
answer is base64 (its ``parameters.content_encoding``).
"""
from __future__ import annotations

import base64
import binascii
import json
import struct
from typing import Optional

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response

from hoitg import __version__
from hoitg.core.fit.refine import RefineMode
from hoitg.service import schemas as S
from hoitg.service.http import error, error_responses, get_and_head
from hoitg.service.routers.reconstruct import ReconstructForm, run
from hoitg.service.state import StateDep

router = APIRouter(tags=["v2"])

# what /infer takes and gives (also the model metadata's inputs and outputs)
INPUTS = [
    {"name": "image", "datatype": "BYTES", "shape": [1], "doc": "the photo's file (JPEG or PNG)", "required": True},
    {"name": "object", "datatype": "BYTES", "shape": [1], "doc": "catalog name (e.g. chairblack) or id",
     "required": True},
    {"name": "human_mask", "datatype": "BYTES", "shape": [1], "doc": "the person's mask, photo-sized PNG"},
    {"name": "object_mask", "datatype": "BYTES", "shape": [1], "doc": "the object's mask, photo-sized PNG"},
    {"name": "object_box", "datatype": "FP32", "shape": [4], "doc": "[x, y, w, h] around the object, px"},
    {"name": "bbox", "datatype": "FP32", "shape": [4], "doc": "[x, y, w, h] of the interaction region, px"},
]
OUTPUTS = [
    {"name": "object_rotation", "datatype": "FP32", "shape": [3, 3], "doc": "R: p_camera = R p_template + T"},
    {"name": "object_translation", "datatype": "FP32", "shape": [3], "doc": "T, metres, OpenCV camera frame"},
    {"name": "human_vertices", "datatype": "FP32", "shape": [-1, 3], "doc": "the human mesh, camera frame"},
    {"name": "human_joints", "datatype": "FP32", "shape": [-1, 3], "doc": "the body's joints, camera frame"},
    {"name": "object_vertices", "datatype": "FP32", "shape": [-1, 3], "doc": "the object mesh, camera frame"},
    {"name": "camera", "datatype": "FP32", "shape": [4], "doc": "[fx, fy, cx, cy] of the answer's camera, px"},
    {"name": "glb", "datatype": "BYTES", "shape": [1], "doc": "both meshes as one GLB"},
    {"name": "answer", "datatype": "BYTES", "shape": [1], "doc": "/v1/reconstruct's JSON answer (fit report, "
                                                                 "masks, warnings, timings)"},
]
PARAMETERS = ("refine", "contact", "keypoints", "focal_px", "intrinsics", "focal_35mm", "instances")
_NUMPY = {"FP32": "<f4", "FP64": "<f8", "INT32": "<i4", "INT64": "<i8", "UINT8": "u1", "INT8": "i1", "FP16": "<f2"}


class OipError(Exception):
    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status, self.message = status, message


def v2_error(status: int, message: str, headers: dict | None = None) -> JSONResponse:
    return error(status, message, headers, "error")


def oip_metadata(bundle) -> dict:
    """The model's metadata: the inference's inputs and outputs (not the network's crop tensors)."""
    spec = bundle.spec

    def tensors(rows):
        return [{"name": r["name"], "datatype": r["datatype"], "shape": r["shape"]} for r in rows]

    return {"name": bundle.name, "versions": _versions(bundle),
            "platform": "hoitg", "inputs": tensors(INPUTS), "outputs": tensors(OUTPUTS),
            "parameters": {"config": spec.config, "body": spec.body.model, "precision": spec.precision,
                           "inputs": {r["name"]: r["doc"] + ("" if r.get("required") else " (optional)")
                                      for r in INPUTS},
                           "outputs": {r["name"]: r["doc"] for r in OUTPUTS},
                           "request_parameters": list(PARAMETERS)}}


def _versions(bundle) -> list[str]:
    return [str(bundle.manifest.get("version", __version__))]


def oip_model(state) -> dict:
    meta = oip_metadata(state.bundle)
    if state.runtime is not None:
        meta["parameters"]["runtime"] = state.runtime.report.get("chosen")
    return meta


def _check_model(s, name: str, version: Optional[str]):
    """None when ``name`` (and ``version``) is what this server serves, else the v2 error."""
    if s.bundle is None:
        return v2_error(503, f"not ready yet: {s.error or s.phase}", {"Retry-After": "1"})
    if name != s.bundle.name:
        return v2_error(404, f"unknown model {name!r}: this server serves {s.bundle.name!r}")
    versions = _versions(s.bundle)
    if version is not None and version not in versions:
        return v2_error(404, f"model {name!r} has no version {version!r}: it has {versions}")
    return None


@get_and_head(router, "/v2/health/live", summary="OIP liveness", response_model=S.Live, responses=error_responses(500, v2=True))
async def v2_live():
    return {"live": True}


@get_and_head(router, "/v2/health/ready", summary="OIP readiness", response_model=S.ReadyFlag,
              responses=error_responses(500, 503, v2=True))
async def v2_ready(s: StateDep):
    if not s.ready:
        return JSONResponse({"ready": False, "error": f"not ready: {s.error or s.phase}"}, 503, {"Retry-After": "1"})
    return {"ready": True}


@router.get("/v2", summary="OIP server metadata", response_model=S.ServerMeta, responses=error_responses(401, 500, v2=True))
async def v2_server():
    return {"name": "hoitg", "version": __version__, "extensions": ["binary_tensor_data"]}


@router.get("/v2/models", summary="the models this server serves", response_model=S.ModelList,
            responses=error_responses(401, 500, 503, v2=True))
async def v2_models(s: StateDep):
    if s.bundle is None:
        return v2_error(503, f"not ready yet: {s.error or s.phase}", {"Retry-After": "1"})
    m = oip_metadata(s.bundle)
    return {"models": [{"name": m["name"], "versions": m["versions"], "platform": m["platform"], "ready": s.ready}]}


@router.get("/v2/models/{name}", summary="OIP model metadata: what /infer takes and gives",
            response_model=S.OipModel, responses=error_responses(401, 404, 422, 500, 503, v2=True))
@router.get("/v2/models/{name}/versions/{version}", summary="OIP model metadata of one version",
            response_model=S.OipModel, responses=error_responses(401, 404, 422, 500, 503, v2=True))
async def v2_model(name: str, s: StateDep, version: Optional[str] = None):
    return _check_model(s, name, version) or oip_model(s)


@router.get("/v2/models/{name}/ready", summary="OIP model readiness", response_model=S.ModelReady,
            responses=error_responses(401, 404, 422, 500, 503, v2=True))
@router.get("/v2/models/{name}/versions/{version}/ready", summary="OIP readiness of one version",
            response_model=S.ModelReady, responses=error_responses(401, 404, 422, 500, 503, v2=True))
async def v2_model_ready(name: str, s: StateDep, version: Optional[str] = None):
    if s.bundle is not None:
        refused = _check_model(s, name, version)
        if refused is not None:
            return refused
    if not s.ready:
        return JSONResponse({"name": name, "ready": False, "error": f"not ready: {s.error or s.phase}"}, 503,
                            {"Retry-After": "1"})
    return {"name": name, "ready": True}


_INFER_BODY = {"requestBody": {"required": True, "content": {
    "application/json": {"schema": {"type": "object", "description": "a v2 inference request: inputs image and "
                                                                      "object (BYTES), optional masks and boxes"}},
    "application/octet-stream": {"schema": {"type": "string", "format": "binary",
                                            "description": "Triton's binary tensor extension: the JSON header "
                                                           "(Inference-Header-Content-Length bytes), then the "
                                                           "binary inputs"}}}}}


@router.post("/v2/models/{name}/infer", summary="OIP inference: the photo in, R, T, meshes and the GLB out",
             responses=error_responses(400, 401, 404, 413, 422, 500, 503, v2=True), openapi_extra=_INFER_BODY)
@router.post("/v2/models/{name}/versions/{version}/infer", summary="OIP inference on one version",
             responses=error_responses(400, 401, 404, 413, 422, 500, 503, v2=True), openapi_extra=_INFER_BODY)
async def v2_infer(name: str, request: Request, s: StateDep, version: Optional[str] = None):
    refused = _check_model(s, name, version)
    if refused is not None:
        return refused
    try:
        header, inputs = _parse_request(await request.body(), request.headers.get("inference-header-content-length"))
        form, wanted, binary = _form(header, inputs)
    except OipError as e:
        return v2_error(e.status, e.message)
    out = await run(s, form, None, "glb" in wanted, set(), False)  # its refusals: v2's shape (the app's handler)
    return _answer(name, version or _versions(s.bundle)[0], header.get("id"), out, wanted, binary)


def _parse_request(body: bytes, header_length: Optional[str]):
    """-> (the JSON header, {input name: (datatype, shape, value)}); binary inputs are cut from after the
    header in the order the header lists them."""
    if header_length is not None:
        if not (header_length.strip().isascii() and header_length.strip().isdigit()):
            raise OipError(400, "Inference-Header-Content-Length must be the JSON header's length in bytes, not "
                                f"{header_length[:40]!r}")
        if int(header_length) > len(body):
            raise OipError(400, f"Inference-Header-Content-Length is {header_length!r} but the body has "
                                f"{len(body)} bytes")
        n = int(header_length)
        head, blob = body[:n], body[n:]
    else:
        head, blob = body, b""
    try:
        header = json.loads(head)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise OipError(400, f"the inference request is not JSON ({e}); with binary inputs, send "
                            "Inference-Header-Content-Length") from None
    if not isinstance(header, dict) or not isinstance(header.get("inputs"), list):
        raise OipError(400, "the inference request needs 'inputs': a list of {name, datatype, shape, data}")
    inputs, pos = {}, 0
    for t in header["inputs"]:
        if not isinstance(t, dict) or not isinstance(t.get("name"), str):
            raise OipError(400, "each input needs a 'name', a 'datatype' and a 'shape'")
        dt, shape = str(t.get("datatype", "")).upper(), t.get("shape")
        size = (t.get("parameters") or {}).get("binary_data_size")
        if size is not None:
            if not isinstance(size, int) or size < 0 or pos + size > len(blob):
                raise OipError(400, f"input {t['name']!r}: binary_data_size {size!r} runs past the body's "
                                    f"{len(blob)} binary bytes")
            value = _from_binary(blob[pos:pos + size], dt, t["name"])
            pos += size
        else:
            value = t.get("data")
            if value is None:
                raise OipError(400, f"input {t['name']!r} has no 'data' (and no binary_data_size)")
        inputs[t["name"]] = (dt, shape, value)
    return header, inputs


def _from_binary(raw: bytes, datatype: str, name: str):
    if datatype == "BYTES":
        items, i = [], 0
        while i < len(raw):
            if i + 4 > len(raw):
                raise OipError(400, f"input {name!r}: a BYTES element's length is cut short")
            (n,) = struct.unpack_from("<I", raw, i)
            if i + 4 + n > len(raw):
                raise OipError(400, f"input {name!r}: a BYTES element of {n} bytes runs past its data")
            items.append(raw[i + 4:i + 4 + n])
            i += 4 + n
        return items
    if datatype not in _NUMPY:
        raise OipError(400, f"input {name!r}: datatype {datatype!r} is not one this model reads")
    try:
        return np.frombuffer(raw, _NUMPY[datatype]).tolist()
    except ValueError:
        raise OipError(400, f"input {name!r}: {len(raw)} bytes are not whole {datatype} values") from None


def _flat(value):
    out = []
    for v in value if isinstance(value, (list, tuple)) else [value]:
        out.extend(_flat(v) if isinstance(v, (list, tuple)) else [v])
    return out


def _one_bytes(inputs, name: str, text: bool) -> Optional[bytes | str]:
    """A BYTES input of one element: bytes from the binary extension, or a JSON string (base64 for a file)."""
    if name not in inputs:
        return None
    dt, _, value = inputs[name]
    if dt != "BYTES":
        raise OipError(422, f"input {name!r} must be BYTES, not {dt}")
    items = _flat(value)
    if len(items) != 1:
        raise OipError(422, f"input {name!r} must hold one element, not {len(items)}")
    v = items[0]
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace") if text else v
    if not isinstance(v, str):
        raise OipError(422, f"input {name!r} must be a string")
    if text:
        return v
    try:
        return base64.b64decode(v, validate=True)
    except (binascii.Error, ValueError):
        raise OipError(422, f"input {name!r}: a file sent in the JSON must be base64 (or use the binary "
                            "extension)") from None


def _four(inputs, name: str) -> Optional[str]:
    if name not in inputs:
        return None
    values = _flat(inputs[name][2])
    if len(values) != 4 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        raise OipError(422, f"input {name!r} must be 4 numbers [x, y, w, h]")
    return json.dumps([float(v) for v in values])


def _form(header: dict, inputs: dict):
    """The request as the reconstruction's form, the outputs asked for, and which of them go binary."""
    known = {r["name"] for r in INPUTS}
    unknown = sorted(set(inputs) - known)
    if unknown:
        raise OipError(400, f"unknown inputs {unknown}: this model takes {sorted(known)}")
    for r in INPUTS:
        if r.get("required") and r["name"] not in inputs:
            raise OipError(400, f"input {r['name']!r} is missing ({r['doc']})")
    params = header.get("parameters") or {}
    if not isinstance(params, dict):
        raise OipError(400, "'parameters' must be an object")
    refine = params.get("refine")
    if refine is not None:
        try:
            refine = RefineMode(str(refine))
        except ValueError:
            raise OipError(422, f"parameter refine must be one of {[m.value for m in RefineMode]}, "
                                f"not {str(refine)[:40]!r}") from None
    text = lambda k: None if params.get(k) is None else (params[k] if isinstance(params[k], str)  # noqa: E731
                                                         else json.dumps(params[k]))
    form = ReconstructForm(
        image=_one_bytes(inputs, "image", False), object=_one_bytes(inputs, "object", True),
        human_mask=_one_bytes(inputs, "human_mask", False), object_mask=_one_bytes(inputs, "object_mask", False),
        instances=text("instances"), bbox=_four(inputs, "bbox"), object_box=_four(inputs, "object_box"),
        keypoints=text("keypoints"), refine=refine, contact=text("contact"),
        camera={k: text(k) for k in ("focal_px", "intrinsics", "focal_35mm")})
    names = [r["name"] for r in OUTPUTS]
    asked = header.get("outputs")
    everything_binary = bool(params.get("binary_data_output", False))
    if asked is None:
        return form, names, {n: everything_binary for n in names}
    if not isinstance(asked, list) or not all(isinstance(o, dict) and isinstance(o.get("name"), str) for o in asked):
        raise OipError(400, "'outputs' must be a list of {name, parameters}")
    bad = sorted({o["name"] for o in asked} - set(names))
    if bad:
        raise OipError(400, f"unknown outputs {bad}: this model gives {names}")
    binary = {o["name"]: bool((o.get("parameters") or {}).get("binary_data", everything_binary)) for o in asked}
    return form, [o["name"] for o in asked], binary


def _answer(name: str, version: str, request_id, out, wanted: list, binary: dict) -> Response:
    a, res = out.answer, out.result
    cam = a["camera"]
    arrays = {
        "object_rotation": np.asarray(a["object"]["rotation"], np.float32),
        "object_translation": np.asarray(a["object"]["translation"], np.float32),
        "human_vertices": np.asarray(res.human_vertices, np.float32),
        "human_joints": np.asarray(a["human"]["joints"], np.float32),
        "object_vertices": np.asarray(res.object_vertices, np.float32),
        "camera": np.asarray([*cam["focal_px"], *cam["principal_px"]], np.float32),
    }
    answer_json = None
    if "answer" in wanted:
        answer_json = json.dumps(S.Answer.model_validate(a).model_dump(mode="json", exclude_unset=True),
                                 separators=(",", ":")).encode()
    outputs, blobs = [], []
    for n in wanted:
        if n in arrays:
            arr = arrays[n]
            entry = {"name": n, "datatype": "FP32", "shape": list(arr.shape)}
            if binary[n]:
                raw = arr.astype("<f4").tobytes()
                entry["parameters"] = {"binary_data_size": len(raw)}
                blobs.append(raw)
            else:
                entry["data"] = arr.reshape(-1).tolist()
        else:
            raw_item = out.glb if n == "glb" else answer_json
            entry = {"name": n, "datatype": "BYTES", "shape": [1]}
            if binary[n]:
                raw = struct.pack("<I", len(raw_item)) + raw_item
                entry["parameters"] = {"binary_data_size": len(raw)}
                blobs.append(raw)
            elif n == "glb":
                entry["data"] = [base64.b64encode(raw_item).decode()]
                entry["parameters"] = {"content_encoding": "base64"}
            else:
                entry["data"] = [raw_item.decode()]
        outputs.append(entry)
    body = {"model_name": name, "model_version": version, "outputs": outputs,
            "parameters": {"warnings": json.dumps(a.get("warnings", []))}}
    if request_id is not None:
        body["id"] = str(request_id)
    head = json.dumps(body, separators=(",", ":")).encode()
    if not blobs:
        return Response(head, media_type="application/json")
    return Response(head + b"".join(blobs), media_type="application/octet-stream",
                    headers={"Inference-Header-Content-Length": str(len(head))})
