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
from hoitg.model.data.dataset import SynthDataset, list_samples, targets_from_batch
from hoitg.model.training.evaluate import score_pelvis_relative
from hoitg.model.checkpoint import read_torch_file
from hoitg.model.export.export import load_checkpoint_into
from hoitg.model.network.hoi_tg import build_network
from hoitg.model.training.train import pa_vertex_error

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("checkpoint")
ap.add_argument("--data", default="runs/synth_test")
ap.add_argument("--every", type=int, default=2, help="score every k-th sample")
ap.add_argument("--config", default="lite")
ap.add_argument("--threads", type=int, default=2)
args = ap.parse_args()
torch.set_num_threads(args.threads)
state = read_torch_file(args.checkpoint).get("state", {})
body = load_body_model("anny")
net = build_network(args.config, "anny", refine_residual=bool(state.get("refine_residual", False))).eval()
load_checkpoint_into(net, args.checkpoint)
ds = SynthDataset(args.data, list(range(0, len(list_samples(args.data)), args.every)), num_vertices=body.num_vertices)
faces = body.faces.numpy()
stages = {"init": ("init_vertices", "object_rotation_init", "object_translation_init"),
          "refined": ("human_vertices", "object_rotation", "object_translation")}
keys = ("cd_human_cm", "cd_object_cm", "object_rotation_error_deg")
res = {}
for b in DataLoader(ds, batch_size=8):
    t = targets_from_batch(body, b)
    with torch.no_grad():
        out = net(b["image"], b["object_id"], b["object_keypoints"], b["object_adjacency"])
    gv = t["vertices"].numpy().astype(np.float64)
    gt_r, gt_t = t["object_rotation"].numpy(), t["object_translation"].numpy()
    for stage, (kv, kr, kt) in stages.items():
        pa = pa_vertex_error(out[kv], t["vertices"]).numpy() * 1000
        for k in range(len(b["index"])):
            s = score_pelvis_relative(ds.catalog.objects[int(b["object_id"][k])], out[kv][k].numpy(), out[kr][k].numpy(),
                                      out[kt][k].numpy(), gv[k], gt_r[k], gt_t[k], faces, seed=int(b["index"][k]))
            for key, v in {**{x: s[x] for x in keys}, "pa_mpvpe_mm": float(pa[k])}.items():
                res.setdefault(stage, {}).setdefault(key, []).append(v)
print(json.dumps({"checkpoint": args.checkpoint, "step": state.get("step"), "refine_residual": net.cfg.refine_residual,
                  "samples": len(ds), **{st: {k: round(float(np.mean(v)), 2) for k, v in d.items()}
                                         for st, d in res.items()}}, indent=1))
