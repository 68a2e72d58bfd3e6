"""``hoitg train``: the paper's losses and schedule on synthetic (or BEHAVE-like) samples.

Adam (lr 1e-4, betas 0.5/0.999 as the reference), lr x0.1 after 60% of the epochs (the
paper: epoch 30 of 50), the reference's augmentations (scale, shift, rotation, colour),
bf16 autocast where the CPU has bf16 kernels (AVX-512/AMX; on AVX2-only CPUs torch's
bf16 falls back to scalar code, so fp32 is used), checkpoints with optimizer state,
resume, every loss term logged to ``RUN/log.csv``, a progress bar, periodic validation.
"""
from __future__ import annotations

import csv
import json
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from hoitg.core.bundle.catalog import load_catalog
from hoitg.model.body.lbs import body_arrays_sha256, load_body_model
from hoitg.model.data.dataset import SynthDataset, list_samples, targets_from_batch
from hoitg.model.training.losses import HOITGLoss
from hoitg.model.network.hoi_tg import build_network, get_config
from hoitg.model.checkpoint import read_torch_file

log = logging.getLogger("hoitg.train")
VAL_COLUMNS = ("val_mpvpe_mm", "val_object_kp_mm", "val_pa_mpvpe_mm", "val_init_pa_mpvpe_mm")


def bf16_supported() -> bool:
    """bf16 matrix instructions (AVX-512 BF16 or AMX): the CPU flags that ``hoitg bench`` reports."""
    from hoitg.model.export.bench import machine_info

    return any(f in machine_info()["isa"] for f in ("avx512_bf16", "amx_bf16"))


