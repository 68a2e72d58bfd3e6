"""``hoitg import-official``: the released HOI-TG BEHAVE checkpoint -> an export bundle.

Like nanoGPT's ``from_pretrained``: walk both state dicts, map every tensor of the
reference layout (``shared/reference/hoitg_reference_state_dict.json``) onto the
``paper`` configuration through one table (``KEY_MAP``), assert every shape, and fail
naming the key when anything is missing, extra or mis-shaped. Dropped and listed: the
layers the reference builds but never calls (each encoder layer's ``linear`` and
``norm1``, each graph block's ``skip_conv``) and BatchNorm's ``num_batches_tracked``
counters. The SMPL-H buffers such a file may also hold (``smplh_layer.*``) are the
user's SMPL-H arrays and are not taken from it: the body comes from ``--smplh-dir``.

The user's files (never shipped): SMPL-H (``--smplh-dir``), and the reference's
``data/base_data`` (``--base-data``): ``human_models/smpl_downsampling.npz`` (METRO's A, U,
D), ``human_models/smpl_upsampling.npz`` (dense 1723x431 and 6890x1723),
``graph/smpl_431_adjmat_{indices,values,size}.pt`` (the 431 adjacency, used as stored)
and ``object_models/behave/_info.json`` with its meshes (its ``graph`` entries are the
object adjacencies).
"""
from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import numpy as np
import torch
from hoitg.model.checkpoint import read_torch_file

log = logging.getLogger("hoitg.import")

# reference prefix -> our prefix, first match wins; the rest of the key is identical
KEY_MAP = [
    ("hand4whole.backbone.", "init_stage.backbone."),
    ("hand4whole.hand_roi_net.", "init_stage.hand_roi_net."),
    ("hand4whole.body_position_net.", "init_stage.body_position_net."),
    ("hand4whole.box_net.", "init_stage.box_net."),
    ("hand4whole.hand_position_net.", "init_stage.hand_position_net."),
    ("hand4whole.hand_rotation_net.", "init_stage.hand_rotation_net."),
    ("hand4whole.body_rotation_net.", "init_stage.body_rotation_net."),
    ("objregressor.", "init_stage.objregressor."),
    ("tgformer.", "tgformer."),
]
NEVER_CALLED = re.compile(r"^tgformer\.(Transformer_layer\d+\.\d+\.(linear|norm1)\.|o?graphResBlock\d+\.\d+\.skip_conv\.)")
USER_ARRAYS = ("smplh_layer.",)
# our buffers that come from the base data, not from the checkpoint
FROM_BASE_DATA = ("body.", "down_1723.", "down_431.", "up_1723.", "up_full.", "human_adjacency")


class CheckpointImportError(ValueError):
    """The checkpoint or a base-data file does not fit (the message names it)."""


def to_reference_key(ours: str) -> str:
    for ref, our in KEY_MAP:
        if ours.startswith(our):
            return ref + ours[len(our):]
    raise KeyError(ours)


def read_checkpoint(path: Path) -> dict:
    ck = read_torch_file(path, "checkpoint", CheckpointImportError)
    if isinstance(ck, dict):
        for k in ("model_state_dict", "network", "state_dict", "model"):
            if k in ck and isinstance(ck[k], dict):
                ck = ck[k]
                break
    if not isinstance(ck, dict) or not all(torch.is_tensor(v) for v in ck.values()):
        raise CheckpointImportError(f"checkpoint {path}: expected a state dict (or a dict holding 'model_state_dict')")
    return {(k[len("module."):] if k.startswith("module.") else k): v for k, v in ck.items()}


def map_state_dict(net, ref: dict) -> tuple[dict, dict]:
    """Reference tensors -> our state dict (every key and shape asserted); also the report."""
    ours = {k: v for k, v in net.state_dict().items() if not k.startswith(FROM_BASE_DATA)}
    mapped, used = {}, set()
    for k, v in ours.items():
        if k.endswith("num_batches_tracked"):
            mapped[k] = v  # counters: not needed to run, not taken
            continue
        rk = to_reference_key(k)
        if rk not in ref:
            raise CheckpointImportError(f"checkpoint lacks {rk!r} (for {k}, shape {tuple(v.shape)})")
        if tuple(ref[rk].shape) != tuple(v.shape):
            raise CheckpointImportError(f"checkpoint tensor {rk!r} has shape {tuple(ref[rk].shape)}, "
                               f"the paper network needs {tuple(v.shape)}")
        mapped[k] = ref[rk].to(v.dtype)
        used.add(rk)
    dropped = {"never_called": [], "batchnorm_counters": [], "user_smplh_arrays": []}
    unexpected = []
    for rk in ref:
        if rk in used:
            continue
        if NEVER_CALLED.match(rk):
            dropped["never_called"].append(rk)
        elif rk.endswith("num_batches_tracked"):
            dropped["batchnorm_counters"].append(rk)
        elif rk.startswith(USER_ARRAYS):
            dropped["user_smplh_arrays"].append(rk)
        else:
            unexpected.append(rk)
    if unexpected:
        raise CheckpointImportError(f"checkpoint has {len(unexpected)} tensors the reference layout does not: "
                           f"{unexpected[:5]}{' ...' if len(unexpected) > 5 else ''}")
    return mapped, {k: len(v) for k, v in dropped.items()} | {"mapped": len(used), "dropped_keys": dropped}


def _need(path: Path, what: str) -> Path:
    if not path.is_file():
        raise CheckpointImportError(f"{path} not found: {what}")
    return path


