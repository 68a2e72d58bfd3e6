"""``hoitg evaluate --photos DIR``: the service's answer on real photos, scored as a user would score it.

A folder of cases, one sub-folder each (the layout of ``../shared/realphotos``): ``photo.jpg``,
``human_mask.png``, ``object_mask.png`` (0/255, the photo's size) and ``case.json`` with ``object``
(catalog name), ``object_box`` ([x, y, w, h], for the box-only request) and ``contact`` (the body parts
that touch the object: ``pelvis``, ``back``, ``any_hand``, ``both_hands``, ``left_hand``,
``right_hand``, ``feet``).

Every number comes from the answer alone (R, T, the meshes, the joints and the camera), as a user would
compute it (``hoitg.core.scoring``): the meshes projected with the answer's camera at the photo's full
resolution, each mesh's IoU with its mask leaving out the other mask's pixels; each touching part's
distance to the object's surface from the answer's joints; the penetration (the deepest object surface
point inside the body). A second request per case sends the ``object_box`` instead of the object's
mask: the IoU of the mask the service cut from it. With ``--pictures DIR`` each case gets a picture:
the meshes' outlines over the photo and a side view of both meshes (depth visible).

Nothing here needs torch: the bundle runs on onnxruntime through the service's own path
(``hoitg.core.reconstructor``).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

CASE_FILES = ("photo.jpg", "human_mask.png", "object_mask.png", "case.json")


def find_cases(root: Path) -> list[Path]:
    """The case folders under ``root`` (each with the four files), sorted by name."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root} is not a folder of cases (each: {', '.join(CASE_FILES)})")
    cases = sorted(d for d in root.iterdir() if d.is_dir() and all((d / f).is_file() for f in CASE_FILES))
    if not cases:
        raise FileNotFoundError(f"{root} holds no case folder with {', '.join(CASE_FILES)}")
    return cases


def _mask(path: Path) -> np.ndarray:
    import cv2

    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise ValueError(f"{path} is not a readable image")
    return m > 127


def evaluate_photos(photos: Path, export: Path, refine: str = "all", threads: int = 0, runtime: str = "ort",
                    pictures: Path | None = None, box_only: bool = True, progress: bool = True) -> dict:
    """-> {"cases": [per case], "mean": {...}, "median": {...}} (see the module's docstring)."""
    import cv2
    from tqdm import tqdm

    from hoitg.core.bundle import Bundle
    from hoitg.core.reconstructor import Reconstructor, Request
    from hoitg.core.scoring import score_answer

    bundle = Bundle.load(export)
    rec = Reconstructor.open(bundle, threads=threads, runtime=runtime, refine=refine)
    rows = []
    for case in tqdm(find_cases(photos), desc="photos", unit="case", disable=not progress):
        spec = json.loads((case / "case.json").read_text())
        photo = (case / "photo.jpg").read_bytes()
        hm, om = _mask(case / "human_mask.png"), _mask(case / "object_mask.png")
        req = Request(image=photo, object=spec["object"], human_mask=(case / "human_mask.png").read_bytes(),
                      object_mask=(case / "object_mask.png").read_bytes())
        t = time.perf_counter()
        res = rec(req)
        dt = time.perf_counter() - t
        img = cv2.cvtColor(cv2.imdecode(np.frombuffer(photo, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        row = {"case": case.name, "object": spec["object"], "contact_parts": spec.get("contact", []),
               "seconds": round(dt, 3), "refine_ms": res.answer.get("timings_ms", {}).get("refine")}
        row.update(score_answer(res, hm, om, spec.get("contact", [])))
        if box_only and spec.get("object_box"):
            req_box = Request(image=photo, object=spec["object"], human_mask=req.human_mask,
                              object_box=spec["object_box"])
            res_box, used = rec(req_box, return_masks=True)
            got = used[1] if used[1] is not None else np.zeros_like(om)
            row["box_object_mask_iou"] = float((got & om).sum() / max(1, (got | om).sum()))
            row["box_object_mesh_iou"] = score_answer(res_box, hm, om, [])["object_mesh_iou"]
        rows.append(row)
        if pictures is not None:
            from hoitg.core.scoring import case_picture

            Path(pictures).mkdir(parents=True, exist_ok=True)
            pic = case_picture(img, res, hm, om)
            cv2.imwrite(str(Path(pictures) / f"{case.name}.png"), cv2.cvtColor(pic, cv2.COLOR_RGB2BGR))
    keys = [k for k in rows[0] if isinstance(rows[0][k], (int, float)) and not isinstance(rows[0][k], bool)]

    def stat(fn):
        out = {}
        for k in keys:
            vals = [r[k] for r in rows if isinstance(r.get(k), (int, float)) and r.get(k) is not None]
            out[k] = round(float(fn(vals)), 4) if vals else None
        return out

    return {"photos": str(photos), "export": str(export), "refine": refine, "cases": rows,
            "mean": stat(np.mean), "median": stat(np.median),
            "min_object_mesh_iou": min(r["object_mesh_iou"] for r in rows)}


def print_table(res: dict) -> None:
    cols = [("case", "case", "{}"), ("object", "object", "{}"), ("object_mesh_iou", "obj IoU", "{:.3f}"),
            ("human_mesh_iou", "hum IoU", "{:.3f}"), ("contact_cm", "contact cm", "{:.1f}"),
            ("penetration_cm", "penetr cm", "{:.1f}"), ("box_object_mask_iou", "box mask IoU", "{:.3f}"),
            ("seconds", "s", "{:.2f}")]
    fmt = lambda v, f: "-" if v is None else f.format(v)  # noqa: E731
    print(" | ".join(h for _, h, _ in cols))
    for r in res["cases"]:
        print(" | ".join(fmt(r.get(k), f) for k, _, f in cols))
    for what in ("mean", "median"):
        print(" | ".join([what, ""] + [fmt(res[what].get(k), f) for k, _, f in cols[2:]]))
