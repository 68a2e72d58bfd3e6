"""``hoitg synth``: synthetic human-object interaction scenes with ground truth.

Each sample: an Anny body (betas ~ N(0, 1)) in an interaction pose drawn from a small
library (hold in front, carry at the side, lift, push, lean on, sit on, kick, step on),
with joint angles inside human limits; an object of the catalog placed where the
interaction needs it (between the hands, under the pelvis, under the foot), a camera
1.5-4 m away looking at the pair, and a CPU rasteriser (painter's algorithm with a
face-id buffer, Lambert shading, per-vertex clothes/skin colours, random backgrounds).

On disk (``docs/DATA.md``): ``OUT/meta.json``, and per sample ``OUT/samples/NNNNNN.jpg``
(the photo), ``NNNNNN_human.png`` / ``NNNNNN_object.png`` (masks, occlusion applied) and
``NNNNNN.npz`` (ground truth). Generation is parallel, resumable (existing samples are
kept) and reproducible: sample i uses the seed (S, i).
"""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import cv2
import numpy as np

from hoitg.core.bundle.catalog import load_catalog
from hoitg.core.common.geometry import axis_angle_to_matrix
from hoitg.core.common.render import Rasteriser
from hoitg.model.body.joints import JOINT_NAMES, SMPLH_JOINT_NAMES

log = logging.getLogger("hoitg.synth")
J = {n: i for i, n in enumerate(SMPLH_JOINT_NAMES)}
IMAGE_W, IMAGE_H = 640, 480
CONTACT_M = 0.05

# which interactions suit which objects
HOLDABLE = ["backpack", "basketball", "boxlarge", "boxlong", "boxmedium", "boxsmall", "boxtiny", "keyboard",
            "monitor", "plasticcontainer", "suitcase", "toolbox", "trashbin", "yogamat", "yogaball", "chairwood", "stool"]
CARRY_SIDE = ["suitcase", "toolbox", "backpack", "boxtiny", "plasticcontainer", "trashbin", "chairwood", "stool"]
SITTABLE = ["chairblack", "chairwood", "stool", "yogaball", "boxlarge", "tablesmall"]
PUSHABLE = ["boxlarge", "boxmedium", "tablesmall", "tablesquare", "chairblack", "chairwood", "monitor",
            "plasticcontainer", "suitcase", "trashbin", "yogaball"]
KICKABLE = ["basketball", "yogaball", "boxsmall", "boxtiny", "boxmedium", "trashbin", "backpack", "stool"]
STEP_ON = ["boxlarge", "boxmedium", "stool", "yogamat", "keyboard", "plasticcontainer", "tablesmall"]


def rx(a):
    return axis_angle_to_matrix(np.array([a, 0, 0]))


def ry(a):
    return axis_angle_to_matrix(np.array([0, a, 0]))


def rz(a):
    return axis_angle_to_matrix(np.array([0, 0, a]))


def _u(rng, lo, hi):
    return float(rng.uniform(np.radians(lo), np.radians(hi)))


def base_pose(rng) -> np.ndarray:
    """Relaxed standing pose with small natural variation (axis-angle [52,3])."""
    pose = np.zeros((52, 3))
    for j in range(1, 52):
        pose[j] = rng.normal(0, 0.04, 3)
    for name in ("spine1", "spine2", "spine3", "neck", "head"):
        pose[J[name]] += rng.normal(0, 0.05, 3)
    # fingers a little curled
    for side in ("left", "right"):
        for f in ("index", "middle", "ring", "pinky"):
            for k in (1, 2, 3):
                sgn = 1 if side == "left" else -1
                pose[J[f"{side}_{f}{k}"]] += np.array([0, 0, sgn * _u(rng, 5, 40)])
    return pose


def _arms_forward(pose, rng, shoulder=(30, 75), elbow=(20, 80), spread=(-10, 20)):
    for side, s in (("left", 1), ("right", -1)):
        # raise the (A-posed) arm forward: about x, then bring it in towards the midline
        raise_ = rx(-_u(rng, *shoulder)) @ rz(s * _u(rng, *spread))
        pose[J[f"{side}_shoulder"]] = _rotvec(raise_)
        pose[J[f"{side}_elbow"]] = _rotvec(ry(s * _u(rng, *elbow)) @ rx(-_u(rng, 0, 25)))
    return pose


