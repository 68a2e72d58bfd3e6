"""``hoitg evaluate --photos DIR``: the service's answer on real photos, scored as a user would score it.

A folder of cases, one sub-folder each (the layout of ``../shared/realphotos``): ``photo.jpg``,
``human_mask.png``, ``object_mask.png`` (0/255, the photo's size) and ``case.json`` with ``object``
(catalog name), ``object_box`` ([x, y, w, h], for the box-only request) and ``contact`` (the body parts
that touch the object: ``pelvis``, ``back``, ``any_hand``, ``both_hands``, ``left_hand``,
``right_hand``, ``feet``).

Every number comes from the answer alone (R, T, the meshes, the joints and the camera), as a user would
compute it (``hoitg.core.fit.scoring``): the meshes projected with the answer's camera at the photo's full
resolution, each mesh's IoU with its mask leaving out the other mask's pixels; each touching part's
distance to the object's surface from the answer's joints; the penetration (the deepest object surface
point inside the body). A second request per case sends the ``object_box`` instead of the object's
mask: the IoU of the mask the service cut from it; two more send the photo alone and the photo with the
box only, so that every mask the service can make is compared with the case's own: ``mask_confidence_gap``
is the mean |masks.confidence - IoU| over all of them. ``torso_lean_deg``: the answer's torso against the
person model's world landmarks, seen from the side; ``object_tilt_deg``: the object's up axis against the nearer
vertical (the camera's, the person's); ``landmark_error_px``: the answer's joints projected with its
camera against the person model's landmarks of visibility >= 0.9. With ``--pictures DIR`` each case gets a picture:
the meshes' outlines over the photo and a side view of both meshes (depth visible). With ``--start random`` the
masks-given request of each case starts its fits from a wrong object pose (as ``--data`` scenes do): how far the
answer depends on where the network put the object.

Nothing here needs torch: the bundle runs on onnxruntime through the service's own path
(``hoitg.core.reconstructor``).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from hoitg.core.fit.scoring import iou_without, score_answer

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


LANDMARK_MIN_VISIBILITY = 0.9  # issue #30's landmark error: the person model's surest landmarks only


def landmark_agreement_px(joints, person: dict | None, focal, principal,
                          min_visibility: float = LANDMARK_MIN_VISIBILITY) -> float | None:
    """The answer's joints, projected with its camera, against the person model's landmarks of visibility
    >= ``min_visibility`` (the answer's ``person``): the mean distance, px. None without landmarks."""
    from hoitg.core.fit.pose import landmark_error_px
    from hoitg.core.fit.refine import landmarks_for_fit

    lms = [lm for lm in landmarks_for_fit(None, person) if lm[3] >= min_visibility] if person else []
    return landmark_error_px(joints, lms, focal, principal) if lms else None


def torso_lean_deg(joints, person: dict | None) -> float | None:
    """The angle (degrees) between the answer's torso (pelvis to neck) and the torso of the person model's
    metric world landmarks (mid-hips to mid-shoulders), both seen from the side (their y-z components in the
    camera's axes, which the world landmarks share): how far the body leans in depth where the photo's
    person model says otherwise. None without world landmarks."""
    if not person or "world_landmarks_m" not in person:
        return None
    from hoitg.core.common.joints import BLAZEPOSE_NAMES, JOINT_NAMES

    w = np.asarray(person["world_landmarks_m"], np.float64)
    i = {n: BLAZEPOSE_NAMES.index(n) for n in ("left_hip", "right_hip", "left_shoulder", "right_shoulder")}
    ref = (w[i["left_shoulder"]] + w[i["right_shoulder"]]) / 2 - (w[i["left_hip"]] + w[i["right_hip"]]) / 2
    j = np.asarray(joints, np.float64)
    got = j[JOINT_NAMES.index("neck")] - j[JOINT_NAMES.index("pelvis")]
    a, b = ref[1:], got[1:]
    if np.linalg.norm(a) < 1e-6 or np.linalg.norm(b) < 1e-6:
        return None
    return round(float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))), 2)


