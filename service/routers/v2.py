"""The Open Inference Protocol's health and metadata (/v2...), as KServe and Triton clients expect
them; inference itself stays /v1/reconstruct (the network's inputs are a preprocessed crop)."""
from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from hoitg import __version__
from hoitg.service import schemas as S
from hoitg.service.http import error, error_responses, not_ready
from hoitg.service.state import StateDep

router = APIRouter(tags=["v2"])


_OIP_TYPES = {"float32": "FP32", "float16": "FP16", "int64": "INT64", "int32": "INT32", "uint8": "UINT8",
              "bool": "BOOL"}


def oip_metadata(bundle) -> dict:
    """The Open Inference Protocol's model metadata from the bundle's manifest (dynamic axes: -1)."""
    spec = bundle.spec

    def tensors(d):
        return [{"name": k, "datatype": _OIP_TYPES.get(v.get("dtype", "float32"), v.get("dtype", "")).upper(),
                 "shape": [x if isinstance(x, int) else -1 for x in v.get("shape", [])]} for k, v in d.items()]

    return {"name": bundle.name, "versions": [str(bundle.manifest.get("version", __version__))],
            "platform": "onnxruntime_onnx", "inputs": tensors(spec.inputs), "outputs": tensors(spec.outputs),
            "parameters": {"config": spec.config, "body": spec.body.model, "precision": spec.precision}}


def oip_model(state) -> dict:
    meta = oip_metadata(state.bundle)
    if state.runtime is not None:
        meta["parameters"]["runtime"] = state.runtime.report.get("chosen")
    return meta


@router.api_route("/v2/health/live", methods=["GET", "HEAD"], summary="OIP liveness", response_model=S.Live, responses=error_responses(500))
async def v2_live():
    return {"live": True}


@router.api_route("/v2/health/ready", methods=["GET", "HEAD"], summary="OIP readiness", response_model=S.ReadyFlag,
            responses=error_responses(500, 503))
async def v2_ready(s: StateDep):
    if not s.ready:
        return JSONResponse({"ready": False, "detail": f"not ready: {s.error or s.phase}"}, 503, {"Retry-After": "1"})
    return {"ready": True}


@router.get("/v2", summary="OIP server metadata", response_model=S.ServerMeta, responses=error_responses(401, 500))
async def v2_server():
    return {"name": "hoitg", "version": __version__, "extensions": []}


@router.get("/v2/models", summary="the models this server serves", response_model=S.ModelList,
            responses=error_responses(401, 500, 503))
async def v2_models(s: StateDep):
    if s.bundle is None:
        return not_ready(s)
    m = oip_metadata(s.bundle)
    return {"models": [{"name": m["name"], "versions": m["versions"], "platform": m["platform"], "ready": s.ready}]}


@router.get("/v2/models/{name}", summary="OIP model metadata: inputs and outputs of the network",
            response_model=S.OipModel, responses=error_responses(401, 404, 422, 500, 503))
async def v2_model(name: str, s: StateDep):
    if s.bundle is None:
        return not_ready(s)
    if name != s.bundle.name:
        return error(404, f"unknown model {name!r}: this server serves {s.bundle.name!r}")
    return oip_model(s)


@router.get("/v2/models/{name}/ready", summary="OIP model readiness", response_model=S.ModelReady,
            responses=error_responses(401, 404, 422, 500, 503))
async def v2_model_ready(name: str, s: StateDep):
    if s.bundle is not None and name != s.bundle.name:
        return error(404, f"unknown model {name!r}: this server serves {s.bundle.name!r}")
    if not s.ready:
        return JSONResponse({"name": name, "ready": False, "detail": f"not ready: {s.error or s.phase}"}, 503,
                            {"Retry-After": "1"})
    return {"name": name, "ready": True}