def load_base_data(base: Path):
    """The reference's base data -> (MeshHierarchy, catalog folder)."""
    from hoitg.model.network.mesh_hierarchy import MeshHierarchy, SparseRows, read_metro

    base = Path(base)
    hm = base / "human_models"
    down_p = _need(hm / "smpl_downsampling.npz", "the reference's human_models/smpl_downsampling.npz (METRO's A, U, D)")
    up_p = _need(hm / "smpl_upsampling.npz", "the reference's human_models/smpl_upsampling.npz (dense up-sampling)")
    dmats = read_metro(down_p, ("D",), CheckpointImportError)["D"]
    if [m.shape for m in dmats[:2]] != [(1723, 6890), (431, 1723)]:
        raise CheckpointImportError(f"{down_p}: D has shapes {[m.shape for m in dmats[:2]]}, expected 1723x6890 and 431x1723")
    try:
        u = np.load(up_p, allow_pickle=True)
        by_shape = {np.asarray(u[k]).shape: np.asarray(u[k]) for k in u.files}
        u1, u2 = by_shape[(1723, 431)], by_shape[(6890, 1723)]
    except KeyError:
        raise CheckpointImportError(f"{up_p}: needs a 1723x431 and a 6890x1723 array")
    except Exception as e:
        raise CheckpointImportError(f"{up_p}: unreadable ({e})") from e
    g = base / "graph"
    parts = {}
    for name in ("indices", "values", "size"):
        p = _need(g / f"smpl_431_adjmat_{name}.pt", "the reference's graph/smpl_431_adjmat_*.pt (431-vertex adjacency)")
        parts[name] = read_torch_file(p, "the reference's graph file", CheckpointImportError)
    size = tuple(int(s) for s in torch.as_tensor(parts["size"]).tolist())
    if size != (431, 431):
        raise CheckpointImportError(f"{g / 'smpl_431_adjmat_size.pt'}: size {size}, expected (431, 431)")
    adj = torch.sparse_coo_tensor(torch.as_tensor(parts["indices"]), torch.as_tensor(parts["values"]), size)
    hier = MeshHierarchy([SparseRows.from_dense(dmats[0]), SparseRows.from_dense(dmats[1])],
                         [SparseRows.from_dense(u2), SparseRows.from_dense(u1)],
                         adj.to_dense().numpy().astype(np.float32), [None, None, None])
    catalog = base / "object_models" / "behave"
    _need(catalog / "_info.json", "the reference's object_models/behave/_info.json")
    return hier, catalog


def import_official(checkpoint: Path, smplh_dir: Path, base_data: Path, out: Path, precision: str = "fp32",
                    check_parity: bool = True) -> dict:
    from hoitg.core.bundle.bundle import sha256_file
    from hoitg.core.bundle.catalog import load_catalog
    from hoitg.model.body import load_body_model
    from hoitg.model.export.export import write_bundle
    from hoitg.model.network.hoi_tg import HOITG, get_config

    ref = read_checkpoint(Path(checkpoint))
    hier, catalog_dir = load_base_data(Path(base_data))
    catalog = load_catalog(catalog_dir)
    body = load_body_model("smplh", smplh_dir)
    cfg = get_config("paper", num_objects=len(catalog))
    net = HOITG(cfg, body, hier).eval()
    mapped, report = map_state_dict(net, ref)
    missing, unexpected = net.load_state_dict(mapped, strict=False)
    missing = [k for k in missing if not k.startswith(FROM_BASE_DATA)]
    assert not missing and not unexpected, (missing, unexpected)
    log.info("mapped %d tensors; dropped %d never-called, %d counters, %d SMPL-H arrays", report["mapped"],
             report["never_called"], report["batchnorm_counters"], report["user_smplh_arrays"])
    base = Path(base_data)
    files = ["human_models/smpl_downsampling.npz", "human_models/smpl_upsampling.npz",
             "graph/smpl_431_adjmat_indices.pt", "graph/smpl_431_adjmat_values.pt", "graph/smpl_431_adjmat_size.pt",
             "object_models/behave/_info.json"]
    provenance = {"trained": True, "source": "official HOI-TG BEHAVE checkpoint", "data": "BEHAVE",
                  "checkpoint": Path(checkpoint).name, "checkpoint_sha256": sha256_file(Path(checkpoint)),
                  "base_data": {f: sha256_file(base / f) for f in files},
                  "import": {k: v for k, v in report.items() if k != "dropped_keys"}}
    manifest = write_bundle(net, Path(out), precision, catalog_dir, provenance, check_parity=check_parity,
                            name=Path(out).name)
    return {"bundle": str(out), "report": report, "export": manifest["export"]}


def import_arguments(p) -> None:
    """``hoitg import-official``'s flags (hoitg/cli.py lists the command)."""
    p.add_argument("--checkpoint", required=True, help="the released .pth.tar (model_state_dict inside, or bare)")
    p.add_argument("--smplh-dir", required=True, help="folder of SMPLH_NEUTRAL.pkl/.npz (or its parent)")
    p.add_argument("--base-data", required=True, help="the reference's data/base_data folder")
    p.add_argument("--out", required=True, help="bundle folder to write")
    p.add_argument("--precision", default="fp32", choices=["fp32", "fp16", "int8"], help="the bundle's weights")
    p.add_argument("--no-parity", action="store_true", help="skip the ONNX-vs-torch parity check after the export")


def import_cli(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    res = import_official(Path(args.checkpoint), Path(args.smplh_dir), Path(args.base_data), Path(args.out),
                          args.precision, not args.no_parity)
    from hoitg.model.export.export import add_probe_set

    rep = {k: v for k, v in res["report"].items() if k != "dropped_keys"}
    probe = add_probe_set(Path(args.out))
    print(json.dumps({"bundle": res["bundle"], "import": rep, "export": res["export"], "probe": probe}, indent=2))
    return 0
