"""One request's path, in process: bytes -> masks and crop -> network -> answer -> refinement.

``Reconstructor.prepare(request)`` does everything before the network (decoding, the mask chain, the
crop), ``finish(prepared, outputs)`` everything after it (the answer in the photo's camera, the
refinement); a caller that batches (the batch CLI, the service's micro-batcher) runs the network between
the two, and ``__call__`` runs all three for one request. Torch-free.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from hoitg.core.answer.results import Result, build_result
from hoitg.core.fit.refine import MODES, RefineMode, landmarks_for_fit, refine_result
from hoitg.core.request.request import FieldError, Request


@dataclass
class Prepared:
    request: Request
    object_id: int
    mode: str
    prep: object  # hoitg.core.crop.crop.Prepared
    masks: list
    info: dict
    started: float
    decoded: float = 0.0  # perf_counter() once the photo was decoded


class Reconstructor:
    """A bundle, its runtime and its mask chain, and the default refinement mode."""

    def __init__(self, bundle, runtime, chain, refine: str = "all", max_megapixels: float = 50.0,
                 reduced_decode: bool = True):
        """``runtime``: what ``__call__`` runs the network with (a caller that batches, like the service's
        micro-batcher, runs it itself between ``prepare`` and ``finish``; it may be None there)."""
        if refine not in MODES:
            raise ValueError(f"refine must be one of {'|'.join(MODES)}, not {refine!r}")
        self.bundle, self.runtime, self.chain = bundle, runtime, chain
        self.refine, self.max_megapixels, self.reduced_decode = refine, max_megapixels, reduced_decode
        from concurrent.futures import ThreadPoolExecutor

        # the photo and a mask decode here beside the request's thread; closed by close()
        self.pool = ThreadPoolExecutor(2, thread_name_prefix="hoitg-decode")

    def close(self) -> None:
        """Let the decoding threads go (a server's shutdown); a later prepare() raises RuntimeError."""
        self.pool.shutdown(wait=False, cancel_futures=True)

    @classmethod
    def open(cls, bundle, threads: int = 0, runtime: str = "ort", refine: str = "all", seg: dict | None = None):
        from hoitg.core.masks.segment import build_chain
        from hoitg.core.runtime.runtime import Runtime

        return cls(bundle, Runtime(bundle, threads, runtime=runtime), build_chain(bundle, threads=threads, **(seg or {})),
                   refine)

    def prepare(self, req: Request) -> Prepared:
        """Everything before the network. Raises UnknownObjectError (the object), FieldError (refine,
        contact) and hoitg.core.common.errors.InputError (the files and the other fields)."""
        from hoitg.core.fit.object_search import parse_contact
        from hoitg.core.prepare import prepare_inputs

        t0 = time.perf_counter()
        oid = self.bundle.catalog.index(req.object)
        try:
            mode = RefineMode(req.refine or self.refine)
        except ValueError:
            raise FieldError("refine", f"refine must be one of {'|'.join(MODES)}, got "
                                       f"{str(req.refine).strip().lower()[:40]!r}") from None
        try:
            contact = parse_contact(req.contact)
        except ValueError as e:
            raise FieldError("contact", str(e)[:300]) from None
        req = replace(req, contact=contact)
        prep, masks, info, t_decode = prepare_inputs(
            req.image, req.human_mask, req.object_mask, req.instances, req.bbox, self.bundle.catalog.names[oid],
            self.max_megapixels, oid, self.chain, req.object_box, req.keypoints, mode.needs_landmarks,
            reduced_decode=self.reduced_decode, camera=req.camera, pre=self.bundle.preprocessing, pool=self.pool)
        return Prepared(req, oid, mode.value, prep, masks, info, t0, t_decode)

    def prepare_arrays(self, image: np.ndarray, human_mask, object_mask, object_id: int, mode: str,
                       info: dict | None = None) -> Prepared:
        """``prepare`` for a photo already decoded (RGB) with its bool masks (or None): ``hoitg evaluate
        --data`` feeds a scene's own arrays. ``info`` as ``prepare`` makes it: ``person`` (the person model's
        summary, whose landmarks the fits use), ``keypoints``, ``camera`` (real intrinsics), ``source``."""
        from hoitg.core.crop.crop import prepare

        t0 = time.perf_counter()
        mode = RefineMode(mode).value
        name = self.bundle.catalog.names[int(object_id)]
        prep = prepare(image, human_mask, object_mask, pre=self.bundle.preprocessing)
        return Prepared(Request(image=b"", object=name, refine=mode), int(object_id), mode, prep,
                        [human_mask, object_mask], dict(info or {}), t0, t0)

    def finish(self, p: Prepared, outputs: dict, start=None) -> Result:
        """The answer from the network's outputs, then the fits. ``start(result)``, where given, may change the
        network's answer before the fits (``hoitg evaluate --start random`` puts the object somewhere wrong)."""
        res = build_result(self.bundle, p.prep, outputs, p.object_id, p.info)
        if start is not None:
            start(res)
        t = time.perf_counter()
        refine_result(res, p.prep, p.masks, p.mode, landmarks_for_fit(p.info.get("keypoints"), p.info.get("person")),
                      p.info.get("person"), contact=p.request.contact, object_box=p.info.get("object_box"))
        res.timings_ms["refine"] = round((time.perf_counter() - t) * 1000, 2)
        res.to_photo_pixels(p.prep.scale)
        return res

    def __call__(self, req: Request, return_masks: bool = False, start=None):
        """The request's answer (with the masks it was worked with); ``start``: as ``finish``'s."""
        p = self.prepare(req)
        out = self.runtime.run(p.prep.crop[None], np.array([p.object_id]))
        res = self.finish(p, {k: v[0] for k, v in out.items()}, start=start)
        return (res, photo_masks(p)) if return_masks else res


def photo_masks(p: Prepared) -> list:
    """The masks a request was worked with, at the photo's size (a photo worked reduced by k: each mask pixel
    stands for its k x k block)."""
    ws = p.prep.scale
    if ws is None or ws.k == 1:
        return list(p.masks)
    h, w = ws.photo_hw
    return [None if m is None else np.repeat(np.repeat(m, ws.k, 0), ws.k, 1)[:h, :w] for m in p.masks]
