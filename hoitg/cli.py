"""The ``hoitg`` command line: one entry point, one sub-command per job.

Every command is one row of :data:`COMMANDS`: its name, the module that holds its code, and there
the function that runs it and the one that declares its flags (``<name>_arguments(parser)``, next
to the code that reads them). Only the chosen command's module is imported, so ``hoitg --help``
is instant and the serving install (no torch) runs ``objects``, ``info --export``, ``serve``,
``batch`` and ``predict``; a torch command there says which extra to install.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys
from dataclasses import dataclass

from hoitg import __version__


@dataclass(frozen=True)
class Command:
    name: str
    module: str  # where the command's code lives
    run: str  # its function of the parsed arguments -> exit code
    arguments: str  # its function that adds its flags to a parser
    help: str
    description: str | None = None

    def function(self, attr: str):
        return getattr(importlib.import_module(self.module), getattr(self, attr))


def _objects(args) -> int:
    from hoitg.core.bundle.catalog import load_catalog

    cat = load_catalog(args.catalog)
    rows = [{"id": i, "name": o.name, "keypoints": int(len(o.keypoints)), "vertices": int(len(o.vertices)),
             "faces": int(len(o.faces)), "extents_m": [round(e, 4) for e in o.extents]}
            for i, o in enumerate(cat.objects)]
    if args.json:
        print(json.dumps({"catalog": str(cat.root), "objects": rows}, indent=2))
    else:
        print(f"catalog: {cat.root}")
        print(f"{'id':>3}  {'name':<18}{'kps':>4}{'verts':>7}  extents (m)")
        for r in rows:
            print(f"{r['id']:>3}  {r['name']:<18}{r['keypoints']:>4}{r['vertices']:>7}  "
                  + " x ".join(f"{e:.2f}" for e in r["extents_m"]))
    return 0


def objects_arguments(p) -> None:
    """``hoitg objects``'s flags (hoitg/cli.py lists the command)."""
    p.add_argument("--catalog", help="a folder with _info.json (default: the shipped procedural catalog)")
    p.add_argument("--json", action="store_true", help="print JSON")


def _info(args) -> int:
    if args.export:
        from hoitg.core.bundle.bundle import Bundle, describe_bundle

        out = describe_bundle(Bundle.load(args.export))
    elif args.checkpoint:
        from hoitg.model.checkpoint import describe_checkpoint

        out = describe_checkpoint(args.checkpoint)
    else:
        from hoitg.model.network.hoi_tg import describe

        out = describe(args.config, args.body, args.smplh_dir)
    print(json.dumps(out, indent=2) if args.json else "\n".join(f"{k}: {v}" for k, v in out.items()))
    return 0


def info_arguments(p) -> None:
    """``hoitg info``'s flags (hoitg/cli.py lists the command)."""
    from hoitg.core.common.cli_args import model_args

    model_args(p)
    p.add_argument("--export", help="a bundle folder: print its configuration, body (arrays' SHA-256), catalog, "
                   "preprocessing, precision and provenance instead (no torch needed)")
    p.add_argument("--checkpoint", help="a training checkpoint: print the run's configuration (TrainConfig), step, "
                   "best validation error, body and catalog hashes")
    p.add_argument("--json", action="store_true", help="print JSON")


