"""``hoitg evaluate`` and ``hoitg score``: the paper's evaluation protocol.

Per image: the predicted human and object vertices are concatenated and aligned to the
ground truth by one similarity Procrustes; 6000 points are sampled on each aligned
surface and on the ground truth's; Chamfer = mean nearest distance both ways, summed,
in cm, for the human and the object separately. Contact (the reference's
``eval_contact_score``): a predicted human vertex is in contact when the nearest vertex of
the predicted object mesh is within 5 cm, on the pelvis-relative predicted meshes before
alignment; precision is averaged over the images with predicted contacts, recall over those
with true contacts. ``contact_on="surface"`` measures to 6000 samples of the object's surface
instead, for coarse object meshes whose vertices are far apart (a box of 8 corners).

``--baseline mean`` predicts the bundle's stored mean human mesh and per-object mean
object pose (``baseline.npz``) through the same code: the floor every number must beat.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from hoitg.core.common.geometry import apply_similarity, procrustes
from hoitg.model.training.baseline import gt_meshes

N_SAMPLES = 6000
CONTACT_M = 0.05


def sample_surface(v: np.ndarray, f: np.ndarray, n: int = N_SAMPLES, seed: int = 0) -> np.ndarray:
    import trimesh

    pts, _ = trimesh.sample.sample_surface(trimesh.Trimesh(v, f, process=False), n, seed=seed)
    return np.asarray(pts)


def chamfer_cm(a: np.ndarray, b: np.ndarray) -> float:
    """Mean nearest distance a->b plus b->a, in cm (points in metres)."""
    return float((cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()) * 100)


CONTACT_ON = ("vertices", "surface")


def predicted_contacts(pred_h: np.ndarray, pred_o: np.ndarray, faces_o, contact_on: str = "vertices",
                       seed: int = 0) -> np.ndarray:
    """[V] bool: human vertices within 5 cm of the object's vertices (or of its surface samples)."""
    if contact_on not in CONTACT_ON:
        raise ValueError(f"contact_on must be one of {CONTACT_ON}, not {contact_on!r}")
    target = pred_o if contact_on == "vertices" else sample_surface(pred_o, faces_o, seed=seed + 2)
    return cKDTree(target).query(pred_h)[0] < CONTACT_M


def score_one(pred_h, gt_h, faces_h, pred_o, gt_o, faces_o, gt_contacts=None, seed: int = 0,
              contact_on: str = "vertices") -> dict:
    pred = np.concatenate([pred_h, pred_o])
    gt = np.concatenate([gt_h, gt_o])
    s, r, t = procrustes(pred, gt, scale=True)
    al = apply_similarity(pred, s, r, t)
    al_h, al_o = al[: len(pred_h)], al[len(pred_h):]
    res = {
        # the same sampling seed on both sides: a perfect prediction scores exactly 0
        "cd_human_cm": chamfer_cm(sample_surface(al_h, faces_h, seed=seed), sample_surface(gt_h, faces_h, seed=seed)),
        "cd_object_cm": chamfer_cm(sample_surface(al_o, faces_o, seed=seed), sample_surface(gt_o, faces_o, seed=seed)),
    }
    if gt_contacts is not None:
        pred_c = predicted_contacts(pred_h, pred_o, faces_o, contact_on, seed)
        gt_c = np.asarray(gt_contacts, bool)
        tp = float((pred_c & gt_c).sum())
        res["contact_precision"] = tp / pred_c.sum() if pred_c.any() else None
        res["contact_recall"] = tp / gt_c.sum() if gt_c.any() else None
    return res


def aggregate(rows: list[dict]) -> dict:
    out = {"n": len(rows)}
    for k in ("cd_human_cm", "cd_object_cm", "contact_precision", "contact_recall", "object_rotation_error_deg",
              "object_translation_error_cm", "silhouette_iou_human", "silhouette_iou_object",
              "silhouette_iou_human_network", "silhouette_iou_object_network", "landmark_error_px",
              "landmark_error_px_network", "pa_mpjpe_mm", "pose_fitted", "pelvis_error_cm",
              "object_translation_error_abs_cm", "object_translation_error_depth_cm",
              "object_translation_error_lateral_cm", "object_adds_cm", "object_adds_start_cm", "object_adds_abs_cm",
              "person_found", "person_landmark_error_px"):
        vals = [r[k] for r in rows if r.get(k) is not None]
        if not vals and k.startswith(("object_", "silhouette_", "landmark_", "pa_mpjpe", "pose_", "pelvis_", "person_")):
            continue
        out[k] = float(np.mean(vals)) if vals else None
        if k == "person_landmark_error_px" and vals:  # a few scenes with the sides exchanged weigh on the mean
            out[k + "_median"] = float(np.median(vals))
        if k.startswith("contact"):
            out[k + "_images"] = len(vals)
    return out