def _rotvec(r):
    from hoitg.core.common.geometry import matrix_to_axis_angle

    return matrix_to_axis_angle(r)


def pose_for(kind: str, rng) -> np.ndarray:
    pose = base_pose(rng)
    if kind in ("hold", "lift"):
        _arms_forward(pose, rng, shoulder=(25, 70) if kind == "hold" else (5, 30), elbow=(30, 90) if kind == "hold" else (0, 25))
        if kind == "lift":
            pose[J["spine1"]] += [_u(rng, 10, 30), 0, 0]
            pose[J["spine2"]] += [_u(rng, 5, 20), 0, 0]
            for side in ("left", "right"):
                pose[J[f"{side}_hip"]] += [-_u(rng, 20, 50), 0, 0]
                pose[J[f"{side}_knee"]] += [_u(rng, 20, 60), 0, 0]
    elif kind == "carry":
        side = "right" if rng.random() < 0.5 else "left"
        pose[J[f"{side}_shoulder"]] += [-_u(rng, -5, 15), 0, 0]
        pose[J[f"{side}_elbow"]] += [-_u(rng, 0, 15), 0, 0]
        pose[J["spine2"]] += [0, 0, (1 if side == "right" else -1) * _u(rng, 0, 8)]
    elif kind in ("push", "lean"):
        _arms_forward(pose, rng, shoulder=(60, 95), elbow=(0, 30), spread=(5, 25))
        pose[J["spine1"]] += [_u(rng, 5, 25) if kind == "lean" else _u(rng, 0, 12), 0, 0]
        if rng.random() < 0.5:  # a step
            pose[J["left_hip"]] += [-_u(rng, 5, 25), 0, 0]
            pose[J["right_hip"]] += [_u(rng, 5, 15), 0, 0]
    elif kind == "sit":
        for side in ("left", "right"):
            pose[J[f"{side}_hip"]] += [-_u(rng, 75, 95), 0, 0]
            pose[J[f"{side}_knee"]] += [_u(rng, 70, 100), 0, 0]
        if rng.random() < 0.6:
            _arms_forward(pose, rng, shoulder=(10, 40), elbow=(30, 80))
    elif kind in ("kick", "step"):
        side = "left" if rng.random() < 0.5 else "right"
        hip = (25, 55) if kind == "kick" else (35, 70)
        pose[J[f"{side}_hip"]] += [-_u(rng, *hip), 0, 0]
        pose[J[f"{side}_knee"]] += [_u(rng, 10, 40) if kind == "kick" else _u(rng, 50, 90), 0, 0]
        pose[J[f"{side}_ankle"]] += [-_u(rng, 0, 20), 0, 0]
        for s2 in ("left", "right"):
            pose[J[f"{s2}_shoulder"]] += [_u(rng, -15, 15), 0, 0]
    return pose


