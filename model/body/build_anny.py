"""Convert the Anny body model (PyPI ``anny``) into the compact LBS data we ship.

Run once (``python -m hoitg.model.body.build_anny``); serving and tests only read the
result, ``hoitg/data/body/anny_lbs.npz``, and never instantiate Anny (its first start
builds a cache for minutes). Needs the ``[anny]`` extra.

What it does:
1. samples random phenotypes (gender, age, muscle, weight, height, proportions,
   uniform in [0, 1]) and fits a 10-coefficient PCA basis to the rest vertices and
   the rest heads of the 52 mapped bones (``joints.ANNY_BONE_FOR_JOINT``);
2. merges the skinning weights of the 104 Anny bones into the 52 SMPL-H-like joints
   (an unmapped bone moves rigidly with its nearest mapped ancestor: exact whenever
   Anny poses it with the identity);
3. builds the 21 keypoint regressors (Anny's COCO regressors, finger-tip vertices);
4. rotates everything into the camera frame (x right, y down, z forward, the body
   facing the camera) and measures, on held-out phenotypes and random poses, the
   mean vertex error of the linear model against Anny itself (the rest pose of
   Anny is used as the zero pose; reference orientations are switched off, so that
   a pose delta is a world-axis rotation about the bone head as in SMPL).
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from hoitg import DATA_DIR
from hoitg.model.body.joints import (
    ANNY_BONE_FOR_JOINT, ANNY_KEYPOINT_SOURCE, KEYPOINT_NAMES, SMPLH_JOINT_NAMES, SMPLH_PARENTS,
)

log = logging.getLogger("hoitg.build_anny")
# Anny: x = body's left, y = body's back, z = up. Camera: x right, y down, z forward,
# body facing the camera (its front towards -z): x_cam = x, y_cam = -z, z_cam = y.
ANNY_TO_CAMERA = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


def _load_anny():
    import anny

    model = anny.Anny(pose_parameterization="local-ref")
    model.reference_bone_orientations = None  # zero pose = rest pose, deltas in world axes
    return model


def _rest(model, phenotypes: torch.Tensor):
    _, ph, lc, fa = model.get_tensor_inputs(None, phenotypes, None, None)
    out = model.get_rest_model(model._get_phenotype_blendshape_coefficients(ph, lc, fa))
    return out["rest_vertices"], out["rest_bone_heads"]


def _joint_heads(heads: torch.Tensor, labels: list[str]) -> torch.Tensor:
    cols = []
    for name in SMPLH_JOINT_NAMES:
        bone = ANNY_BONE_FOR_JOINT[name]
        if "*" in bone:
            idx = [labels.index(bone.replace("*", str(n))) for n in range(1, 6)]
            cols.append(heads[:, idx].mean(1))
        else:
            cols.append(heads[:, labels.index(bone)])
    return torch.stack(cols, 1)


def _bone_to_joint(model) -> np.ndarray:
    """For each of Anny's bones, the index of the SMPL-H joint that it moves with."""
    labels = list(model.bone_labels)
    parents = list(model.bone_parents)
    direct = {}
    for j, name in enumerate(SMPLH_JOINT_NAMES):
        bone = ANNY_BONE_FOR_JOINT[name]
        if "*" not in bone:
            direct[labels.index(bone)] = j
    out = np.zeros(len(labels), dtype=np.int64)
    for b, label in enumerate(labels):
        if label.startswith("toe"):
            out[b] = SMPLH_JOINT_NAMES.index("left_foot" if label.endswith(".L") else "right_foot")
            continue
        k = b
        while k not in direct:
            k = parents[k]
        out[b] = direct[k]
    return out