COMMANDS = [
    Command("objects", "hoitg.cli", "_objects", "objects_arguments",
            "list the object catalog (names, ids, keypoints, sizes)"),
    Command("info", "hoitg.cli", "_info", "info_arguments",
            "parameter counts, token counts and GMACs of a configuration, what a bundle was made from "
            "(--export), or how a checkpoint was trained (--checkpoint)"),
    Command("export", "hoitg.model.export.export", "export_cli", "export_arguments",
            "export a network to an ONNX bundle (model.onnx + manifest.json + assets)"),
    Command("export-probe", "hoitg.model.export.probe_set", "export_probe_cli", "export_probe_arguments",
            "add a probe set (crops of synthetic scenes) to a bundle: what 'serve --runtime auto' "
            "measures each runtime's deviation on"),
    Command("bench", "hoitg.model.export.bench", "bench_cli", "bench_arguments",
            "time the network on every available runtime"),
    Command("synth", "hoitg.model.data.synth", "synth_cli", "synth_arguments",
            "render synthetic human-object scenes with ground truth (Anny + catalog)"),
    Command("behave", "hoitg.model.data.annotations", "behave_cli", "behave_arguments",
            "convert a BEHAVE copy into training samples (the 'hoitg synth' format)",
            description="Read BEHAVE's release layout (sequences/, calibs/, split.json; masks "
            "k*.person_mask.jpg / k*.obj_rend_mask.jpg; SMPL-H and object fits) and write "
            "samples that 'hoitg train' and 'hoitg evaluate' read (docs/DATA.md)."),
    Command("intercap", "hoitg.model.data.annotations", "intercap_cli", "intercap_arguments",
            "convert InterCap (CONTHO-style annotation file) into training samples",
            description="Read a CONTHO-style COCO annotation file (data/base_data/annotations/"
            "intercap_{train,test}.json: images with cam_param, annotations with smpl_param "
            "and obj_param) and its photos (color/<n>.jpg, masks mask/<n>_human.png and "
            "mask/<n>_object.png) and write 'hoitg synth'-format samples (docs/DATA.md)."),
    Command("train", "hoitg.model.training.train", "train_cli", "train_arguments",
            "train a configuration on a synthetic data folder"),
    Command("train-segmenter", "hoitg.model.training.segmenter", "train_cli", "train_arguments",
            "train the bundled segmenter (photo + object -> human/object masks)",
            description="Train the small U-Net segmenter on a 'hoitg synth' folder for a time budget "
            "(or --max-steps); writes OUT/segmenter.pt, log.csv, summary.json (mask IoU "
            "on --val-data). Add it to a bundle with 'hoitg export-segmenter'."),
    Command("export-segmenter", "hoitg.model.training.segmenter", "export_cli", "export_arguments",
            "add a trained segmenter to an export bundle (segmenter.onnx)"),
    Command("evaluate", "hoitg.model.training.evaluate", "evaluate_cli", "evaluate_arguments",
            "the paper's metrics (CD human/object, contact P/R) on a data folder"),
    Command("score", "hoitg.model.training.evaluate", "score_cli", "score_arguments",
            "score any method's predictions (npz) against ground truth (npz)"),
    Command("bench-service", "hoitg.service.bench", "bench_service_cli", "bench_service_arguments",
            "end-to-end latency and throughput of the service vs the bare ORT call"),
    Command("batch", "hoitg.service.batch", "batch_cli", "batch_arguments",
            "reconstruct a folder (demo layout) or a manifest of images",
            description="Outputs OUT/<name>.json, OUT/<name>.glb and OUT/summary.json. Re-runs skip "
            "images whose outputs exist (--overwrite redoes them). Exit code 1 if any image "
            "failed, 2 if --strict refused the batch. Ray: --ray for a local Ray, --ray "
            "ADDRESS (e.g. ray://head:10001 or auto) for a cluster."),
    Command("predict", "hoitg.service.batch", "predict_cli", "predict_arguments",
            "one image: JSON, GLB and an overlay PNG of both meshes on the photo"),
    Command("import-official", "hoitg.model.export.import_official", "import_cli", "import_arguments",
            "import the released HOI-TG BEHAVE checkpoint into a bundle",
            description="Maps every tensor of the reference layout onto the paper configuration "
            "(shapes asserted, never-called layers dropped and listed) and writes a normal "
            "bundle. The files are yours, under their licences; nothing is downloaded."),
    Command("serve", "hoitg.service.app", "serve_cli", "serve_arguments",
            "start the HTTP service on an export bundle"),
]


class HelpFormatter(argparse.HelpFormatter):
    """Each flag's default once: argparse's "(default: X)" is added only where the help text does not already
    say its default, and never for a default of None or False (nothing to show)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "%(default)" in text or "default" in text.lower() or action.default in (None, False, argparse.SUPPRESS):
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text + " (default: %(default)s)"
        return text


def build_parser(command: str | None = None, every: bool = False) -> argparse.ArgumentParser:
    """The parser with every command listed; the flags of ``command`` (or, with ``every``, of all:
    that imports every command's module) added from its own module."""
    ap = argparse.ArgumentParser(
        prog="hoitg",
        description="HOI-TG: 3D human-object interaction from one image. Train, export to ONNX, serve.",
        epilog="Run 'hoitg COMMAND --help' for the options of each command.")
    ap.add_argument("--version", action="version", version=f"hoitg {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    for c in COMMANDS:
        p = sub.add_parser(c.name, help=c.help, description=c.description or c.help,
                           formatter_class=HelpFormatter)  # every --help shows each default once
        p.set_defaults(spec=c)
        if every or c.name == command:
            c.function("arguments")(p)
    return ap


TRAIN_ONLY = ("torch", "onnx", "onnxscript", "smplx", "fast_simplification", "rtree", "skimage", "tflite")


def _missing_extra(command: str, e: ModuleNotFoundError) -> int | None:
    if (e.name or "").split(".")[0] not in TRAIN_ONLY:
        return None
    print(f"hoitg {command}: needs {e.name}, which the base install (serving) leaves out: install the "
          "train extra with  pip install torch==2.13.0 && pip install -e '.[train]'", file=sys.stderr)
    return 2


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    try:
        ap = build_parser(command)
        args = ap.parse_args(argv)
        if not getattr(args, "spec", None):
            ap.print_help()
            return 2
        return int(args.spec.function("run")(args) or 0)
    except ModuleNotFoundError as e:
        code = _missing_extra(command, e)
        if code is None:
            raise
        return code
    except (FileNotFoundError, ValueError, KeyError, ConnectionError) as e:
        print(f"hoitg {command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
