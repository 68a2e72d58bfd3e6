"""``hoitg behave``: a user's BEHAVE copy -> training samples in the ``hoitg synth`` format.

BEHAVE cannot be shipped or downloaded here; a user who has it converts the frames once and
then trains, evaluates and scores exactly as on the synthetic scenes (``SynthDataset`` reads
the result; ``meta.json`` says ``"body": "smplh"``). The layout read is BEHAVE's release, as
the reference code uses it::

    ROOT/split.json                                  {"train": [sequence names], "test": [...]}
    ROOT/calibs/<Date>/config/<k>/config.json        {"rotation": [9], "translation": [3]}: camera k -> world
    ROOT/calibs/intrinsics/<k>/calibration.json      {"color": {"fx", "fy", "cx", "cy", ...}}
    ROOT/sequences/<Date>_<Sub>_<object>_<action>/info.json          {"cat", "gender", "config", "kinects"}
    ROOT/sequences/<seq>/<frame>/k<k>.color.jpg                      the photo of camera k
    ROOT/sequences/<seq>/<frame>/k<k>.person_mask.jpg                its person mask
    ROOT/sequences/<seq>/<frame>/k<k>.obj_rend_mask.jpg              its object mask (k<k>.obj_mask.jpg accepted)
    ROOT/sequences/<seq>/<frame>/person/fit02/person_fit.pkl         SMPL-H fit: pose [156], betas [10], trans [3]
    ROOT/sequences/<seq>/<frame>/<object>/fit01/<object>_fit.pkl     object fit: angle [3] (axis-angle), trans [3]

Frames: world = camera 1's frame in BEHAVE; the fits live in world coordinates; a camera-k
sample is ``x_k = R_k^T (x_world - t_k)``. The object fit moves the template centred on its
vertex mean (``v_world = R(angle) (v - mean(v)) + trans``); the converted pose is stored for
the catalog's template as it is (``v_cam = R v + T``), so the object templates the catalog
points at must be the ones the fits were made for (BEHAVE's, via an ``_info.json`` folder).
The body is SMPL-H read from the user's folder (``hoitg.model.body``, neutral, full hand
pose as stored); vertices, the 73 joints, 2D joints, hand boxes and contacts (human vertices
within 5 cm of the object's surface) are computed from the fits, as for the synthetic scenes.
"""
from __future__ import annotations

import json
import logging
import pickle
from pathlib import Path

import cv2
import numpy as np

log = logging.getLogger("hoitg.behave")


class BehaveError(ValueError):
    """A BEHAVE folder does not have the expected layout; the message names the file."""


def _json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise BehaveError(f"{path} is missing: is this a BEHAVE folder (sequences/, calibs/)?") from None
    except json.JSONDecodeError as e:
        raise BehaveError(f"{path} is not valid JSON ({e})") from None


def _pickle(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            return pickle.load(f, encoding="latin1")
    except FileNotFoundError:
        raise BehaveError(f"{path} is missing") from None
    except Exception as e:  # a truncated or foreign pickle
        raise BehaveError(f"{path} could not be read as a pickle ({e})") from None


def camera(root: Path, config: str, k: int):
    """-> (R [3,3], t [3]) of camera k (camera -> world) and its colour intrinsics K [3,3]."""
    ext = _json(root / "calibs" / config / "config" / str(k) / "config.json")
    intr = _json(root / "calibs" / "intrinsics" / str(k) / "calibration.json")["color"]
    r = np.asarray(ext["rotation"], np.float64).reshape(3, 3)
    t = np.asarray(ext["translation"], np.float64).reshape(3)
    kk = np.array([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1]], np.float64)
    return r, t, kk


def _one(frame: Path, name: str, pattern: str) -> Path:
    hits = sorted(frame.glob(pattern))
    if not hits:
        raise BehaveError(f"{frame}: no {pattern} ({name})")
    return hits[-1]  # the latest fit (fit02 over fit01)


def list_frames(root: Path, split: str | None = None, kinects=(1,), every: int = 1, sequences=None):
    """-> [(sequence folder, frame folder, kinect)] in a stable order."""
    root = Path(root)
    seq_dir = root / "sequences"
    if not seq_dir.is_dir():
        raise BehaveError(f"{seq_dir} not found: point --root at the BEHAVE folder (sequences/, calibs/)")
    names = sorted(p.name for p in seq_dir.iterdir() if p.is_dir())
    if split:
        allowed = _json(root / "split.json").get(split)
        if allowed is None:
            raise BehaveError(f"{root / 'split.json'} has no {split!r} list")
        names = [n for n in names if n in set(allowed)]
    if sequences:
        names = [n for n in names if n in set(sequences)]
    out = []
    for n in names:
        frames = sorted(p for p in (seq_dir / n).iterdir() if p.is_dir() and p.name.startswith("t"))
        for f in frames[::every]:
            out.extend((seq_dir / n, f, k) for k in kinects)
    return out