def object_tilt_deg(object_name: str, rotation, joints, template=None) -> float | None:
    """The angle (degrees) of the answer's object's up axis (its template's -y) from the nearer of the camera's
    and the answer's person's vertical: the photos' objects stand or are held upright, so tens of degrees mean an
    object on its side or upside down. With the ``template`` (vertices, faces), the least over its look-alike
    poses (a box upside down stands). None for a sphere."""
    from hoitg.core.bundle.symmetry import template_symmetry, tilt_turns
    from hoitg.core.fit.object_search import SPHERES, tilt_deg, vertical_dirs

    sym = template_symmetry(*template) if template is not None else None
    if object_name in SPHERES or (sym is not None and sym.sphere):
        return None
    return round(float(tilt_deg(rotation, vertical_dirs(joints), tilt_turns(sym) if sym is not None else None)[0]), 1)


def _pose_scores(res) -> dict:
    """The answer's torso lean, landmark agreement and object tilt, where they can be had."""
    out = {"torso_lean_deg": torso_lean_deg(res.joints, res.person),
           "object_tilt_deg": object_tilt_deg(res.object_name, res.rotation, res.joints,
                                              (res.object_template_vertices, res.object_faces))}
    lm_err = landmark_agreement_px(res.joints, res.person, res.camera.focal_px, res.camera.principal_px)
    out["landmark_error_px"] = None if lm_err is None else round(lm_err, 2)
    return {k: v for k, v in out.items() if v is not None}


def _confidence_gaps(masks: dict, used, truth) -> list:
    """[(source, confidence, IoU with the case's mask)] for each mask the service made (not given)."""
    out = []
    for k, who in enumerate(("human", "object")):
        src, conf = masks.get(who), masks["confidence"].get(who)
        if src in (None, "given", "none") or conf is None or used[k] is None:
            continue
        out.append((src, round(float(conf), 4), round(iou_without(used[k], truth[k], None), 4)))
    return out


