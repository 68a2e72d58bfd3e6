"""The bundled segmenter: photo + requested object -> human mask and object mask.

Architecture: a small U-Net (plain 3x3 conv/BN/ReLU, four stride-2 stages of 16-128
channels, skip connections) on the whole photo letterboxed to 192x192, with the object
id as a learned embedding applied by FiLM (per-channel scale and shift) at the bottleneck
and the first decoder stage, so that it segments the object that was asked for. Why:
plain 3x3 convolutions are what onnxruntime's CPU kernels run fastest, the skips keep the
edges that the 512 crop and the mask channels need, and at 0.33 GMAC it costs ~10 ms
next to the HOI network's ~200 ms (docs/BENCHMARKS.md). Trained on the synthetic scenes
with BCE + Dice, flip/zoom/shift/colour augmentations.

``hoitg train-segmenter`` trains it, ``hoitg export-segmenter`` adds it to a bundle as
``segmenter.onnx`` with a manifest entry, ``hoitg evaluate --masks predicted`` uses it.
"""
from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hoitg.core.masks.segment import letterbox
from hoitg.core.runtime.onnx_session import open_session
from hoitg.model.checkpoint import read_torch_file

log = logging.getLogger("hoitg.segmenter")

INPUT_SIZE = 192
WIDTHS = (16, 32, 64, 96, 128)