def place_object(kind: str, obj, verts: np.ndarray, joints: np.ndarray, rng, side_hint=None):
    """-> R [3,3], T [3] (body frame: pelvis at 0, y down, facing -z) putting the object
    where the interaction needs it, resting against the body part that touches it."""
    v = obj.vertices
    yaw = rng.normal(0, 0.25)
    if kind in ("sit", "push", "lean") and obj.name.startswith("chair"):
        yaw += np.pi  # the back away from the person sitting / towards the person pushing it
    rot = ry(yaw) @ rx(rng.normal(0, 0.04)) @ rz(rng.normal(0, 0.04))
    pv = v @ rot.T
    lo, hi = pv.min(0), pv.max(0)
    J73 = {n: i for i, n in enumerate(JOINT_NAMES)}
    lw, rw = joints[J73["left_wrist"]], joints[J73["right_wrist"]]
    if kind in ("hold", "lift"):
        mid = (joints[J73["left_middle_tip"]] + joints[J73["right_middle_tip"]]) / 2
        # object centred between the hands, its near side at the hands' depth
        t = mid - (lo + hi) / 2
        t[2] = mid[2] - hi[2] + (hi[2] - lo[2]) * rng.uniform(0.3, 0.6)
        # body front: keep the object in front of the chest
        front = verts[:, 2].min()
        t[2] = min(t[2], front - hi[2] - 0.01)
    elif kind == "carry":
        w = rw if side_hint == "right" else lw
        if joints[J73["right_wrist"]][1] > joints[J73["left_wrist"]][1] and side_hint is None:
            w = rw
        t = w - np.array([(lo[0] + hi[0]) / 2, lo[1], (lo[2] + hi[2]) / 2]) + [0, 0.08, 0]
        side = np.sign(w[0]) if abs(w[0]) > 1e-3 else 1
        t[0] += side * ((hi[0] - lo[0]) / 2 * 0.3)
    elif kind in ("push", "lean"):
        mid = (lw + rw) / 2
        t = np.array([-(lo[0] + hi[0]) / 2 + mid[0], 0, mid[2] - hi[2] - 0.03])
        # top at hand height (tables, low objects) or centred on the hands (tall objects)
        t[1] = mid[1] - lo[1] + 0.02 if (hi[1] - lo[1]) < 0.8 else mid[1] - (lo[1] + hi[1]) / 2
    elif kind == "sit":
        pelvis = joints[0]
        if obj.name.startswith("chair") or obj.name == "tablesmall" or obj.name == "stool":
            seat_top = hi[1] - (0.45 if obj.name != "chairblack" else 0.52)
        else:
            seat_top = lo[1]
        buttocks = verts[:, 1].max() if obj.name == "none" else pelvis[1] + 0.08
        t = np.array([-(lo[0] + hi[0]) / 2, buttocks - seat_top, pelvis[2] - (lo[2] + hi[2]) / 2 + 0.05])
    else:  # kick / step: under the raised foot
        foot = "left" if joints[J73["left_ankle"]][1] < joints[J73["right_ankle"]][1] else "right"
        sole = np.maximum(joints[J73[f"{foot}_heel"]], joints[J73[f"{foot}_big_toe"]])
        toe = joints[J73[f"{foot}_big_toe"]]
        centre = (toe + joints[J73[f"{foot}_heel"]]) / 2
        t = np.array([centre[0] - (lo[0] + hi[0]) / 2, sole[1] + 0.01 - lo[1], centre[2] - (lo[2] + hi[2]) / 2])
        if kind == "kick":
            t[2] = toe[2] - hi[2] - 0.005
            t[1] = toe[1] - (lo[1] + hi[1]) / 2
    return rot, t