# ------------------------------------------------------------------ predictions


def evaluate(data: Path, export: Path | None = None, checkpoint: Path | None = None, config: str = "lite",
             body_name: str = "anny", baseline: str | None = None, masks: str = "gt", limit: int | None = None,
             batch_size: int = 8, threads: int = 0, seg_options: dict | None = None, smplh_dir: Path | None = None,
             contact_on: str = "vertices", refine: str = "none", landmarks: str = "auto",
             camera: str = "virtual", start: str = "network") -> dict:
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.model.body import load_body_model
    from hoitg.model.data.dataset import SynthDataset, list_samples
    from hoitg.model.export.export import check_body_matches

    if contact_on not in CONTACT_ON:
        raise ValueError(f"contact_on must be one of {CONTACT_ON}, not {contact_on!r}")
    body = load_body_model(body_name, smplh_dir, real=True)
    n = len(list_samples(data))
    idx = list(range(min(n, limit))) if limit else None
    ds = SynthDataset(data, idx, augment=False, num_vertices=body.num_vertices)
    cat = ds.catalog
    runtime = net = base = None
    if export:
        bundle = Bundle.load(export)
        if bundle.spec.body.model.split("-")[0] != body.name.split("-")[0]:
            raise ValueError(f"{export} holds a {bundle.manifest['body']['model']!r} network; evaluate it with "
                             f"--body {bundle.manifest['body']['model'].split('-')[0]}")
        check_body_matches(body, bundle.spec.body.arrays_sha256, f"bundle {export}")
        if baseline == "mean":
            p = bundle.path("baseline.npz")
            if p is None or not p.is_file():
                raise ValueError(f"{export} stores no baseline.npz (bundles of trained models do); "
                                 "the mean baseline needs the training data's means")
            base = dict(np.load(p))
        else:
            from hoitg.core.runtime.runtime import Runtime

            runtime = Runtime(bundle, threads)
        faces_h = bundle.faces
    elif checkpoint:
        from hoitg.model.export.export import load_checkpoint_into
        from hoitg.model.network.hoi_tg import build_network

        net = build_network(config, body).eval()
        load_checkpoint_into(net, Path(checkpoint))
        faces_h = body.faces.numpy()
    else:
        raise ValueError("give --export DIR or --checkpoint CKPT")
    if refine != "none" and runtime is None:
        raise ValueError("--refine runs the service's refinement: evaluate a bundle (--export)")
    if runtime is not None:
        rows, extra = _evaluate_chain(ds, body, bundle, runtime, masks, threads, seg_options, contact_on, refine,
                                      landmarks, camera, start)
    else:
        rows, extra = _evaluate_batches(ds, body, cat, faces_h, masks, base, net, batch_size, contact_on), {}
    res = aggregate(rows)
    if rows and "object_adds_correct" in rows[0]:
        res["object_adds_recall"] = float(np.mean([r["object_adds_correct"] for r in rows]))
        # the recall were the object's depth relative to the pelvis, or its whole offset from it, the truth's
        for k in ("true_depth", "true_offset"):
            res[f"object_adds_recall_{k}"] = float(np.mean([r[f"object_adds_{k}_correct"] for r in rows]))
    if rows and "object_adds_start_correct" in rows[0]:
        res.update(adds_by_chosen(rows))
    assumed = [r for r in rows if r.get("contact_assumed_true_cm") is not None]
    if assumed:  # the touching parts the object fit assumed (the request's, else found in the photo), in the truth
        res.update(contact_assumed_scenes=len(assumed),
                   contact_assumed_true_cm_median=float(np.median([r["contact_assumed_true_cm"] for r in assumed])),
                   contact_assumed_real=float(np.mean([r["contact_assumed_real"] for r in assumed])))
    if rows and "object_adds_abs_correct" in rows[0]:  # --camera scene: the same in the photo's camera
        res["object_adds_abs_recall"] = float(np.mean([r["object_adds_abs_correct"] for r in rows]))
    res.update(extra, start=start)
    res["object_errors"] = ("rotation: geodesic angle, the least over the object's look-alike poses (its symmetry); "
                            "translation: of the object relative to the pelvis")
    res.update({"data": str(data), "masks": masks, "model": str(export or checkpoint),
                "baseline": baseline, "protocol": "similarity Procrustes on concatenated meshes, 6000 samples, "
                                    f"5 cm contact to the object's {contact_on}", "contact_on": contact_on})
    return res


