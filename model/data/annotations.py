"""CONTHO-style COCO annotation files (BEHAVE, InterCap) -> training samples.

The paper trains on BEHAVE and InterCap through the annotation files that CONTHO's authors
distribute and the reference reads (``data/base_data/annotations/{behave,intercap}_{train,test}.json``):
COCO ``images`` (``file_name`` relative to the data set's image folder, ``height``, ``width``,
``cam_param``: ``focal`` [fx, fy], ``princpt`` [cx, cy], optionally ``R`` [3x3] and ``t`` [3], the
fits' frame -> camera as ``x_c = R x + t``) and ``annotations`` (``image_id``, ``bbox``,
``h2d_keypoints``, ``h3d_keypoints``, ``h_contacts``, ``o_contacts``, ``smpl_param``: ``pose``
[156] SMPL-H axis-angle, ``shape`` [>=10], ``trans`` [3]; ``obj_param``: ``pose`` [3] axis-angle,
``trans`` [3], ``name``: the catalog object, whose template moves as ``v = R_o v_t + t_o``).
Each photo's masks lie beside it:

    BEHAVE:   <x>.color.jpg       -> <x>.person_mask.jpg, <x>.obj_rend_mask.jpg (or <x>.obj_mask.jpg)
    InterCap: .../color/<n>.jpg   -> .../mask/<n>_human.png, .../mask/<n>_object.png (or beside the photo)

Nothing of those data sets is shipped; tests run on made-up files of this layout. The output is
the ``hoitg synth`` sample format (camera frame, metres), read by ``hoitg train``/``evaluate``.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np

from hoitg.model.data.behave import BehaveError, sample_from_fits
from hoitg.model.data.behave import behave_arguments  # noqa: F401 - 'hoitg behave' reads its flags here
from hoitg.model.data.behave import behave_cli as behave_release_cli

log = logging.getLogger("hoitg.annotations")
DATASETS = ("behave", "intercap")


def mask_paths(photo: Path, dataset: str) -> tuple[list[Path], list[Path]]:
    """Candidate (person, object) mask files of a photo, in the order tried."""
    if dataset == "behave":
        stem = photo.name[: -len(".color.jpg")] if photo.name.endswith(".color.jpg") else photo.stem
        return ([photo.with_name(f"{stem}.person_mask.jpg")],
                [photo.with_name(f"{stem}.obj_rend_mask.jpg"), photo.with_name(f"{stem}.obj_mask.jpg")])
    if dataset == "intercap":
        folders = [photo.parent.parent / "mask", photo.parent] if photo.parent.name == "color" else [photo.parent]
        return ([d / f"{photo.stem}_human.png" for d in folders], [d / f"{photo.stem}_object.png" for d in folders])
    raise ValueError(f"unknown data set {dataset!r}: choose one of {DATASETS}")


def _read_mask(cands: list[Path], what: str) -> np.ndarray:
    for p in cands:
        m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if m is not None:
            return m
    raise BehaveError(f"{what} mask missing: looked for {', '.join(str(c) for c in cands)}")


def read_annotations(path: Path) -> list[tuple[dict, dict]]:
    """-> [(image entry, annotation entry)] in annotation order; clear errors for a wrong file."""
    try:
        db = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise BehaveError(f"annotation file {path} not found") from None
    except json.JSONDecodeError as e:
        raise BehaveError(f"annotation file {path} is not valid JSON ({e})") from None
    if not isinstance(db, dict) or "images" not in db or "annotations" not in db:
        raise BehaveError(f"{path} is not a COCO-style annotation file (it needs 'images' and 'annotations')")
    images = {im["id"]: im for im in db["images"]}
    pairs = []
    for ann in db["annotations"]:
        im = images.get(ann.get("image_id"))
        if im is None:
            raise BehaveError(f"{path}: annotation {ann.get('id')} names image_id {ann.get('image_id')!r}, "
                              "which is not among the images")
        pairs.append((im, ann))
    return pairs


def convert_pair(root: Path, im: dict, ann: dict, dataset: str, body, catalog, image_long_side: int | None = 640):
    """One annotation -> a sample dict for ``synth.write_sample``."""
    from hoitg.core.common.geometry import axis_angle_to_matrix

    photo = Path(root) / im["file_name"]
    where = f"{photo} (annotation {ann.get('id')})"
    img = cv2.imread(str(photo))
    if img is None:
        raise BehaveError(f"{photo} is missing or unreadable")
    hc, oc = mask_paths(photo, dataset)
    hm, om = _read_mask(hc, "person"), _read_mask(oc, "object")
    try:
        cam, sp, op = im["cam_param"], ann["smpl_param"], ann["obj_param"]
        (fx, fy), (cx, cy) = cam["focal"], cam["princpt"]
        pose, shape, trans = sp["pose"], sp["shape"], sp["trans"]
        name, o_pose, o_trans = op["name"], op["pose"], op["trans"]
    except (KeyError, TypeError, ValueError) as e:
        raise BehaveError(f"{where}: a field is missing or malformed ({e!r}); expected cam_param.focal/princpt, "
                          "smpl_param.pose/shape/trans, obj_param.pose/trans/name") from None
    try:
        oid = catalog.index(name)
    except Exception:
        raise BehaveError(f"{where}: object {name!r} is not in the catalog; pass the data set's templates "
                          "with --catalog (its _info.json folder)") from None
    kk = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    r_c = np.asarray(cam.get("R", np.eye(3)), np.float64).reshape(3, 3)
    t_c = np.asarray(cam.get("t", np.zeros(3)), np.float64).reshape(3)
    r_w = axis_angle_to_matrix(np.asarray(o_pose, np.float64).reshape(3))
    return sample_from_fits(img, hm, om, kk, body, catalog, oid, pose, shape, trans, r_c, t_c, r_w,
                            np.asarray(o_trans, np.float64).reshape(3), image_long_side, where=where,
                            source=str(im["file_name"]), interaction=str(ann.get("action", "")),
                            gender=str(sp.get("gender", "")))


def convert_annotations(root: Path, annotations: Path, out: Path, smplh_dir: Path, dataset: str,
                        limit: int | None = None, catalog_dir: Path | None = None,
                        image_long_side: int | None = 640) -> dict:
    from tqdm import tqdm

    from hoitg.core.bundle.catalog import load_catalog
    from hoitg.model.body import load_body_model
    from hoitg.model.data.synth import write_sample

    if dataset not in DATASETS:
        raise ValueError(f"unknown data set {dataset!r}: choose one of {DATASETS}")
    pairs = read_annotations(Path(annotations))[:limit]
    if not pairs:
        raise BehaveError(f"{annotations} holds no annotations")
    body = load_body_model("smplh", smplh_dir, real=True)
    catalog = load_catalog(catalog_dir)
    out = Path(out)
    (out / "samples").mkdir(parents=True, exist_ok=True)
    meta = {"format": "hoitg-synth-1", "source": f"{dataset} (CONTHO-style annotations)", "root": str(root),
            "annotations": str(annotations), "n": len(pairs), "body": "smplh", "catalog": catalog.names,
            "contact_m": 0.05, "frames": [im["file_name"] for im, _ in pairs]}
    done = failed = 0
    for i, (im, ann) in enumerate(tqdm(pairs, desc=dataset, unit="image")):
        if (out / "samples" / f"{i:06d}.npz").is_file():
            continue
        try:
            write_sample(out, i, convert_pair(Path(root), im, ann, dataset, body, catalog, image_long_side))
            done += 1
        except BehaveError as e:
            failed += 1
            log.warning("skipped %s: %s", im.get("file_name"), e)
    meta["last_run"] = {"made": done, "failed": failed}
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    return meta


def annotations_cli(args, dataset: str) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    meta = convert_annotations(Path(args.root), Path(args.annotations), Path(args.out), Path(args.smplh_dir),
                               dataset, args.limit, Path(args.catalog) if args.catalog else None,
                               args.image_long_side or None)
    print(json.dumps(meta["last_run"]))
    return 0 if meta["last_run"]["made"] or not meta["last_run"]["failed"] else 1


def intercap_arguments(p) -> None:
    """``hoitg intercap``'s flags (hoitg/cli.py lists the command)."""
    p.add_argument("--root", required=True, help="the folder the annotation file's file_name entries are relative to")
    p.add_argument("--annotations", required=True, help="intercap_train.json or intercap_test.json")
    p.add_argument("--smplh-dir", required=True, help="folder holding SMPLH_NEUTRAL.pkl/.npz (licensed; not shipped)")
    p.add_argument("--out", required=True, help="output folder of samples (the synthetic scenes' format, docs/DATA.md)")
    p.add_argument("--catalog", help="InterCap's object templates (_info.json folder); required for its objects")
    p.add_argument("--limit", type=int, help="at most N samples")
    p.add_argument("--image-long-side", type=int, default=640, help="downscale photos to this (0: keep)")


def intercap_cli(args) -> int:
    return annotations_cli(args, "intercap")


def behave_cli(args) -> int:
    """``hoitg behave``: a CONTHO-style annotation file (``--annotations``) read here, else BEHAVE's release
    layout (hoitg.model.data.behave)."""
    if args.annotations:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
        return annotations_cli(args, "behave")
    return behave_release_cli(args)