def background(rng, w, h):
    top, bottom = rng.uniform(40, 230, 3), rng.uniform(20, 200, 3)
    g = np.linspace(0, 1, h)[:, None, None]
    img = top * (1 - g) + bottom * g + np.zeros((h, w, 3))
    for _ in range(rng.integers(2, 8)):
        x0, y0 = rng.integers(0, w), rng.integers(0, h)
        x1, y1 = x0 + rng.integers(20, w // 2), y0 + rng.integers(20, h // 2)
        cv2.rectangle(img, (int(x0), int(y0)), (int(x1), int(y1)), rng.uniform(0, 255, 3).tolist(), -1)
    img += rng.normal(0, rng.uniform(2, 12), img.shape)
    return cv2.GaussianBlur(np.clip(img, 0, 255).astype(np.uint8), (0, 0), rng.uniform(0.5, 2.5))


def body_vertex_colors(rng, verts_rest: np.ndarray, joints_rest: np.ndarray) -> np.ndarray:
    skin = np.array([rng.uniform(90, 240), rng.uniform(60, 190), rng.uniform(40, 160)])
    shirt, pants = rng.uniform(20, 240, 3), rng.uniform(20, 200, 3)
    y = verts_rest[:, 1]
    col = np.tile(skin, (len(y), 1))
    waist = joints_rest[J["pelvis"], 1] - 0.02
    neck = joints_rest[J["neck"], 1] + 0.04
    ankle = joints_rest[J["left_ankle"], 1] - 0.04
    elbow = joints_rest[J["left_elbow"], 1]
    sleeve = rng.uniform(0, 1) < 0.5
    arm = np.abs(verts_rest[:, 0]) > np.abs(joints_rest[J["left_shoulder"], 0]) + 0.02
    torso = (y > neck) & (y < waist) & (~arm | (sleeve & (y < elbow)))
    col[torso] = shirt
    col[(y >= waist) & (y < ankle)] = pants
    col[y >= ankle] = rng.uniform(10, 80, 3)
    return col


def make_sample(i: int, seed: int, body, catalog, objects=None, appearance: bool = False) -> dict:
    """Sample i of seed S. ``appearance`` varies the look (``hoitg.model.data.appearance``) from its own
    random stream: the geometry, masks and ground truth are the same either way."""
    import torch

    rng = np.random.default_rng([seed, i])
    names = objects or catalog.names
    obj_name = names[rng.integers(len(names))]
    kinds = [k for k, pool in (("hold", HOLDABLE), ("lift", HOLDABLE), ("carry", CARRY_SIDE), ("push", PUSHABLE),
                               ("lean", PUSHABLE), ("sit", SITTABLE), ("kick", KICKABLE), ("step", STEP_ON))
             if obj_name in pool] or ["hold"]
    kind = kinds[rng.integers(len(kinds))]
    obj = catalog[obj_name]
    betas = np.clip(rng.normal(0, 1, 10), -2.5, 2.5)
    pose = pose_for(kind, rng)
    with torch.no_grad():
        out = body(torch.tensor(betas[None], dtype=torch.float32), torch.tensor(pose[None], dtype=torch.float32))
        rest = body(torch.tensor(betas[None], dtype=torch.float32), torch.zeros(1, 52, 3))
    verts, joints = out["vertices"][0].double().numpy(), out["joints"][0].double().numpy()
    r_obj, t_obj = place_object(kind, obj, verts, joints, rng)
    # the view: the pair turned about the vertical, a little pitch; camera 1.5-4 m away
    yaw = rng.uniform(-np.pi, np.pi) if rng.random() < 0.3 else rng.uniform(-1.0, 1.0)
    r_view = rx(rng.uniform(-0.35, 0.1)) @ ry(yaw) @ rz(rng.normal(0, 0.03))
    obj_v_body = obj.vertices @ r_obj.T + t_obj
    centre_body = np.concatenate([verts, obj_v_body]).mean(0)
    dist = rng.uniform(1.5, 4.0)
    focal = rng.uniform(500, 800)
    k = np.array([[focal, 0, IMAGE_W / 2], [0, focal, IMAGE_H / 2], [0, 0, 1]])
    offset = np.array([0, 0, dist]) + [rng.uniform(-0.3, 0.3) * dist * 0.3, rng.uniform(-0.2, 0.2) * dist * 0.3, 0]
    to_cam = lambda p: (p - centre_body) @ r_view.T + offset  # noqa: E731
    hv, jv, ov = to_cam(verts), to_cam(joints), to_cam(obj_v_body)
    # root pose in the camera frame: the view rotation composes with the body's root
    from hoitg.core.common.geometry import matrix_to_axis_angle

    pose_cam = pose.copy()
    pose_cam[0] = matrix_to_axis_angle(r_view @ axis_angle_to_matrix(pose[0]))
    r_cam = r_view @ r_obj
    t_cam = to_cam(t_obj[None])[0]
    # render
    faces_h = body.faces.numpy()
    faces_o = obj.faces + len(hv)
    colors_v = body_vertex_colors(rng, rest["vertices"][0].numpy(), rest["joints"][0].numpy())
    face_col_h = colors_v[faces_h].mean(1)
    face_col_o = np.tile(rng.uniform(30, 240, 3), (len(obj.faces), 1))
    rng_app = np.random.default_rng([seed, i, 1]) if appearance else None
    if appearance:
        from hoitg.model.data import appearance as app

        skin = rng_app.uniform(0, 1)
        colors_v = _recolour(rng_app, colors_v, skin, rest["vertices"][0, :, 1].numpy())
        face_col_h = colors_v[faces_h].mean(1)
        face_col_o = np.tile(rng_app.uniform(10, 250, 3), (len(obj.faces), 1))
    fid, col = Rasteriser(IMAGE_W, IMAGE_H).render(np.concatenate([hv, ov]), np.concatenate([faces_h, faces_o]),
                                                   np.concatenate([face_col_h, face_col_o]), k,
                                                   app.light(rng_app) if appearance else None)
    img = background(rng, IMAGE_W, IMAGE_H).astype(np.float64)
    drawn = fid >= 0
    human_mask = drawn & (fid < len(faces_h))
    object_mask = drawn & (fid >= len(faces_h))
    img[drawn] = col[fid[drawn]]
    noise = rng.normal(0, 3, img.shape)  # drawn in both modes: the rest of the sample's draws stay the same
    if appearance:
        img = app.backdrop(rng_app, IMAGE_H, IMAGE_W)
        shaded = np.zeros_like(img)
        shaded[drawn] = col[fid[drawn]]
        for m, strength in ((human_mask, rng_app.uniform(0.0, 0.5)), (object_mask, rng_app.uniform(0.0, 0.8))):
            tex = app.surface_texture(rng_app, IMAGE_H, IMAGE_W, strength)
            img[m] = (shaded * tex)[m]
        img = app.finish(rng_app, img)
    else:
        img = np.clip(img + noise, 0, 255).astype(np.uint8)
    contacts, j2d, hand_boxes = contacts_and_hands(hv, jv, ov, obj.faces, k, int(rng.integers(1 << 30)))
    return dict(image=img, human_mask=human_mask, object_mask=object_mask, gt=dict(
        object_id=np.int64(catalog.index(obj_name)), interaction=kind, betas=betas.astype(np.float32),
        pose=pose_cam.astype(np.float32), joints_cam=jv.astype(np.float32), pelvis_cam=jv[0].astype(np.float32),
        joints_2d=j2d.astype(np.float32), object_rotation=r_cam.astype(np.float32),
        object_translation=t_cam.astype(np.float32), K=k.astype(np.float32),
        contacts=np.packbits(contacts), hand_boxes=np.array(hand_boxes, np.float32),
        human_visible_px=np.int64(human_mask.sum()), object_visible_px=np.int64(object_mask.sum())))


def contacts_and_hands(hv, jv, ov, faces_o, k, seed: int):
    """Camera-frame human vertices, joints and object vertices -> per-vertex contacts (within
    5 cm of 6000 samples of the object's surface), 2D joints (px) and the two hand boxes (xyxy px)."""
    from scipy.spatial import cKDTree
    import trimesh

    surf, _ = trimesh.sample.sample_surface(trimesh.Trimesh(ov, faces_o, process=False), 6000, seed=seed)
    contacts = cKDTree(surf).query(hv, distance_upper_bound=CONTACT_M)[0] < CONTACT_M
    j2d = jv[:, :2] / jv[:, 2:] * np.array([k[0, 0], k[1, 1]]) + k[:2, 2]
    hand_boxes = []
    for side in ("left", "right"):
        idx = [JOINT_NAMES.index(n) for n in JOINT_NAMES if n.startswith(f"{side}_") and
               any(f in n for f in ("thumb", "index", "middle", "ring", "pinky", "wrist"))]
        p = j2d[idx]
        hand_boxes.append([*p.min(0), *p.max(0)])
    return contacts, j2d, np.array(hand_boxes)


def _recolour(rng, colors_v: np.ndarray, skin: float, rest_y: np.ndarray) -> np.ndarray:
    """Per-vertex colours with photo-like skin tones (dark to light) and fresh cloth colours; the
    regions (skin, shirt, trousers, shoes) are those of ``body_vertex_colors``."""
    out = colors_v.copy()
    groups = {tuple(c) for c in np.round(colors_v, 6)}
    tones = np.array([[70, 45, 30], [140, 95, 70], [200, 150, 120], [235, 200, 175]], np.float64)
    k = skin * (len(tones) - 1)
    tone = tones[int(np.floor(k))] * (1 - k % 1) + tones[min(int(np.floor(k)) + 1, len(tones) - 1)] * (k % 1)
    first = np.round(colors_v[int(np.argmin(rest_y))], 6)  # the top of the head (y down) is skin
    for g in groups:
        m = np.all(np.round(colors_v, 6) == g, axis=1)
        out[m] = tone if np.allclose(g, first) else rng.uniform(5, 250, 3)
    return out


def write_sample(out: Path, i: int, s: dict):
    base = out / "samples" / f"{i:06d}"
    cv2.imwrite(str(base) + ".jpg", cv2.cvtColor(s["image"], cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
    cv2.imwrite(str(base) + "_human.png", s["human_mask"].astype(np.uint8) * 255)
    cv2.imwrite(str(base) + "_object.png", s["object_mask"].astype(np.uint8) * 255)
    tmp = Path(str(base) + ".tmp.npz")
    np.savez_compressed(tmp, **s["gt"])
    tmp.rename(str(base) + ".npz")  # the npz is written last: its presence marks a finished sample


_WORKER = {}


def _init_worker(catalog_dir):
    import torch

    from hoitg.model.body import load_body_model

    torch.set_num_threads(1)
    _WORKER["body"] = load_body_model("anny")
    _WORKER["catalog"] = load_catalog(catalog_dir)


def _work(args):
    i, seed, out, objects, appearance = args
    s = make_sample(i, seed, _WORKER["body"], _WORKER["catalog"], objects, appearance)
    write_sample(Path(out), i, s)
    return i


def synthesize(n: int, out: Path, seed: int = 0, objects=None, workers: int = 2, catalog_dir=None,
               appearance: bool = True) -> dict:
    from multiprocessing import get_context

    from tqdm import tqdm

    out = Path(out)
    (out / "samples").mkdir(parents=True, exist_ok=True)
    cat = load_catalog(catalog_dir)
    if objects:
        for o in objects:
            cat.index(o)
    meta_path = out / "meta.json"
    meta = {"format": "hoitg-synth-1", "seed": seed, "n": n, "body": "anny", "catalog": cat.names,
            "objects": objects or cat.names, "image_size": [IMAGE_W, IMAGE_H], "contact_m": CONTACT_M,
            "appearance": bool(appearance)}
    if meta_path.is_file():
        old = json.loads(meta_path.read_text())
        if old.get("seed") != seed or old.get("objects") != meta["objects"] or \
                bool(old.get("appearance", False)) != bool(appearance):
            raise ValueError(f"{out} holds samples of another seed/object set/appearance setting (seed "
                             f"{old.get('seed')}, appearance {'on' if old.get('appearance') else 'off'}); "
                             "use a new folder")
        meta["n"] = max(n, old.get("n", 0))
    meta_path.write_text(json.dumps(meta, indent=2))
    todo = [i for i in range(n) if not (out / "samples" / f"{i:06d}.npz").is_file()]
    log.info("%d samples to make (%d already there)", len(todo), n - len(todo))
    t0 = time.time()
    jobs = [(i, seed, str(out), objects, bool(appearance)) for i in todo]
    if workers <= 1:
        _init_worker(catalog_dir)
        for j in tqdm(jobs, desc="synth", unit="sample"):
            _work(j)
    else:
        with get_context("spawn").Pool(workers, _init_worker, (catalog_dir,)) as pool:
            for _ in tqdm(pool.imap_unordered(_work, jobs, chunksize=4), total=len(jobs), desc="synth", unit="sample"):
                pass
    dt = time.time() - t0
    rate = len(todo) / dt if todo else 0.0
    meta["last_run"] = {"made": len(todo), "seconds": round(dt, 1), "samples_per_s": round(rate, 2), "workers": workers}
    meta_path.write_text(json.dumps(meta, indent=2))
    return meta


def synth_arguments(p) -> None:
    """``hoitg synth``'s flags (hoitg/cli.py lists the command)."""
    p.add_argument("--n", type=int, required=True, help="number of samples (existing ones are kept: resumable)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0, help="sample i is made from the seed (S, i)")
    p.add_argument("--objects", nargs="+", help="restrict to these catalog names")
    p.add_argument("--workers", type=int, default=2, help="parallel processes")
    p.add_argument("--catalog", help="object catalog folder (default: the shipped one)")
    p.add_argument("--appearance", default="on", choices=["on", "off"],
                   help="on (default): textured/photo backgrounds and floors, skin/cloth/object colours and "
                        "textures, lighting, blur, noise, white balance, JPEG quality vary; off: the flat renders "
                        "of earlier data. The geometry of a seed is the same either way")


def synth_cli(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    meta = synthesize(args.n, Path(args.out), args.seed, args.objects, args.workers, args.catalog,
                      appearance=args.appearance == "on")
    print(json.dumps(meta["last_run"]))
    return 0