def adds_by_chosen(rows: list[dict]) -> dict:
    """The start's ADD-S recall (the pose the fits began from: the network's, or ``--start random``'s) and, by the
    candidate the object fit chose (``network``, ``search``; ``none`` where no object fit ran), how many scenes,
    the recall after the fits and the start's recall on the same scenes: where the fits gain or lose."""
    by = {}
    for r in rows:
        by.setdefault(r.get("object_fit_chosen") or "none", []).append(r)
    return {"object_adds_recall_start": float(np.mean([r["object_adds_start_correct"] for r in rows])),
            "object_adds_recall_by_chosen": {
                k: {"n": len(v), "recall": float(np.mean([r["object_adds_correct"] for r in v])),
                    "recall_start": float(np.mean([r["object_adds_start_correct"] for r in v]))}
                for k, v in sorted(by.items())}}


def _evaluate_batches(ds, body, cat, faces_h, masks, base, net, batch_size, contact_on="vertices") -> list[dict]:
    """The baseline and torch checkpoints: pelvis-relative meshes, the crops of the ground-truth masks
    (``masks == "none"`` zeroes the mask channels; ``predicted`` needs a bundle's segmenter)."""
    import torch
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    if masks == "predicted":
        raise ValueError("--masks predicted runs a bundle's segmenter: use --export")
    rows = []
    for batch in tqdm(DataLoader(ds, batch_size=batch_size, num_workers=0), desc="evaluate", unit="batch"):
        gt_v, gt_r, gt_t = gt_meshes(body, batch)
        ids = batch["object_id"].numpy()
        image = batch["image"].numpy().copy()
        if masks == "none":
            image[:, 3:] = 0
        if base is not None:
            pv = np.repeat(base["human_vertices"][None], len(ids), 0)
            pr, pt = base["object_rotation"][ids], base["object_translation"][ids]
        else:
            with torch.no_grad():
                out = net(torch.from_numpy(image), batch["object_id"], batch["object_keypoints"], batch["object_adjacency"])
            pv, pr, pt = (out[k].numpy() for k in ("human_vertices", "object_rotation", "object_translation"))
        for b in range(len(ids)):
            rows.append(score_pelvis_relative(cat.objects[int(ids[b])], pv[b], pr[b], pt[b], gt_v[b], gt_r[b], gt_t[b],
                                              faces_h, batch["contacts"][b].numpy(), seed=int(batch["index"][b]),
                                              contact_on=contact_on))
    return rows


def score_pelvis_relative(obj, pred_v, pred_r, pred_t, gt_v, gt_r, gt_t, faces_h, gt_contacts=None,
                          seed: int = 0, contact_on: str = "vertices") -> dict:
    """``score_one`` on pelvis-relative meshes and object poses (the template ``obj`` posed by R, T
    on both sides), plus the object's rotation and translation errors."""
    tv = obj.vertices
    row = score_one(np.asarray(pred_v, np.float64), gt_v, faces_h, tv @ np.asarray(pred_r).T + pred_t,
                    tv @ gt_r.T + gt_t, obj.faces, gt_contacts, seed=seed, contact_on=contact_on)
    row["object_rotation_error_deg"] = rotation_error_deg(pred_r, gt_r, obj)
    row["object_translation_error_cm"] = float(np.linalg.norm(pred_t - gt_t) * 100)
    return row