def conv_bn(cin, cout, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class Segmenter(nn.Module):
    """``person_input``: a fourth input channel holds the person's mask when it is known (the person
    model's, or the user's; zeros when not), so that the object is found next to that person."""

    def __init__(self, num_objects: int = 20, widths=WIDTHS, embed: int = 32, person_input: bool = False):
        super().__init__()
        w = widths
        self.person_input = person_input
        self.stem = nn.Sequential(conv_bn(4 if person_input else 3, w[0], 2), conv_bn(w[0], w[0]))  # 1/2
        self.down = nn.ModuleList([nn.Sequential(conv_bn(w[i], w[i + 1], 2), conv_bn(w[i + 1], w[i + 1]))
                                   for i in range(len(w) - 1)])  # 1/4 .. 1/32
        self.embed = nn.Embedding(num_objects, embed)
        self.film = nn.ModuleList([nn.Linear(embed, 2 * w[-1]), nn.Linear(embed, 2 * w[-2])])
        self.up = nn.ModuleList([conv_bn(w[i + 1] + w[i], w[i]) for i in reversed(range(len(w) - 1))])
        self.head = nn.Conv2d(w[0], 2, 1)

    @staticmethod
    def _film(x, lin, e):
        g, b = lin(e).chunk(2, -1)
        return x * (1 + g[..., None, None]) + b[..., None, None]

    def forward(self, image, object_id, human_mask=None):
        e = self.embed(object_id)
        if self.person_input:
            if human_mask is None:
                human_mask = torch.zeros_like(image[:, :1])
            image = torch.cat([image, human_mask], 1)
        feats = [self.stem(image)]
        for d in self.down:
            feats.append(d(feats[-1]))
        x = self._film(feats[-1], self.film[0], e)
        for k, up in enumerate(self.up):
            skip = feats[-2 - k]
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = up(torch.cat([x, skip], 1))
            if k == 0:
                x = self._film(x, self.film[1], e)
        x = self.head(x)
        return F.interpolate(x, size=image.shape[-2:], mode="bilinear", align_corners=False)


# -- data ---------------------------------------------------------------------------------

def build_cache(folder: Path, size: int = INPUT_SIZE, limit: int | None = None) -> dict:
    """A ``hoitg synth`` folder -> letterboxed uint8 arrays (images, masks, object ids), cached
    next to the data as ``seg_cache_<size>.npz``."""
    from tqdm import tqdm

    from hoitg.model.data.dataset import list_samples

    folder = Path(folder)
    files = list_samples(folder)[:limit]
    cache = folder / f"seg_cache_{size}_{len(files)}.npz"
    if cache.is_file():
        return dict(np.load(cache))
    imgs = np.zeros((len(files), size, size, 3), np.uint8)
    masks = np.zeros((len(files), 2, size, size), np.uint8)
    oids = np.zeros(len(files), np.int64)
    for i, f in enumerate(tqdm(files, desc="segmenter cache", unit="img")):
        base = str(f)[:-4]
        img = cv2.cvtColor(cv2.imread(base + ".jpg"), cv2.COLOR_BGR2RGB)
        x, (nh, nw) = letterbox(img, size)
        imgs[i] = (x.transpose(1, 2, 0) * 255 + 0.5).astype(np.uint8)
        for k, suffix in enumerate(("_human.png", "_object.png")):
            m = cv2.imread(base + suffix, cv2.IMREAD_GRAYSCALE)
            masks[i, k, :nh, :nw] = cv2.resize(m, (nw, nh), interpolation=cv2.INTER_AREA) >= 128
        oids[i] = int(np.load(f)["object_id"])
    out = {"images": imgs, "masks": masks, "object_ids": oids}
    np.savez(cache, **out)
    return out


def augment_batch(x: torch.Tensor, m: torch.Tensor, gen: torch.Generator):
    """Flip, zoom 1-1.6x with a shift, colour scaling, on a batch (float image, float masks)."""
    b = x.shape[0]
    flip = torch.rand(b, generator=gen) < 0.5
    x = torch.where(flip[:, None, None, None], x.flip(-1), x)
    m = torch.where(flip[:, None, None, None], m.flip(-1), m)
    zoom = 1 + 0.6 * torch.rand(b, generator=gen) * (torch.rand(b, generator=gen) < 0.6)
    shift = (torch.rand(b, 2, generator=gen) * 2 - 1) * (1 - 1 / zoom)[:, None]
    theta = torch.zeros(b, 2, 3)
    theta[:, 0, 0] = theta[:, 1, 1] = 1 / zoom
    theta[:, :, 2] = shift
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    x = F.grid_sample(x, grid, align_corners=False)
    m = F.grid_sample(m, grid, align_corners=False)
    x = (x * (0.75 + 0.5 * torch.rand(b, 3, 1, 1, generator=gen))).clamp(0, 1)
    return x, (m > 0.5).float()


def person_hint(m: torch.Tensor, gen: torch.Generator, drop: float = 0.2) -> torch.Tensor:
    """The true person masks [B,1,S,S] made to look like a person model's: grown or shrunk a few
    pixels, edges blurred and re-thresholded, shifted; some dropped (zeros: person unknown)."""
    b = m.shape[0]
    out = []
    for k in range(b):
        x = m[k:k + 1]
        r = int(torch.randint(-3, 4, (1,), generator=gen))
        if r > 0:
            x = F.max_pool2d(x, 2 * r + 1, 1, r)
        elif r < 0:
            x = 1 - F.max_pool2d(1 - x, -2 * r + 1, 1, -r)
        if torch.rand(1, generator=gen) < 0.5:
            x = (F.avg_pool2d(x, 5, 1, 2) > torch.rand(1, generator=gen) * 0.6 + 0.2).float()
        dx, dy = (int(v) for v in torch.randint(-3, 4, (2,), generator=gen))
        x = torch.roll(x, (dy, dx), (2, 3))
        if torch.rand(1, generator=gen) < drop:
            x = torch.zeros_like(x)
        out.append(x)
    return torch.cat(out)


def seg_loss(logits, target):
    bce = F.binary_cross_entropy_with_logits(logits, target)
    p = torch.sigmoid(logits)
    inter = (p * target).sum((2, 3))
    dice = 1 - (2 * inter + 1) / (p.sum((2, 3)) + target.sum((2, 3)) + 1)
    return bce + dice.mean()


def iou(pred: np.ndarray, gt: np.ndarray) -> float:
    union = np.logical_or(pred, gt).sum()
    return float(np.logical_and(pred, gt).sum() / union) if union else 1.0


@torch.no_grad()
def predict_cached(net, data: dict, batch: int = 32, person: np.ndarray | None = None) -> np.ndarray:
    """Masks of cached samples; ``person`` [N,S,S] the person masks given to a person-input net
    (default: the true ones)."""
    net.eval()
    outs = []
    for s in range(0, len(data["images"]), batch):
        x = torch.from_numpy(data["images"][s:s + batch]).permute(0, 3, 1, 2).float() / 255
        hm = None
        if net.person_input:
            src = person if person is not None else data["masks"][:, 0]
            hm = torch.from_numpy(src[s:s + batch].astype(np.float32))[:, None]
        outs.append((net(x, torch.from_numpy(data["object_ids"][s:s + batch]), hm) > 0).numpy())
    net.train()
    return np.concatenate(outs)


def mean_ious(pred: np.ndarray, masks: np.ndarray) -> dict:
    h = [iou(p[0], g[0]) for p, g in zip(pred, masks.astype(bool))]
    o = [iou(p[1], g[1]) for p, g in zip(pred, masks.astype(bool))]
    return {"iou_human": float(np.mean(h)), "iou_object": float(np.mean(o))}


def train_segmenter(data: Path, out: Path, minutes: float = 20.0, batch_size: int = 16, lr: float = 2e-3,
                    max_steps: int | None = None, val_data: Path | None = None, threads: int = 0, seed: int = 0,
                    val_every: int = 200, progress: bool = True, person_input: bool = True,
                    init: Path | None = None) -> dict:
    """``data``: one ``hoitg synth`` folder or several (their samples are pooled); ``init``: start from
    this segmenter checkpoint's weights (a fine-tune) instead of from scratch."""
    from tqdm import tqdm

    from hoitg.core.bundle.catalog import load_catalog

    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    folders = [Path(f) for f in (data if isinstance(data, (list, tuple)) else [data])]
    parts = [build_cache(f) for f in folders]
    d = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    val = build_cache(val_data, limit=200) if val_data else None
    n = len(d["images"])
    net = Segmenter(len(load_catalog().names), person_input=person_input).train()
    if init:
        ck = read_torch_file(init, "segmenter checkpoint")
        if bool(ck.get("person_input", False)) != person_input:
            raise ValueError(f"{init} was trained with person_input={ck.get('person_input', False)}")
        net.load_state_dict(ck["model"])
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    # the step budget is unknown when training for a time budget: cosine over an estimate, refined as we go
    planned = max_steps or 10 ** 9
    warmup = 50 if max_steps is None else max(1, min(50, max_steps // 5))
    gen = torch.Generator().manual_seed(seed)
    t0 = time.time()
    step, history = 0, []
    bar = tqdm(total=max_steps, desc="segmenter", unit="step", disable=not progress)
    while True:
        elapsed = time.time() - t0
        if max_steps is None and step > 10:
            planned = int(step * minutes * 60 / elapsed)
        frac = min(1.0, step / max(1, planned))
        for g in opt.param_groups:
            g["lr"] = lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * frac))) * min(1.0, (step + 1) / warmup)
        idx = torch.randint(0, n, (batch_size,), generator=gen).numpy()
        x = torch.from_numpy(d["images"][idx]).permute(0, 3, 1, 2).float() / 255
        m = torch.from_numpy(d["masks"][idx]).float()
        x, m = augment_batch(x, m, gen)
        hint = person_hint(m[:, :1], gen) if net.person_input else None
        loss = seg_loss(net(x, torch.from_numpy(d["object_ids"][idx]), hint), m)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        bar.update(1)
        bar.set_postfix(loss=f"{loss.item():.3f}")
        row = {"step": step, "seconds": round(time.time() - t0, 1), "loss": round(loss.item(), 4)}
        if val is not None and step % val_every == 0:
            row.update(mean_ious(predict_cached(net, val), val["masks"]))
            log.info("step %d: %s", step, row)
        history.append(row)
        if (max_steps and step >= max_steps) or (max_steps is None and time.time() - t0 > minutes * 60):
            break
    bar.close()
    summary = {"steps": step, "minutes": round((time.time() - t0) / 60, 1), "train_samples": n,
               "input_size": INPUT_SIZE, "batch_size": batch_size, "person_input": net.person_input,
               "data": [str(f) for f in folders], "init": str(init) if init else None}
    if val is not None:
        summary.update(mean_ious(predict_cached(net, val), val["masks"]))
        summary["val_data"] = str(val_data)
    torch.save({"model": net.state_dict(), "num_objects": net.embed.num_embeddings, "person_input": net.person_input,
                "summary": summary}, out / "segmenter.pt")
    with open(out / "log.csv", "w") as fh:
        keys = ["step", "seconds", "loss", "iou_human", "iou_object"]
        fh.write(",".join(keys) + "\n")
        for r in history:
            fh.write(",".join(str(r.get(k, "")) for k in keys) + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def load_segmenter(path: Path) -> Segmenter:
    ck = read_torch_file(path, "segmenter checkpoint")
    net = Segmenter(ck["num_objects"], person_input=bool(ck.get("person_input", False)))
    net.load_state_dict(ck["model"])
    return net.eval()


def export_segmenter(checkpoint: Path, bundle_dir: Path) -> dict:
    """Write ``segmenter.onnx`` into an export bundle and re-write its manifest (checked against
    torch: max logit difference recorded)."""
    from hoitg.core.bundle.bundle import Bundle, write_manifest

    bundle_dir = Path(bundle_dir)
    bundle = Bundle.load(bundle_dir)
    net = load_segmenter(checkpoint)
    if net.embed.num_embeddings != len(bundle.catalog.names):
        raise ValueError(f"the segmenter knows {net.embed.num_embeddings} objects, the bundle's catalog "
                         f"{len(bundle.catalog.names)}: train it on data of this catalog")
    path = bundle_dir / "segmenter.onnx"
    x = torch.rand(1, 3, INPUT_SIZE, INPUT_SIZE)
    oid = torch.zeros(1, dtype=torch.long)
    hm = (torch.rand(1, 1, INPUT_SIZE, INPUT_SIZE) > 0.5).float()
    args, names = ((x, oid, hm), ["image", "object_id", "human_mask"]) if net.person_input else ((x, oid), ["image", "object_id"])
    torch.onnx.export(net, args, str(path), input_names=names, output_names=["logits"],
                      dynamic_axes={**{n: {0: "B"} for n in names}, "logits": {0: "B"}},
                      opset_version=17, dynamo=False)
    sess = open_session(path)
    with torch.no_grad():
        ref = net(*args).numpy()
    got = sess.run(None, {n: a.numpy() for n, a in zip(names, args)})[0]
    ck = read_torch_file(checkpoint, "segmenter checkpoint")
    manifest = dict(bundle.manifest)
    manifest.setdefault("extras", {})["segmenter"] = "segmenter.onnx"
    manifest["segmenter"] = {"input_size": INPUT_SIZE, "letterbox": "top-left, zero padding", "channels": "rgb/255",
                             "outputs": {"logits": ["B", 2, INPUT_SIZE, INPUT_SIZE]}, "classes": ["human", "object"],
                             "parity_max_abs_logit": float(np.abs(ref - got).max()),
                             "person_mask_input": bool(net.person_input),
                             "training": ck.get("summary", {})}
    manifest.pop("files", None)
    write_manifest(bundle_dir, manifest)
    return manifest["segmenter"]


def train_arguments(p) -> None:
    """``hoitg train-segmenter``'s flags (hoitg/cli.py lists the command)."""
    p.add_argument("--data", required=True, nargs="+", help="one or more 'hoitg synth' folders (pooled)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--val-data", help="a held-out 'hoitg synth' folder: mask IoU on its first 200 samples")
    p.add_argument("--init", help="fine-tune from this segmenter.pt instead of starting from scratch")
    p.add_argument("--minutes", type=float, default=20.0, help="training time budget (cosine schedule over it)")
    p.add_argument("--max-steps", type=int, help="a step budget instead of --minutes")
    p.add_argument("--batch-size", type=int, default=16, help="crops per step")
    p.add_argument("--lr", type=float, default=2e-3, help="AdamW learning rate")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: all cores)")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--no-person-input", action="store_true",
                   help="the earlier 3-channel segmenter (by default the person's mask is a fourth input channel, "
                        "perturbed in training like a person model's)")


def train_cli(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    s = train_segmenter([Path(d) for d in args.data], Path(args.out), args.minutes, args.batch_size, args.lr,
                        args.max_steps, Path(args.val_data) if args.val_data else None, args.threads, args.seed,
                        person_input=not getattr(args, "no_person_input", False),
                        init=Path(args.init) if getattr(args, "init", None) else None)
    print(json.dumps(s))
    return 0


def export_arguments(p) -> None:
    """``hoitg export-segmenter``'s flags (hoitg/cli.py lists the command)."""
    p.add_argument("--checkpoint", required=True, help="segmenter.pt from 'hoitg train-segmenter'")
    p.add_argument("--export", required=True, help="the bundle folder; its manifest is re-written")


def export_cli(args) -> int:
    print(json.dumps(export_segmenter(Path(args.checkpoint), Path(args.export)), indent=2))
    return 0