def _keypoint_regressor(model, rest_vertices: torch.Tensor) -> np.ndarray:
    import anny

    labels = list(model.bone_labels)
    coco_names = [s.split(":")[1] for s in ANNY_KEYPOINT_SOURCE.values() if s.startswith("coco:")]
    coco = anny.KeypointsRegressor.coco(model, labels=coco_names)
    coco_w = dict(zip(coco_names, coco.regression_weights.detach().cpu().numpy()))
    _, heads = _rest(model, torch.full((1, 6), 0.5, dtype=model.dtype))
    heads = heads[0].numpy()
    v = rest_vertices[0].numpy()
    weights = model.vertex_bone_weights.numpy()
    indices = model.vertex_bone_indices.numpy()
    reg = np.zeros((len(KEYPOINT_NAMES), v.shape[0]))
    for k, name in enumerate(KEYPOINT_NAMES):
        kind, src = ANNY_KEYPOINT_SOURCE[name].split(":")
        if kind == "coco":
            reg[k] = coco_w[src]
        else:
            b = labels.index(src)
            w_b = (weights * (indices == b)).sum(1)
            cand = np.nonzero(w_b > 0.5)[0]
            far = cand[np.argmax(np.linalg.norm(v[cand] - heads[b], axis=1))]
            reg[k, far] = 1.0
    return reg


def build(out: Path, n_fit: int = 600, n_test: int = 40, seed: int = 0) -> dict:
    t0 = time.time()
    model = _load_anny()
    log.info("Anny loaded in %.1f s: %d vertices, %d bones", time.time() - t0,
             model.template_vertices.shape[0], model.bone_count)
    labels = list(model.bone_labels)
    gen = torch.Generator().manual_seed(seed)
    # 1. PCA shape basis over vertices and joint heads together (so joints stay linear in betas).
    v_template, j_template, shapedirs, j_shapedirs, explained = _shape_basis(model, labels, gen, n_fit)
    n_v = v_template.shape[0]

    # 2. Skinning weights merged onto the 52 joints.
    b2j = _bone_to_joint(model)
    w = model.vertex_bone_weights.numpy()
    idx = model.vertex_bone_indices.numpy()
    lbs_weights = np.zeros((n_v, 52))
    np.add.at(lbs_weights, (np.repeat(np.arange(n_v), idx.shape[1]), b2j[idx].ravel()), w.ravel())
    lbs_weights /= lbs_weights.sum(1, keepdims=True)

    # 3. Keypoints.
    kp_reg = _keypoint_regressor(model, torch.from_numpy(v_template[None]))

    c = ANNY_TO_CAMERA
    data = dict(
        v_template=(v_template @ c.T).astype(np.float32),
        shapedirs=np.einsum("ij,vjk->vik", c, shapedirs).astype(np.float32),
        j_template=(j_template @ c.T).astype(np.float32),
        j_shapedirs=np.einsum("ij,vjk->vik", c, j_shapedirs).astype(np.float32),
        parents=np.array(SMPLH_PARENTS, dtype=np.int64),
        lbs_weights=lbs_weights.astype(np.float32),
        keypoint_regressor=kp_reg.astype(np.float32),
        faces=model.get_triangular_faces().numpy().astype(np.int32),
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **data)

    # 4. Fidelity against Anny itself on held-out phenotypes and random poses.
    rest_err_mm, pose_err_mm = _fidelity(model, out, labels, gen, shapedirs, v_template, n_test, seed)
    report = {
        "anny_version": __import__("anny").__version__,
        "vertices": int(n_v), "faces": int(data["faces"].shape[0]), "joints": 52,
        "shape_coefficients": 10, "fit_phenotypes": n_fit, "test_phenotypes": n_test,
        "pca_variance_explained": explained,
        "rest_mean_vertex_error_mm": float(np.mean(rest_err_mm)),
        "posed_mean_vertex_error_mm": float(np.mean(pose_err_mm)),
        "posed_max_mean_vertex_error_mm": float(np.max(pose_err_mm)),
        "pose_sampling": "axis-angle N(0, 0.35 rad) per joint on 49 joints (root and feet at zero)",
        "seed": seed, "build_seconds": time.time() - t0,
    }
    out.with_suffix(".json").write_text(json.dumps(report, indent=2))
    log.info("report: %s", report)
    return report