def rotation_error_deg(r1: np.ndarray, r2: np.ndarray, template=None) -> float:
    """The geodesic angle between two rotations (degrees); with the object's ``template``, the least over the
    poses that look alike by its symmetry (``hoitg.core.bundle.symmetry``: a box turned over is no error)."""
    if template is not None:
        from hoitg.core.bundle.symmetry import template_symmetry

        return template_symmetry(template.vertices, template.faces).angle_deg(r1, r2)
    c = (np.trace(np.asarray(r1).T @ np.asarray(r2)) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


LANDMARKS = ("auto", "person", "simulated", "none")
SIM_NOISE_PX, SIM_NOISE_M, SIM_DROPOUT = 2.0, 0.02, 0.2


def person_landmark_scores(lms, gt: dict) -> dict:
    """The landmarks the fits were given ([(joint, x, y, weight)]: the person model's, or simulated) against the
    scene's true 2D joints: ``person_found`` (1.0 where there were any) and ``person_landmark_error_px``, the
    mean distance over those of weight >= 0.5, sides as labelled (the pose stage's left/right check comes later),
    None without landmarks. What the person model is worth on these images, apart from the fits."""
    from hoitg.core.fit.pose import mean_landmark_error

    if not lms:
        return {"person_found": 0.0, "person_landmark_error_px": None}
    truth = np.asarray(gt["joints_2d"], np.float64)[[j for j, _, _, _ in lms]]
    return {"person_found": 1.0, "person_landmark_error_px": mean_landmark_error(
        truth, [(x, y) for _, x, y, _ in lms], [w for _, _, _, w in lms])}


def simulated_person(gt: dict, seed: int) -> dict:
    """A person model's answer simulated from a scene's ground truth, in the shape of
    ``person_summary``: the 33 BlazePose landmarks that map to a body joint, at the joint's 2D
    position with 2 px noise and its 3D position about the hips' midpoint with 2 cm noise; 20%
    of them dropped (visibility 0), the unmapped ones invisible."""
    from hoitg.core.common.joints import BLAZEPOSE_NAMES, landmark_joint_pairs

    rng = np.random.default_rng([seed, 33])
    j3 = np.asarray(gt["joints_cam"], np.float64)
    hips = (j3[1] + j3[2]) / 2
    px = [[0.0, 0.0, 0.0] for _ in BLAZEPOSE_NAMES]
    world = [[0.0, 0.0, 0.0] for _ in BLAZEPOSE_NAMES]
    for i, j in landmark_joint_pairs(BLAZEPOSE_NAMES):
        x, y = np.asarray(gt["joints_2d"][j], np.float64) + rng.normal(size=2) * SIM_NOISE_PX
        keep = rng.random() >= SIM_DROPOUT
        px[i] = [float(x), float(y), 0.9 if keep else 0.0]
        world[i] = (j3[j] - hips + rng.normal(size=3) * SIM_NOISE_M).tolist()
    return {"model": "simulated", "landmarks_px": px, "world_landmarks_m": world, "landmark_names": BLAZEPOSE_NAMES}


def _evaluate_chain(ds, body, bundle, runtime, masks, threads, seg_options=None, contact_on="vertices",
                    refine: str = "none", landmarks: str = "auto", camera: str = "virtual", start: str = "network"):
    """A bundle through the service's own path, one image at a time (batch 1): masks (ground truth,
    the segmenter's, or none) -> crop -> ONNX -> camera-frame answer; adds the object's rotation
    and translation errors, the segmenter's mask IoU and the time of each stage."""
    import time

    from tqdm import tqdm

    from hoitg.model.training.segmenter import iou
    from hoitg.core.masks.checks import find_landmarks, person_summary
    from hoitg.core.request.fields import parse_camera
    from hoitg.core.reconstructor import Reconstructor
    from hoitg.core.fit.refine import landmarks_for_fit
    from hoitg.core.masks.segment import MaskState
    from hoitg.model.training.starts import wrong_start


    landmarks, person_model, chain = _landmarks_and_chain(bundle, masks, landmarks, refine, threads, seg_options)
    # whether landmarks are sought (their scores reported): the person model's, the simulated ones, or with
    # predicted masks the mask chain's person model's
    sought = person_model is not None or landmarks == "simulated" or (
        masks == "predicted" and landmarks in ("auto", "person")
        and any(s.source == "person_model" for s in chain.segmenters))
    rows, ious, t_seg, t_net, t_ref = [], {"human": [], "object": []}, [], [], []
    rec = Reconstructor(bundle, runtime, chain, refine)  # the service's two halves, the network between
    for i in tqdm(range(len(ds)), desc=f"evaluate (masks {masks})", unit="img"):
        img, hm, om, gt = ds.load_raw(i)
        oid = int(gt["object_id"])
        name = bundle.catalog.names[oid]
        person = None
        if masks == "predicted":
            st = MaskState()
            t_seg.append(chain.run(img, st, oid, name))
            got, person = st.masks, st.person
            for k, (p, g) in enumerate(zip(got, (hm, om))):
                if g is not None:
                    ious[("human", "object")[k]].append(iou(p if p is not None else np.zeros_like(g), g))
            hm, om = got
        elif masks == "none":
            hm = om = None
        if person_model is not None:  # as the service finds them
            person, _ = find_landmarks(person_model, img, hm)
        psum = person_summary(person) if person is not None and landmarks in ("auto", "person") else None
        if landmarks == "simulated":
            psum = simulated_person(gt, i)
        lms = landmarks_for_fit(None, psum)
        info = {"source": masks, "person": psum}
        if camera == "scene":  # the scene's own intrinsics: the answer in the photo's camera
            k = np.asarray(gt["K"], np.float64)
            info["camera"] = parse_camera({"intrinsics": [k[0, 0], k[1, 1], k[0, 2], k[1, 2]]}, img.shape, None)
        prepared = rec.prepare_arrays(img, hm, om, oid, refine, info)
        t = time.perf_counter()
        out = runtime.run(prepared.prep.crop[None], np.array([oid]))
        t_net.append(time.perf_counter() - t)
        seen = {}

        def start_from(res, i=i):  # the network's answer, before the fits: kept for the errors below
            if start == "random":
                wrong_start(res, i)
            seen["camera"], seen["joints"] = res.camera, np.asarray(res.joints, np.float64)
            seen["rotation"], seen["translation"] = (np.array(res.rotation, np.float64),
                                                     np.array(res.translation, np.float64))

        res = rec.finish(prepared, {k: v[0] for k, v in out.items()}, start=start_from)
        t_ref.append(res.timings_ms["refine"] / 1000)
        rows.append(_score_scene(res, gt, out, seen, body, bundle, lms, i, contact_on, camera))
        if sought:
            rows[-1].update(person_landmark_scores(lms, gt))
    extra = {"hoi_network_ms": float(np.mean(t_net) * 1000), "batch": 1, "refine": refine,
             "refine_ms_median": float(np.median(t_ref) * 1000)}
    if masks == "predicted":
        extra.update({"segmenter_ms": float(np.mean(t_seg) * 1000), "segmenters": chain.names,
                      "mask_iou_human": float(np.mean(ious["human"])) if ious["human"] else None,
                      "mask_iou_object": float(np.mean(ious["object"])) if ious["object"] else None})
    rec.close()
    return rows, extra


def _score_scene(res, gt, out, seen: dict, body, bundle, lms, i: int, contact_on: str, camera: str) -> dict:
    """One scene's answer against its ground truth: Chamfer and contact (``score_one``), the object's ADD-S,
    rotation and translation errors (pelvis-relative: the answer's depth is its camera's), the agreement
    before and after the fits, PA-MPJPE and the landmark errors. ``seen``: the network's camera and joints."""
    from hoitg.core.fit.pose import landmark_error_px, pa_mpjpe

    cam, joints_network = seen["camera"], seen["joints"]
    joints_final = np.asarray(res.joints, np.float64)
    pr, pt = np.asarray(res.rotation, np.float64), np.asarray(res.translation, np.float64)
    # relative to the pelvis: the camera-frame depth is the service's virtual crop camera's
    # (focal 1000 px at 256), not the photo's, so absolute T is not comparable across cameras
    # (the network's own pelvis-relative translation is T minus its camera translation)
    # (the pelvis: the network's camera translation, moved as the refinement moved joint 0)
    moved = np.asarray(res.camera.moved_from_virtual_m or [0.0, 0.0, 0.0], np.float64)  # real intrinsics
    pelvis_network = np.asarray(out["camera_translation"][0], np.float64) + moved
    rel = pt - (pelvis_network + joints_final[0] - joints_network[0])
    # its parts: along the camera's z axis (depth: what an outline tells least) and across it
    t_vec = rel - (np.asarray(gt["object_translation"], np.float64) - gt["pelvis_cam"])
    t_err = float(np.linalg.norm(t_vec) * 100)
    gv, go, tmpl, contacts = _truth(body, bundle, gt)
    r_err = rotation_error_deg(pr, gt["object_rotation"], tmpl)
    row = score_one(res.human_vertices.astype(np.float64), gv, bundle.faces,
                    res.object_vertices.astype(np.float64), go, tmpl.faces, contacts, seed=i,
                    contact_on=contact_on)
    tv = tmpl.vertices
    pelvis_gt = np.asarray(gt["pelvis_cam"], np.float64)
    adds, adds_true_depth, adds_true_offset = adds_parts(tv, pr, rel, go - pelvis_gt, t_vec)  # go: in the camera
    diameter = object_diameter(tv)
    # the object's pose the fits started from (the network's, or the wrong start), relative to the network's pelvis
    rel_start = seen["translation"] - pelvis_network
    adds_start = adds_m(tv @ seen["rotation"].T + rel_start, go - pelvis_gt)
    object_fit = (res.refine or {}).get("object_fit") or {}
    row.update(object_adds_start_cm=adds_start * 100, object_adds_start_correct=float(adds_start < 0.1 * diameter),
               object_fit_chosen=object_fit.get("chosen"))
    if object_fit.get("contact_parts"):  # the parts the object fit held to the object: do they touch in the truth?
        from hoitg.core.fit.scoring import contact_cm

        true_cm = contact_cm(np.asarray(gt["joints_cam"], np.float64), go, tmpl.faces,
                             object_fit["contact_parts"])["contact_cm"]
        # within the contact metric's distance
        row.update(contact_assumed_true_cm=true_cm, contact_assumed_real=float(true_cm <= CONTACT_M * 100))
    row.update(object_adds_cm=adds * 100, object_adds_correct=float(adds < 0.1 * diameter),
               object_adds_true_depth_correct=float(adds_true_depth < 0.1 * diameter),
               object_adds_true_offset_correct=float(adds_true_offset < 0.1 * diameter),
               object_rotation_error_deg=r_err, object_translation_error_cm=t_err,
               object_translation_error_depth_cm=float(abs(t_vec[2]) * 100),
               object_translation_error_lateral_cm=float(np.linalg.norm(t_vec[:2]) * 100),
               silhouette_iou_human=res.agreement["human_mask_iou"],
               silhouette_iou_object=res.agreement["object_mask_iou"],
               silhouette_iou_human_network=res.agreement_network["human_mask_iou"],
               silhouette_iou_object_network=res.agreement_network["object_mask_iou"],
               pa_mpjpe_mm=1000 * pa_mpjpe(joints_final[:22], np.asarray(gt["joints_cam"], np.float64)[:22]),
               landmark_error_px=landmark_error_px(joints_final, lms, cam.focal_px, cam.principal_px),
               landmark_error_px_network=landmark_error_px(joints_network, lms, cam.focal_px,
                                                           cam.principal_px),
               pose_fitted=float(res.human_fit.get("pose_source") == "landmarks"))
    if camera == "scene":  # placement in the photo's camera, absolute
        adds_abs = adds_m(tv @ pr.T + pt, go)
        row.update(
            pelvis_error_cm=float(np.linalg.norm(joints_final[0] - gt["pelvis_cam"]) * 100),
            object_translation_error_abs_cm=float(np.linalg.norm(pt - gt["object_translation"]) * 100),
            object_adds_abs_cm=adds_abs * 100, object_adds_abs_correct=float(adds_abs < 0.1 * diameter))
    return row


def _landmarks_and_chain(bundle, masks: str, landmarks: str, refine: str, threads: int, seg_options):
    """-> (the landmarks' source, the person model or None, the mask chain) of an evaluation: ``auto`` is the
    person model's landmarks wherever the refinement uses them, as the service does; ``--masks predicted``
    runs the bundle's mask chain."""
    from hoitg.core.fit.refine import needs_landmarks
    from hoitg.core.masks.segment import MaskChain, build_chain

    if landmarks not in LANDMARKS:
        raise ValueError(f"landmarks must be one of {'|'.join(LANDMARKS)}, not {landmarks!r}")
    person_model = None
    if landmarks == "auto" and needs_landmarks(refine) and masks != "predicted":
        landmarks = "person" if bundle.manifest.get("person_model") else "none"
    if landmarks == "person" and masks != "predicted":
        found = [s for s in build_chain(bundle, threads=threads, use_bundled=False).segmenters
                 if s.source == "person_model"]
        if not found:
            raise ValueError(f"{bundle.root} has no person model (person/): --landmarks person needs it")
        person_model = found[0]
    chain = MaskChain()
    if masks == "predicted":
        chain = build_chain(bundle, threads=threads, **dict(seg_options or {}))
        if not chain:
            raise ValueError(f"{bundle.root} has no segmenter.onnx (add one with 'hoitg export-segmenter') "
                             "and no external segmenter was given")
    return landmarks, person_model, chain


def _truth(body, bundle, gt: dict):
    """A scene's ground truth in its camera: the human's vertices, the object's, its template and the
    per-vertex contacts."""
    import torch

    from hoitg.core.common.geometry import axis_angle_to_matrix

    with torch.no_grad():
        gv = body(torch.from_numpy(gt["betas"][None].astype(np.float32)),
                  torch.from_numpy(axis_angle_to_matrix(gt["pose"])[None].astype(np.float32)))["vertices"][0]
    gv = gv.numpy().astype(np.float64) + gt["pelvis_cam"]
    tmpl = bundle.catalog.objects[int(gt["object_id"])]
    go = tmpl.vertices @ gt["object_rotation"].T + gt["object_translation"]
    return gv, go, tmpl, np.unpackbits(gt["contacts"], count=body.num_vertices).astype(bool)


def adds_parts(tmpl_v, r_pred, rel_pred, gt_v, rel_err):
    """-> the ADD-S (m) of the answer (the template at ``r_pred``, ``rel_pred``: relative to the pelvis) against
    the true object ``gt_v`` (relative to the true pelvis), and the same with the answer's offset from the pelvis
    corrected by ``rel_err`` (answer minus truth) along the camera's z axis only (its depth made the truth's),
    and wholly (the truth's offset: what the rotation alone leaves): where the misses come from."""
    v = tmpl_v @ np.asarray(r_pred, np.float64).T + rel_pred
    e = np.asarray(rel_err, np.float64)
    return adds_m(v, gt_v), adds_m(v - [0.0, 0.0, e[2]], gt_v), adds_m(v - e, gt_v)


def adds_m(pred: np.ndarray, gt: np.ndarray) -> float:
    """ADD-S (BOP): the mean distance of each predicted object point to the nearest ground-truth one (blind to
    the object's symmetries), in metres."""
    from scipy.spatial import cKDTree

    return float(cKDTree(gt).query(pred)[0].mean())


def object_diameter(v: np.ndarray) -> float:
    """The largest distance between two of the template's points (its hull's vertices)."""
    from scipy.spatial import ConvexHull

    try:
        h = v[ConvexHull(v).vertices]
    except Exception:
        h = v
    return float(np.linalg.norm(h[:, None] - h[None], axis=-1).max())


def score_files(pred: Path, gt: Path, contact_on: str = "vertices") -> dict:
    """Score any method's predictions (arrays in npz files) with the same code."""
    p, g = np.load(pred, allow_pickle=True), np.load(gt, allow_pickle=True)
    for k in ("human_vertices", "object_vertices"):
        if k not in p.files or k not in g.files:
            raise ValueError(f"both files need {k!r} (pred has {p.files}, gt has {g.files})")
    faces_h = (g if "human_faces" in g.files else p)["human_faces"]
    src = g if "object_faces" in g.files else p
    faces_o = src["object_faces"]
    n = len(g["human_vertices"])
    if len(p["human_vertices"]) != n:
        raise ValueError(f"pred has {len(p['human_vertices'])} samples, gt has {n}")
    rows = []
    for i in range(n):
        fo = faces_o[i] if faces_o.dtype == object or faces_o.ndim == 3 else faces_o
        rows.append(score_one(np.asarray(p["human_vertices"][i], np.float64), np.asarray(g["human_vertices"][i], np.float64),
                              faces_h, np.asarray(p["object_vertices"][i], np.float64),
                              np.asarray(g["object_vertices"][i], np.float64), np.asarray(fo),
                              g["contacts"][i] if "contacts" in g.files else None, seed=i, contact_on=contact_on))
    return dict(aggregate(rows), contact_on=contact_on)


def evaluate_arguments(p) -> None:
    """``hoitg evaluate``'s flags (hoitg/cli.py lists the command)."""
    from hoitg.core.fit.refine import MODES as REFINE_MODES
    from hoitg.core.common.cli_args import seg_args
    from hoitg.model.training.starts import STARTS

    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--export", help="a bundle, run with onnxruntime")
    g.add_argument("--checkpoint", help="a training checkpoint, run with torch (with --config/--body)")
    p.add_argument("--data", help="a 'hoitg synth' folder")
    p.add_argument("--photos", help="instead of --data: a folder of real-photo cases (photo.jpg, human_mask.png, "
                   "object_mask.png, case.json; the layout of docs/SERVICE.md, 'Evaluate on photos'), scored from "
                   "the answer alone: mesh-vs-mask IoU, touching parts' distance, penetration, box-only mask IoU")
    p.add_argument("--pictures", help="with --photos: write each case's picture (outlines over the photo, side view) here")
    p.add_argument("--config", default="lite", help="with --checkpoint: the network configuration (lite or paper)")
    p.add_argument("--body", default="anny", choices=["anny", "smplh"], help="with --checkpoint: the body model")
    p.add_argument("--smplh-dir", help="with --body smplh (required): folder holding SMPLH_NEUTRAL.pkl/.npz")
    p.add_argument("--contact-on", default="vertices", choices=["vertices", "surface"],
                   help="contact to the predicted object's vertices (the reference's protocol) or to 6000 "
                        "samples of its surface (for coarse object meshes)")
    p.add_argument("--refine", default="none", choices=list(REFINE_MODES),
                   help="with --export: fit each answer to the masks used, as the service does (default none: "
                        "the network's answer); silhouette_iou_* report the agreement either way")
    p.add_argument("--camera", default="virtual", choices=["virtual", "scene"],
                   help="the answer's camera: the crop's virtual one, or the scene's own intrinsics (K), which "
                        "adds pelvis_error_cm, object_translation_error_abs_cm and object_adds_abs_cm / "
                        "object_adds_abs_recall (ADD-S in the photo's camera, not relative to the pelvis)")
    p.add_argument("--landmarks", default="auto", choices=["auto", "person", "simulated", "none"],
                   help="the 2D landmarks for the human and pose fits and for landmark_error_px: auto (the person "
                        "model's where the refinement uses landmarks, as the service), person (run it always), simulated (the scene's "
                        "ground-truth joints, 2D with 2 px and 3D with 2 cm noise, 20%% dropped), none (default: %(default)s); "
                        "wherever landmarks are sought, person_found and person_landmark_error_px (mean and _median) "
                        "score them against the scene's true 2D joints")
    p.add_argument("--start", default="network", choices=list(STARTS),
                   help="with --refine: start the refinement from the network's object pose, or from a wrong one "
                        "(a random rotation, the translation moved 30 cm, seeded per scene or photo case: how well the "
                        "object fit recovers; with --photos, for each case's masks-given request; "
                        "object_adds_recall says in how many scenes the object ends correct by ADD-S < 10%% of "
                        "its diameter; object_adds_recall_true_depth and _true_offset, in how many it would with "
                        "its depth, or its whole offset, relative to the pelvis the truth's: where misses come from; "
                        "object_adds_recall_start, the pose the fits started from; object_adds_recall_by_chosen, by "
                        "the object fit's chosen candidate (network, search), the scenes, the recall and the start's; "
                        "contact_assumed_*: the parts the object fit held to the object, their true distance to the "
                        "true object (median cm) and in how many scenes they touch it, within 5 cm)")
    p.add_argument("--baseline", choices=["mean"], help="score the bundle's mean human mesh and object pose instead")
    p.add_argument("--masks", default="gt", choices=["gt", "predicted", "none"],
                   help="ground-truth masks, the segmenter's (the bundle's or --segmenter), or none; with --export "
                        "the image goes the service's way (crop from the masks used, whole image without)")
    p.add_argument("--limit", type=int, help="only the first N samples")
    p.add_argument("--threads", type=int, default=0, help="threads for torch / onnxruntime (0: all cores)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    seg_args(p)


def evaluate_cli(args) -> int:
    from hoitg.core.masks.segment import seg_options

    if args.photos:
        from hoitg.model.training.photos import evaluate_photos, print_table

        if not args.export:
            raise SystemExit("error: --photos needs --export (a bundle)")
        res = evaluate_photos(Path(args.photos), Path(args.export), refine=args.refine, threads=args.threads,
                              pictures=Path(args.pictures) if args.pictures else None, start=args.start)
        print(json.dumps(res, indent=2)) if args.json else print_table(res)
        return 0
    if not args.data:
        raise SystemExit("error: evaluate needs --data (synthetic scenes) or --photos (real-photo cases)")

    res = evaluate(Path(args.data), Path(args.export) if args.export else None,
                   Path(args.checkpoint) if args.checkpoint else None, args.config, args.body, args.baseline,
                   args.masks, args.limit, threads=args.threads, seg_options=seg_options(args),
                   smplh_dir=Path(args.smplh_dir) if args.smplh_dir else None, contact_on=args.contact_on,
                   refine=args.refine, landmarks=args.landmarks, camera=args.camera, start=args.start)
    print(json.dumps(res, indent=2) if args.json else "\n".join(f"{k}: {v}" for k, v in res.items()))
    return 0


def score_arguments(p) -> None:
    """``hoitg score``'s flags (hoitg/cli.py lists the command)."""
    p.add_argument("--pred", required=True, help="npz: human_vertices [N,V,3], object_vertices [N,Vo,3]")
    p.add_argument("--gt", required=True, help="npz: the same, with human_faces, object_faces, contacts [N,V]")
    p.add_argument("--contact-on", default="vertices", choices=["vertices", "surface"],
                   help="contact to the predicted object's vertices (the reference's protocol) or to its surface")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")


def score_cli(args) -> int:
    res = score_files(Path(args.pred), Path(args.gt), args.contact_on)
    print(json.dumps(res, indent=2) if args.json else "\n".join(f"{k}: {v}" for k, v in res.items()))
    return 0