def split_indices(n: int, val_fraction: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    perm = rng.permutation(n)
    n_val = max(1, int(round(n * val_fraction))) if val_fraction > 0 and n > 1 else 0
    return sorted(perm[n_val:].tolist()), sorted(perm[:n_val].tolist())


def save_checkpoint(path: Path, net, opt, sched, state: dict):
    tmp = path.with_suffix(".tmp")
    torch.save({"model": {k: v for k, v in net.state_dict().items() if not k.startswith("body.")},
                "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "state": state,
                "rng": torch.get_rng_state(), "provenance": state.get("provenance", {})}, tmp)
    tmp.replace(path)


def pa_vertex_error(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Mean vertex distance [B] after one similarity Procrustes of each predicted mesh to its
    ground truth (PA-MPVPE, metres)."""
    from hoitg.model.network.geometry import procrustes

    p, g = pred.double(), gt.double()
    s, r, t = procrustes(p, g, scale=True)
    return (s[:, None, None] * p @ r.transpose(1, 2) + t[:, None] - g).norm(dim=-1).mean(1)


@torch.no_grad()
def validate(net, loader, body) -> dict:
    net.eval()
    errs, obj_errs, pa, pa_init = [], [], [], []
    for batch in loader:
        t = targets_from_batch(body, batch)
        out = net(batch["image"], batch["object_id"], batch["object_keypoints"], batch["object_adjacency"])
        errs.append((out["human_vertices"] - t["vertices"]).norm(dim=-1).mean(1))
        pa.append(pa_vertex_error(out["human_vertices"], t["vertices"]))
        pa_init.append(pa_vertex_error(out["init_vertices"], t["vertices"]))
        kps = batch["object_keypoints"]
        gt_o = kps @ t["object_rotation"].transpose(1, 2) + t["object_translation"][:, None]
        pr_o = kps @ out["object_rotation"].transpose(1, 2) + out["object_translation"][:, None]
        obj_errs.append((pr_o - gt_o).norm(dim=-1).mean(1))
    net.train()
    mm = lambda x: float(torch.cat(x).mean() * 1000)  # noqa: E731
    return {"val_mpvpe_mm": mm(errs), "val_object_kp_mm": mm(obj_errs), "val_pa_mpvpe_mm": mm(pa),
            "val_init_pa_mpvpe_mm": mm(pa_init)}


@dataclass
class TrainConfig:
    """Everything a training run is made from: ``hoitg train``'s flags, saved in every checkpoint
    (``state["train_config"]``) and printed by ``hoitg info --checkpoint``."""
    data: Path  # a 'hoitg synth' folder
    out: Path  # run folder: log.csv, last.pt, best.pt, summary.json
    config: str = "lite"  # paper | lite
    body: str = "anny"  # anny | smplh
    smplh_dir: Path | None = None
    catalog_dir: Path | None = None
    epochs: int = 10
    batch_size: int = 16
    lr: float = 1e-4
    val_fraction: float = 0.05
    workers: int = 1
    resume: Path | None = None
    init: Path | None = None
    max_steps: int | None = None
    max_minutes: float | None = None
    ckpt_every: int = 200
    val_every: int = 500
    seed: int = 0
    precision: str = "auto"  # auto | fp32 | bf16
    threads: int = 0
    loss_weights: dict | None = None
    progress: bool = True
    augment: bool = True

    def __post_init__(self):
        for f in ("data", "out", "smplh_dir", "catalog_dir", "resume", "init"):
            v = getattr(self, f)
            if v is not None and not isinstance(v, Path):
                setattr(self, f, Path(v))

    def to_json(self) -> dict:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_args(cls, args) -> "TrainConfig":
        return cls(data=args.data, out=args.out, config=args.config, body=args.body, smplh_dir=args.smplh_dir,
                   catalog_dir=args.catalog, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                   val_fraction=args.val_fraction, workers=args.workers, resume=args.resume, init=args.init,
                   max_steps=args.max_steps, max_minutes=args.max_minutes, ckpt_every=args.ckpt_every,
                   val_every=args.val_every, seed=args.seed, precision=args.precision, threads=args.threads)


def train(cfg: TrainConfig) -> dict:
    """Train ``cfg.config`` on ``cfg.data``; checkpoints and logs in ``cfg.out``; returns the summary."""
    config, body, data, out, epochs, batch_size, lr = cfg.config, cfg.body, cfg.data, cfg.out, cfg.epochs, \
        cfg.batch_size, cfg.lr
    resume, init, max_steps, max_minutes, seed = cfg.resume, cfg.init, cfg.max_steps, cfg.max_minutes, cfg.seed
    ckpt_every, val_every, precision, threads = cfg.ckpt_every, cfg.val_every, cfg.precision, cfg.threads
    smplh_dir, catalog_dir, workers = cfg.smplh_dir, cfg.catalog_dir, cfg.workers
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    if threads:
        torch.set_num_threads(threads)
    body_model = load_body_model(body, smplh_dir, real=True)
    catalog = load_catalog(catalog_dir)
    net = build_network(get_config(config, num_objects=len(catalog)), body_model).train()
    n = len(list_samples(data))
    tr_idx, va_idx = split_indices(n, cfg.val_fraction, seed)
    train_ds = SynthDataset(data, tr_idx, augment=cfg.augment, seed=seed, num_vertices=net.body.num_vertices,
                            catalog_dir=catalog_dir)
    val_ds = SynthDataset(data, va_idx, augment=False, num_vertices=net.body.num_vertices, catalog_dir=catalog_dir)
    loss_fn = HOITGLoss(net, cfg.loss_weights)
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=lr, betas=(0.5, 0.999))
    steps_per_epoch = max(1, len(train_ds) // batch_size)
    total = epochs * steps_per_epoch if max_steps is None else min(max_steps, epochs * steps_per_epoch)
    decay_at = int(0.6 * epochs * steps_per_epoch)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=[decay_at], gamma=0.1)
    state = {"step": 0, "epoch": 0, "best_val_mpvpe_mm": math.inf, "config": config, "body": body,
             "refine_residual": net.cfg.refine_residual,
             "body_sha256": body_arrays_sha256(net.body), "catalog_sha256": catalog.sha256(),
             "provenance": {"data": str(data), "train_samples": len(train_ds), "val_samples": len(val_ds),
                            "batch_size": batch_size, "lr": lr, "epochs": epochs}}
    state = _init_or_resume(net, opt, sched, state, init, resume)
    state["train_config"] = cfg.to_json()  # the run's flags, in every checkpoint it writes
    use_bf16 = precision == "bf16" or (precision == "auto" and bf16_supported())
    log.info("training %s/%s on %d samples (%d val), %d steps/epoch, %s", config, body, len(train_ds), len(val_ds),
             steps_per_epoch, "bf16 autocast" if use_bf16 else "fp32")
    val_loader = DataLoader(val_ds, batch_size=batch_size, num_workers=0)
    csv_log = _CsvLog(out / "log.csv")
    t_start = time.time()
    bar = tqdm(total=total, initial=state["step"], desc="train", unit="step", disable=not cfg.progress)
    done = state["step"] >= total
    while not done:
        train_ds.epoch = state["epoch"]
        g = torch.Generator().manual_seed(seed * 1000 + state["epoch"])
        loader = DataLoader(train_ds, batch_size=batch_size, shuffle=True, drop_last=True, num_workers=workers,
                            generator=g, persistent_workers=False)
        skip = state["step"] - state["epoch"] * steps_per_epoch  # resuming mid-epoch
        for k, batch in enumerate(loader):
            if k < skip:
                continue
            terms = _step(net, loss_fn, opt, sched, batch, use_bf16)
            state["step"] += 1
            row = {"step": state["step"], "epoch": state["epoch"], "lr": opt.param_groups[0]["lr"],
                   "seconds": round(time.time() - t_start, 1), **{k2: round(float(v), 5) for k2, v in terms.items()}}
            if (state["step"] % val_every == 0 or state["step"] == total) and len(val_ds):
                row.update(_validate_and_keep_best(net, val_loader, state, out, opt, sched))
            csv_log.write(row)
            bar.update(1)
            bar.set_postfix(loss=f"{row['total']:.3f}")
            if state["step"] % ckpt_every == 0:
                save_checkpoint(out / "last.pt", net, opt, sched, state)
            out_of_time = max_minutes is not None and (time.time() - t_start) / 60 > max_minutes
            if state["step"] >= total or out_of_time:
                done = True
                break
        else:
            state["epoch"] += 1
    bar.close()
    save_checkpoint(out / "last.pt", net, opt, sched, state)
    csv_log.close()
    summary = {"steps": state["step"], "epochs": state["epoch"], "best_val_mpvpe_mm": state["best_val_mpvpe_mm"],
               "minutes": round((time.time() - t_start) / 60, 1), "precision": "bf16" if use_bf16 else "fp32"}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _validate_and_keep_best(net, val_loader, state: dict, out: Path, opt, sched) -> dict:
    """The validation's columns; best.pt written where its MPVPE is the run's best so far."""
    row = validate(net, val_loader, net.body)
    if row["val_mpvpe_mm"] < state["best_val_mpvpe_mm"]:
        state["best_val_mpvpe_mm"] = row["val_mpvpe_mm"]
        save_checkpoint(out / "best.pt", net, opt, sched, state)
    log.info("step %d: val MPVPE %.1f mm, object keypoints %.1f mm, PA-MPVPE %.1f mm (init stage %.1f mm)",
             state["step"], row["val_mpvpe_mm"], row["val_object_kp_mm"], row["val_pa_mpvpe_mm"],
             row["val_init_pa_mpvpe_mm"])
    return row


def _init_or_resume(net, opt, sched, state: dict, init, resume) -> dict:
    """``--init``: another run's weights (a new optimizer and schedule; its provenance kept); ``--resume``: a
    run's own checkpoint, optimizer, schedule, state and random generator -> the state to go on with."""
    if init and not resume:
        ck = read_torch_file(init, "--init checkpoint")
        net.load_state_dict(ck["model"], strict=False)
        prev = ck.get("state", {})
        state["provenance"]["init"] = {"checkpoint": str(init), "steps": prev.get("step"),
                                       "earlier": prev.get("provenance", {}).get("init")}
        log.info("initialised from the weights of %s (%s steps); new optimizer and schedule", init, prev.get("step"))
        if net.cfg.refine_residual and not prev.get("refine_residual", False):
            # its encoder outputs absolute coordinates: restart the last linear at zero, so the
            # refined meshes begin as the init stage's and the rest of the encoder is kept
            net.tgformer.zero_output()
            state["provenance"]["init"]["encoder_head_reset"] = True
            log.info("%s was trained without the residual refinement: its encoder's last linear starts at zero", init)
    if resume:
        ck = read_torch_file(resume, "--resume checkpoint")
        net.load_state_dict(ck["model"], strict=False)
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        state = ck["state"]
        torch.set_rng_state(ck["rng"])
        log.info("resumed from %s at step %d", resume, state["step"])
    return state


def _step(net, loss_fn, opt, sched, batch, use_bf16: bool) -> dict:
    """One optimisation step on ``batch`` (bf16 autocast where asked; gradients clipped at 5) -> the loss terms."""
    t = targets_from_batch(net.body, batch)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=use_bf16):
        res = net(batch["image"], batch["object_id"], batch["object_keypoints"], batch["object_adjacency"])
    res = {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in res.items()}
    terms = loss_fn(res, t)
    opt.zero_grad(set_to_none=True)
    terms["total"].backward()
    torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
    opt.step()
    sched.step()
    return terms


class _CsvLog:
    """log.csv, a row a step: the columns of the first row and the validation's (a resumed run keeps the
    columns its log already has), flushed after every row."""

    def __init__(self, path: Path):
        self.path, self.fh, self.writer = path, None, None

    def write(self, row: dict) -> None:
        if self.writer is None:
            fields = [k for k in row if k not in VAL_COLUMNS] + list(VAL_COLUMNS)
            new = not self.path.exists()
            if not new:  # resuming: keep the columns the log already has
                with open(self.path, newline="") as old_fh:
                    fields = next(csv.reader(old_fh), fields)
            self.fh = open(self.path, "a", newline="")
            self.writer = csv.DictWriter(self.fh, fieldnames=fields, extrasaction="ignore")
            if new:
                self.writer.writeheader()
        self.writer.writerow(row)
        self.fh.flush()

    def close(self) -> None:
        if self.fh is not None:
            self.fh.close()


def train_arguments(p) -> None:
    """``hoitg train``'s flags (hoitg/cli.py lists the command)."""
    p.add_argument("--config", default="lite", help="paper or lite (default lite)")
    p.add_argument("--body", default="anny", choices=["anny", "smplh"], help="body model: anny (shipped) or smplh (--smplh-dir)")
    p.add_argument("--smplh-dir", help="with --body smplh (required): folder holding SMPLH_NEUTRAL.pkl/.npz")
    p.add_argument("--catalog", help="object templates (_info.json folder): BEHAVE's or InterCap's for converted "
                   "data (default: the shipped procedural catalog)")
    p.add_argument("--data", required=True, help="a 'hoitg synth' folder")
    p.add_argument("--out", required=True, help="run folder: log.csv, last.pt, best.pt, summary.json")
    p.add_argument("--epochs", type=int, default=10, help="passes over the data (--max-steps stops earlier)")
    p.add_argument("--batch-size", type=int, default=16, help="samples per step")
    p.add_argument("--lr", type=float, default=1e-4, help="AdamW learning rate")
    p.add_argument("--val-fraction", type=float, default=0.05, help="held-out share of the folder for validation")
    p.add_argument("--workers", type=int, default=1, help="data-loading processes")
    p.add_argument("--resume", help="a checkpoint (last.pt) to continue from, optimizer state included")
    p.add_argument("--init", help="start from the weights of this checkpoint (fine-tune) with a new optimizer and "
                   "schedule; ignored with --resume")
    p.add_argument("--max-steps", type=int, help="stop after this many steps (default: the epochs' count)")
    p.add_argument("--max-minutes", type=float, help="stop (with a checkpoint) after this long")
    p.add_argument("--ckpt-every", type=int, default=200, help="write RUN/last.pt every N steps")
    p.add_argument("--val-every", type=int, default=500, help="validate every N steps (with --val-data)")
    p.add_argument("--seed", type=int, default=0, help="random seed (initialisation, shuffling, augmentation)")
    p.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"],
                   help="auto: bf16 autocast where the CPU has bf16 kernels, else fp32")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: all cores)")


def train_cli(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    print(json.dumps(train(TrainConfig.from_args(args))))
    return 0