def _shape_basis(model, labels, gen, n_fit: int):
    """Anny's rest shapes of ``n_fit`` random phenotypes -> (v_template, j_template, shapedirs [V, 3, 10],
    j_shapedirs [52, 3, 10], the variance the 10 components explain), Anny's axes: a PCA over the vertices and
    the joint heads together, so the joints stay linear in the betas (betas ~ N(0, 1))."""
    verts, joints = [], []
    for chunk in torch.rand(n_fit, 6, generator=gen, dtype=model.dtype).split(50):
        with torch.no_grad():
            v, h = _rest(model, chunk)
        verts.append(v)
        joints.append(_joint_heads(h, labels))
    verts, joints = torch.cat(verts).numpy(), torch.cat(joints).numpy()
    n_v = verts.shape[1]
    x = np.concatenate([verts.reshape(n_fit, -1), joints.reshape(n_fit, -1)], 1)
    mean = x.mean(0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    std = s[:10] / np.sqrt(n_fit - 1)
    basis = vt[:10] * std[:, None]  # betas ~ N(0, 1)
    explained = float((s[:10] ** 2).sum() / (s ** 2).sum())
    return (mean[: n_v * 3].reshape(n_v, 3), mean[n_v * 3:].reshape(52, 3),
            basis[:, : n_v * 3].reshape(10, n_v, 3).transpose(1, 2, 0),
            basis[:, n_v * 3:].reshape(10, 52, 3).transpose(1, 2, 0), explained)


def _fidelity(model, out: Path, labels, gen, shapedirs, v_template, n_test: int, seed: int):
    """The written body against Anny itself on ``n_test`` held-out phenotypes, each in a random pose ->
    (rest mean vertex errors, posed mean vertex errors), mm."""
    from hoitg.model.body.lbs import LBSBodyModel
    from hoitg.core.common.geometry import axis_angle_to_matrix

    c = ANNY_TO_CAMERA
    body = LBSBodyModel.from_npz(out, name="anny").double()
    test_ph = torch.rand(n_test, 6, generator=gen, dtype=model.dtype)
    with torch.no_grad():
        rest_v, rest_h = _rest(model, test_ph)
    rest_v_cam = rest_v.numpy() @ c.T
    # best betas for each held-out body: least squares on the basis
    a = shapedirs.reshape(-1, 10)
    betas = np.linalg.lstsq(a, (rest_v.numpy() - v_template).reshape(n_test, -1).T, rcond=None)[0].T
    rest_err_mm = []
    pose_err_mm = []
    rng = np.random.default_rng(seed)
    foot = [SMPLH_JOINT_NAMES.index("left_foot"), SMPLH_JOINT_NAMES.index("right_foot")]
    for i in range(n_test):
        pose_aa = rng.normal(0, 0.35, size=(52, 3))
        pose_aa[0] = 0
        pose_aa[foot] = 0  # Anny's toes pivot on their own heads, ours on one foot joint
        rot_cam = axis_angle_to_matrix(pose_aa)
        with torch.no_grad():
            ours0 = body(torch.from_numpy(betas[i:i + 1]), torch.eye(3, dtype=torch.float64)[None, None].expand(1, 52, 3, 3), pelvis_relative=False)
            ours = body(torch.from_numpy(betas[i:i + 1]), torch.from_numpy(rot_cam[None]), pelvis_relative=False)
        rest_err_mm.append(np.linalg.norm(ours0["vertices"][0].numpy() - rest_v_cam[i], axis=1).mean() * 1000)
        # the same pose in Anny: world-axis deltas, Anny's axes
        delta = np.tile(np.eye(4), (model.bone_count, 1, 1))
        for j, name in enumerate(SMPLH_JOINT_NAMES):
            bone = ANNY_BONE_FOR_JOINT[name]
            if "*" in bone:
                continue
            delta[labels.index(bone), :3, :3] = c.T @ rot_cam[j] @ c
        with torch.no_grad():
            ref = model(pose_parameters=torch.from_numpy(delta[None]), phenotype_kwargs=test_ph[i:i + 1])
        ref_v = ref["vertices"][0].numpy() @ c.T
        ours_v = ours["vertices"][0].numpy()
        # Anny's root carries a translation of its own; compare up to it
        off = (ref_v - ours_v).mean(0)
        pose_err_mm.append(np.linalg.norm(ref_v - ours_v - off, axis=1).mean() * 1000)
    return rest_err_mm, pose_err_mm


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=DATA_DIR / "body" / "anny_lbs.npz")
    ap.add_argument("--n-fit", type=int, default=600, help="phenotypes sampled for the PCA basis")
    ap.add_argument("--n-test", type=int, default=40, help="held-out phenotypes (with random poses) for the report")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    build(args.out, args.n_fit, args.n_test, args.seed)


if __name__ == "__main__":
    main()