def evaluate_photos(photos: Path, export: Path, refine: str = "all", threads: int = 0, runtime: str = "ort",
                    pictures: Path | None = None, box_only: bool = True, progress: bool = True,
                    start: str = "network") -> dict:
    """-> {"cases": [per case], "mean": {...}, "median": {...}} (see the module's docstring). ``start="random"``:
    each case's masks-given request starts its fits from a wrong object pose (``hoitg evaluate --start random``: a
    random rotation and the translation moved 30 cm, seeded by the case's place in the folder), the others as sent."""
    import cv2
    from tqdm import tqdm

    from hoitg.core.bundle.bundle import Bundle
    from hoitg.core.reconstructor import Reconstructor
    from hoitg.core.request.request import Request
    from hoitg.model.training.starts import STARTS, wrong_start

    if start not in STARTS:
        raise ValueError(f"start must be one of {'|'.join(STARTS)}, not {start!r}")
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
        seed = len(rows)  # the case's place in the folder
        res = rec(req, start=None if start == "network" else (lambda r: wrong_start(r, seed)))
        dt = time.perf_counter() - t
        img = cv2.cvtColor(cv2.imdecode(np.frombuffer(photo, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        row = {"case": case.name, "object": spec["object"], "contact_parts": spec.get("contact", []),
               "seconds": round(dt, 3), "refine_ms": res.timings_ms.get("refine")}
        row.update(score_answer(res, hm, om, spec.get("contact", [])))
        row.update(_pose_scores(res))
        gaps = _made_masks(rec, row, spec, photo, req.human_mask, hm, om) if box_only and spec.get("object_box") else []
        row["mask_confidence"] = gaps  # [(made by, confidence, IoU)] for every mask the service made
        if gaps:
            row["mask_confidence_gap"] = float(np.mean([abs(c - i) for _, c, i in gaps]))
        rows.append(row)
        if pictures is not None:
            from hoitg.core.fit.scoring import case_picture

            Path(pictures).mkdir(parents=True, exist_ok=True)
            pic = case_picture(img, res, hm, om)
            cv2.imwrite(str(Path(pictures) / f"{case.name}.png"), cv2.cvtColor(pic, cv2.COLOR_RGB2BGR))
    # every number any case has (a case without landmarks has no landmark_error_px, one without world
    # landmarks no torso_lean_deg)
    keys = list(dict.fromkeys(k for r in rows for k, v in r.items()
                              if isinstance(v, (int, float)) and not isinstance(v, bool)))

    def stat(fn):
        out = {}
        for k in keys:
            vals = [r[k] for r in rows if isinstance(r.get(k), (int, float)) and r.get(k) is not None]
            out[k] = round(float(fn(vals)), 4) if vals else None
        return out

    made = [g for r in rows for g in r.get("mask_confidence", [])]
    by_source = {}
    for src, c, i in made:
        by_source.setdefault(src, []).append(abs(c - i))
    return {"photos": str(photos), "export": str(export), "refine": refine, "start": start, "cases": rows,
            "mean": stat(np.mean), "median": stat(np.median),
            "min_object_mesh_iou": min(r["object_mesh_iou"] for r in rows),
            # over every mask the service made: |its confidence - its IoU| (masks.confidence calibration)
            "mask_confidence_gap": round(float(np.mean([abs(c - i) for _, c, i in made])), 4) if made else None,
            "mask_confidence_gap_by_source": {k: round(float(np.mean(v)), 4) for k, v in by_source.items()},
            "masks_made": len(made)}


def _made_masks(rec, row: dict, spec: dict, photo: bytes, hm_bytes: bytes, hm, om) -> list:
    """The box-only request (the person's mask and ``object_box``: the IoU of the mask cut from the box, and of the
    mesh fitted to it, into ``row``), then the photo alone and the photo with the box only: every mask the service
    makes -> their [(made by, confidence, IoU with the case's mask)]."""
    from hoitg.core.request.request import Request

    req_box = Request(image=photo, object=spec["object"], human_mask=hm_bytes, object_box=spec["object_box"])
    res_box, used = rec(req_box, return_masks=True)
    got = used[1] if used[1] is not None else np.zeros_like(om)
    row["box_object_mask_iou"] = iou_without(got, om, None)
    row["box_object_mesh_iou"] = score_answer(res_box, hm, om, [])["object_mesh_iou"]
    gaps = _confidence_gaps(res_box.masks, used, (hm, om))
    for alone in (Request(image=photo, object=spec["object"]),
                  Request(image=photo, object=spec["object"], object_box=spec["object_box"])):
        try:
            res_alone, used = rec(alone, return_masks=True)
        except Exception as e:  # noqa: BLE001 - e.g. no person found: recorded, not fatal
            row.setdefault("photo_only_errors", []).append(str(e)[:200])
            continue
        gaps += _confidence_gaps(res_alone.masks, used, (hm, om))
    return gaps


def print_table(res: dict) -> None:
    cols = [("case", "case", "{}"), ("object", "object", "{}"), ("object_mesh_iou", "obj IoU", "{:.3f}"),
            ("human_mesh_iou", "hum IoU", "{:.3f}"), ("contact_cm", "contact cm", "{:.1f}"),
            ("penetration_cm", "penetr cm", "{:.1f}"), ("box_object_mask_iou", "box mask IoU", "{:.3f}"),
            ("torso_lean_deg", "lean deg", "{:.0f}"), ("object_tilt_deg", "obj tilt deg", "{:.0f}"),
            ("landmark_error_px", "landmarks px", "{:.1f}"),
            ("seconds", "s", "{:.2f}")]
    fmt = lambda v, f: "-" if v is None else f.format(v)  # noqa: E731
    print(" | ".join(h for _, h, _ in cols))
    for r in res["cases"]:
        print(" | ".join(fmt(r.get(k), f) for k, _, f in cols))
    for what in ("mean", "median"):
        print(" | ".join([what, ""] + [fmt(res[what].get(k), f) for k, _, f in cols[2:]]))
    if res.get("start") == "random":
        print("the masks-given requests started from a wrong object pose (a random rotation, moved 30 cm)")
    if res.get("mask_confidence_gap") is not None:
        print(f"masks the service made: {res['masks_made']}; mean |confidence - IoU| {res['mask_confidence_gap']:.3f} "
              f"({', '.join(f'{k} {v:.3f}' for k, v in res['mask_confidence_gap_by_source'].items())})")