def convert_frame(root: Path, seq: Path, frame: Path, k: int, body, catalog, image_long_side: int | None = 640):
    """One BEHAVE frame seen by camera k -> a sample dict for ``synth.write_sample``."""
    from hoitg.core.common.geometry import axis_angle_to_matrix

    info = _json(seq / "info.json")
    cat = info.get("cat") or seq.name.split("_")[2]
    try:
        oid = catalog.index(cat)
    except Exception as e:
        raise BehaveError(f"{seq / 'info.json'}: object {cat!r} is not in the catalog ({e})") from None
    r_ext, t_ext, kk = camera(root, info["config"], k)
    img = cv2.imread(str(frame / f"k{k}.color.jpg"))
    if img is None:
        raise BehaveError(f"{frame / f'k{k}.color.jpg'} is missing or unreadable")
    hm = cv2.imread(str(frame / f"k{k}.person_mask.jpg"), cv2.IMREAD_GRAYSCALE)
    om = cv2.imread(str(frame / f"k{k}.obj_rend_mask.jpg"), cv2.IMREAD_GRAYSCALE)
    if om is None:
        om = cv2.imread(str(frame / f"k{k}.obj_mask.jpg"), cv2.IMREAD_GRAYSCALE)
    if hm is None or om is None:
        raise BehaveError(f"{frame}: k{k}.person_mask.jpg or k{k}.obj_rend_mask.jpg is missing")
    person = _pickle(_one(frame, "SMPL-H fit", "person/fit*/person_fit.pkl"))
    objfit = _pickle(_one(frame, "object fit", f"{cat}/fit*/{cat}_fit.pkl"))
    r_w = axis_angle_to_matrix(np.asarray(objfit["angle"], np.float64).reshape(3))
    # BEHAVE's object fits move the template centred on its vertex mean
    t_w = np.asarray(objfit["trans"], np.float64).reshape(3) - r_w @ catalog.objects[oid].vertices.mean(0)
    r_c = r_ext.T  # camera k -> world given; world -> camera k is its inverse
    return sample_from_fits(img, hm, om, kk, body, catalog, oid, person["pose"], person["betas"], person["trans"],
                            r_c, -r_c @ t_ext, r_w, t_w, image_long_side, where=str(frame),
                            source=f"{seq.name}/{frame.name}/k{k}", interaction=str(seq.name.split("_", 3)[-1]),
                            gender=str(info.get("gender", "")))


def sample_from_fits(img, hm, om, kk, body, catalog, oid, pose, betas, trans, r_c, t_c, r_w, t_w,
                     image_long_side: int | None, where: str, source: str, interaction: str = "",
                     gender: str = "") -> dict:
    """World-frame fits and a camera -> a sample dict for ``synth.write_sample``.

    img BGR [H,W,3], hm/om uint8 masks of its size, kk [3,3] intrinsics; SMPL-H pose [52*3] axis-angle,
    betas [>=10], trans [3]; the camera maps world to camera as ``x_c = r_c x_w + t_c``; the object is
    the catalog's template moved by ``v_w = r_w v + t_w``. The body's root is turned into the camera
    (SMPL rotates about the pelvis, so the posed pelvis is the rest pelvis + trans, moved to the camera)."""
    import torch

    from hoitg.core.common.geometry import axis_angle_to_matrix, matrix_to_axis_angle
    from hoitg.model.data.synth import contacts_and_hands

    h, w = img.shape[:2]
    if hm.shape != (h, w) or om.shape != (h, w):
        raise BehaveError(f"{where}: the masks ({hm.shape[1]}x{hm.shape[0]}, {om.shape[1]}x{om.shape[0]}) do not "
                          f"have the photo's size {w}x{h}")
    if image_long_side and max(h, w) > image_long_side:
        scale = image_long_side / max(h, w)
        size = (round(w * scale), round(h * scale))
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        hm, om = (cv2.resize(m, size, interpolation=cv2.INTER_AREA) for m in (hm, om))
        kk = np.asarray(kk, np.float64).copy()
        kk[:2] *= scale
    pose = np.asarray(pose, np.float64).reshape(-1)
    if pose.size != 156:
        raise BehaveError(f"{where}: SMPL-H pose has {pose.size} values, expected 156 (52 joints x 3)")
    pose = pose.reshape(52, 3)
    betas = np.asarray(betas, np.float64).reshape(-1)[:10]
    trans = np.asarray(trans, np.float64).reshape(3)
    r_c, t_c = np.asarray(r_c, np.float64).reshape(3, 3), np.asarray(t_c, np.float64).reshape(3)
    pose_cam = pose.copy()
    pose_cam[0] = matrix_to_axis_angle(r_c @ axis_angle_to_matrix(pose[0]))
    with torch.no_grad():
        out = body(torch.tensor(betas[None], dtype=torch.float32), torch.tensor(pose_cam[None], dtype=torch.float32))
        rest = body(torch.tensor(betas[None], dtype=torch.float32), torch.zeros(1, 52, 3), pelvis_relative=False)
    pelvis_cam = r_c @ (rest["joints"][0, 0].double().numpy() + trans) + t_c
    hv = out["vertices"][0].double().numpy() + pelvis_cam
    jv = out["joints"][0].double().numpy() + pelvis_cam
    tmpl = catalog.objects[oid]
    r_obj = r_c @ np.asarray(r_w, np.float64)
    t_obj = r_c @ np.asarray(t_w, np.float64) + t_c
    ov = tmpl.vertices @ r_obj.T + t_obj
    contacts, j2d, hand_boxes = contacts_and_hands(hv, jv, ov, tmpl.faces, kk, seed=0)
    human_mask, object_mask = hm >= 128, om >= 128
    return dict(image=cv2.cvtColor(img, cv2.COLOR_BGR2RGB), human_mask=human_mask, object_mask=object_mask, gt=dict(
        object_id=np.int64(oid), interaction=interaction, betas=betas.astype(np.float32),
        pose=pose_cam.astype(np.float32), joints_cam=jv.astype(np.float32), pelvis_cam=jv[0].astype(np.float32),
        joints_2d=j2d.astype(np.float32), object_rotation=r_obj.astype(np.float32),
        object_translation=t_obj.astype(np.float32), K=np.asarray(kk, np.float32), contacts=np.packbits(contacts),
        hand_boxes=hand_boxes.astype(np.float32), human_visible_px=np.int64(human_mask.sum()),
        object_visible_px=np.int64(object_mask.sum()), source=source, gender=gender))


