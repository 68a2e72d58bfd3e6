"""The catalog and the meshes every answer shares: /v1/objects, /v1/objects/{name}/mesh,
/v1/body/faces."""
from __future__ import annotations

import numpy as np
from fastapi import APIRouter
from pydantic import BaseModel

from hoitg.core.bundle.catalog import UnknownObjectError
from hoitg.service import schemas as S
from hoitg.service.http import error, error_responses, not_ready
from hoitg.service.state import StateDep

router = APIRouter(tags=["objects"])


class ObjectInfo(BaseModel):
    name: str
    id: int
    keypoints: list[list[float]]
    extents_m: list[float]
    vertex_count: int


@router.get("/v1/objects", response_model=list[ObjectInfo], summary="the object catalog",
            responses=error_responses(401, 500, 503))
async def objects(s: StateDep):
    if s.bundle is None:
        return not_ready(s)
    return [ObjectInfo(name=o.name, id=i, keypoints=np.round(o.keypoints, 6).tolist(),
                       extents_m=[round(e, 4) for e in o.extents], vertex_count=len(o.vertices))
            for i, o in enumerate(s.bundle.catalog.objects)]


@router.get("/v1/objects/{name}/mesh", summary="one object's template mesh (metres, its own frame)",
            response_model=S.Mesh, responses=error_responses(401, 404, 422, 500, 503))
async def object_mesh(name: str, s: StateDep):
    if s.bundle is None:
        return not_ready(s)
    try:
        o = s.bundle.catalog[name]
    except UnknownObjectError as e:
        return error(404, str(e))
    return {"name": o.name, "vertices": np.round(o.vertices, 6).tolist(), "faces": np.asarray(o.faces).tolist()}


@router.get("/v1/body/faces", summary="the human mesh's triangles (the same for every answer)",
            response_model=S.BodyFaces, responses=error_responses(401, 500, 503))
async def body_faces(s: StateDep):
    if s.bundle is None:
        return not_ready(s)
    return {"body": s.bundle.spec.body.model, "vertex_count": s.bundle.spec.body.vertex_count,
            "faces": np.asarray(s.bundle.faces).tolist()}
