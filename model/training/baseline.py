"""The mean baseline (``hoitg evaluate --baseline mean``, ``hoitg export --baseline-data``): the training
data's mean pelvis-relative human mesh and each object's mean pose; and the ground-truth meshes of a batch
that it and ``evaluate`` read."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def gt_meshes(body, batch):
    """A batch's ground truth: human vertices, object R and T (float64 arrays, pelvis-relative)."""
    from hoitg.model.data.dataset import targets_from_batch

    t = targets_from_batch(body, batch)
    kps_r, kps_t = t["object_rotation"].numpy(), t["object_translation"].numpy()
    return t["vertices"].numpy().astype(np.float64), kps_r.astype(np.float64), kps_t.astype(np.float64)


def mean_baseline(data: Path, body_name: str = "anny", limit: int | None = None, body=None) -> dict:
    """Mean pelvis-relative human mesh and per-object mean pose (R projected to SO(3))."""
    from torch.utils.data import DataLoader

    from hoitg.model.body import load_body_model
    from hoitg.model.data.dataset import SynthDataset, list_samples

    body = body if body is not None else load_body_model(body_name, real=True)
    n = len(list_samples(data))
    ds = SynthDataset(data, list(range(min(n, limit))) if limit else None, num_vertices=body.num_vertices)
    n_obj = len(ds.catalog)
    v_sum = np.zeros((body.num_vertices, 3))
    r_sum, t_sum, count = np.zeros((n_obj, 3, 3)), np.zeros((n_obj, 3)), np.zeros(n_obj)
    total = 0
    for batch in DataLoader(ds, batch_size=32, num_workers=0):
        gt_v, gt_r, gt_t = gt_meshes(body, batch)
        v_sum += gt_v.sum(0)
        total += len(gt_v)
        for b, i in enumerate(batch["object_id"].numpy()):
            r_sum[i] += gt_r[b]
            t_sum[i] += gt_t[b]
            count[i] += 1
    all_r, all_t = r_sum.sum(0) / max(total, 1), t_sum.sum(0) / max(total, 1)
    rots, trans = [], []
    for i in range(n_obj):
        m = r_sum[i] / count[i] if count[i] else all_r
        u, _, vt = np.linalg.svd(m)
        d = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
        rots.append(u @ d @ vt)
        trans.append(t_sum[i] / count[i] if count[i] else all_t)
    return {"human_vertices": (v_sum / max(total, 1)).astype(np.float32), "object_rotation": np.array(rots, np.float32),
            "object_translation": np.array(trans, np.float32), "samples": np.int64(total)}
