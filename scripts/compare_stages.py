"""Score the two human meshes and objects a checkpoint makes: the init stage's (body model on the
RotationNet's pose and shape; the ObjectRegressor's pose) and the encoder's refined ones, with the
evaluation's own ``score_one`` (CD after one similarity Procrustes of the concatenated meshes).

    python scripts/compare_stages.py CKPT [--data runs/synth_test] [--every 2] [--threads 2]

Checkpoints of either encoder form (``refine_residual`` recorded in the checkpoint) are read.
Prints one JSON object of means (docs/TRAINING.md, "Why a third run").
"""
import argparse
import json

import numpy as np
import torch
from torch.utils.data import DataLoader

from hoitg.model.body import load_body_model
from hoitg.model.data import SynthDataset, targets_from_batch
from hoitg.model.evaluate import rotation_error_deg, score_one
from hoitg.model.export import load_checkpoint_into
from hoitg.model.network import build_network
from hoitg.model.train import pa_vertex_error

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("checkpoint")
ap.add_argument("--data", default="runs/synth_test")
ap.add_argument("--every", type=int, default=2, help="score every k-th sample")
ap.add_argument("--config", default="lite")
ap.add_argument("--threads", type=int, default=2)
args = ap.parse_args()
torch.set_num_threads(args.threads)
state = torch.load(args.checkpoint, map_location="cpu", weights_only=False).get("state", {})
body = load_body_model("anny")
net = build_network(args.config, "anny", refine_residual=bool(state.get("refine_residual", False))).eval()
load_checkpoint_into(net, args.checkpoint)
ds = SynthDataset(args.data, list(range(0, len(SynthDataset(args.data)), args.every)), num_vertices=body.num_vertices)
faces = body.faces.numpy()
res = {}
for b in DataLoader(ds, batch_size=8):
    t = targets_from_batch(body, b)
    with torch.no_grad():
        out = net(b["image"], b["object_id"], b["object_keypoints"], b["object_adjacency"])
    pa = {k: pa_vertex_error(out[v], t["vertices"]) for k, v in (("init", "init_vertices"), ("refined", "human_vertices"))}
    for k in range(len(b["index"])):
        o = ds.catalog.objects[int(b["object_id"][k])]
        gt_r = t["object_rotation"][k].numpy()
        gt_o = o.vertices @ gt_r.T + t["object_translation"][k].numpy()
        gv = t["vertices"][k].numpy().astype(np.float64)
        stages = {"init": ("init_vertices", "object_rotation_init", "object_translation_init"),
                  "refined": ("human_vertices", "object_rotation", "object_translation")}
        for stage, (kv, kr, kt) in stages.items():
            r = out[kr][k].numpy()
            po = o.vertices @ r.T + out[kt][k].numpy()
            s = score_one(out[kv][k].numpy().astype(np.float64), gv, faces, po, gt_o, o.faces, seed=int(b["index"][k]))
            row = {"cd_human_cm": s["cd_human_cm"], "cd_object_cm": s["cd_object_cm"],
                   "pa_mpvpe_mm": float(pa[stage][k]) * 1000, "object_rotation_error_deg": rotation_error_deg(r, gt_r)}
            for key, v in row.items():
                res.setdefault(stage, {}).setdefault(key, []).append(v)
print(json.dumps({"checkpoint": args.checkpoint, "step": state.get("step"), "refine_residual": net.cfg.refine_residual,
                  "samples": len(ds), **{st: {k: round(float(np.mean(v)), 2) for k, v in d.items()}
                                         for st, d in res.items()}}, indent=1))