def convert(root: Path, out: Path, smplh_dir: Path, split: str | None = None, kinects=(1,), every: int = 1,
            limit: int | None = None, catalog_dir: Path | None = None, image_long_side: int | None = 640,
            sequences=None) -> dict:
    from tqdm import tqdm

    from hoitg.core.bundle.catalog import load_catalog
    from hoitg.model.body import load_body_model
    from hoitg.model.data.synth import write_sample

    root, out = Path(root), Path(out)
    frames = list_frames(root, split, kinects, every, sequences)[:limit]
    if not frames:
        raise BehaveError(f"no frames found under {root / 'sequences'} (split {split!r}, kinects {list(kinects)})")
    body = load_body_model("smplh", smplh_dir, real=True)
    catalog = load_catalog(catalog_dir)
    (out / "samples").mkdir(parents=True, exist_ok=True)
    meta = {"format": "hoitg-synth-1", "source": "BEHAVE", "root": str(root), "split": split, "kinects": list(kinects),
            "every": every, "n": len(frames), "body": "smplh", "catalog": catalog.names, "contact_m": 0.05,
            "frames": [f"{s.name}/{f.name}/k{k}" for s, f, k in frames]}
    done = failed = 0
    for i, (seq, frame, k) in enumerate(tqdm(frames, desc="behave", unit="frame")):
        if (out / "samples" / f"{i:06d}.npz").is_file():
            continue
        try:
            write_sample(out, i, convert_frame(root, seq, frame, k, body, catalog, image_long_side))
            done += 1
        except BehaveError as e:
            failed += 1
            log.warning("skipped %s/%s k%d: %s", seq.name, frame.name, k, e)
    meta["last_run"] = {"made": done, "failed": failed}
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    return meta


def behave_arguments(p) -> None:
    """``hoitg behave``'s flags (hoitg/cli.py lists the command)."""
    p.add_argument("--root", required=True, help="the BEHAVE folder (with --annotations: the folder the annotation "
                   "file's file_name entries are relative to)")
    p.add_argument("--smplh-dir", "--smplh", dest="smplh_dir", required=True,
                   help="folder holding SMPLH_NEUTRAL.pkl/.npz (licensed; not shipped)")
    p.add_argument("--annotations", help="a CONTHO-style COCO annotation file (data/base_data/annotations/"
                   "behave_{train,test}.json) to read instead of the raw release layout")
    p.add_argument("--out", required=True, help="output folder of samples (the synthetic scenes' format, docs/DATA.md)")
    p.add_argument("--split", help="train or test: the sequences of split.json")
    p.add_argument("--kinects", default="1", help="cameras to use, e.g. 0,1,2,3 (default 1)")
    p.add_argument("--every", type=int, default=1, help="every Nth frame")
    p.add_argument("--limit", type=int, help="at most N samples")
    p.add_argument("--catalog", help="object templates (_info.json folder), BEHAVE's for real fits")
    p.add_argument("--image-long-side", type=int, default=640, help="downscale photos to this (0: keep)")


def behave_cli(args) -> int:
    """``hoitg behave`` on the release layout (``--annotations`` files go through hoitg.model.data.annotations)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    meta = convert(Path(args.root), Path(args.out), Path(args.smplh_dir), args.split,
                   tuple(int(k) for k in args.kinects.split(",")), args.every, args.limit,
                   Path(args.catalog) if args.catalog else None, args.image_long_side or None)
    print(json.dumps(meta["last_run"]))
    return 0 if meta["last_run"]["made"] or not meta["last_run"]["failed"] else 1
