"""A bundle's probe set: a few real network inputs stored in the bundle (``probe/``).

The service measures every candidate runtime at start-up against onnxruntime fp32 and keeps the
fastest within the tolerance (``hoitg.core.runtime.runtime``). Blurred-noise photos, the fallback, are
no test of precision: on them the first mixed-precision split deviated 0.74 mm, on crops of
synthetic scenes 2.9 mm. So a bundle carries crops of ``hoitg synth`` scenes made through the
service's own preprocessing (the bundle's crop size and box expansion), with procedural backdrops
only (no third-party photo ends up in a shipped file): each crop's RGB as a
JPEG, its two masks as one PNG (red: the person, green: the object), its object's name in the
manifest's ``probe`` entry. ``hoitg export`` and ``hoitg import-official`` write one;
``hoitg export-probe`` adds one to an existing bundle. About 80 KB a crop.
"""
from __future__ import annotations

import json
import logging
import tempfile
from pathlib import Path

import cv2
import numpy as np

log = logging.getLogger("hoitg.probe")
PROBE_SCENES, PROBE_SEED = 4, 7


def write_probe_set(export: Path, scenes: int = PROBE_SCENES, seed: int = PROBE_SEED) -> dict:
    """Render ``scenes`` synthetic scenes, crop them as the service does, store them in the bundle
    (replacing any probe set it had) and re-seal its manifest. -> the manifest's ``probe`` entry."""
    import shutil

    from hoitg.core.bundle.bundle import Bundle, write_manifest
    from hoitg.core.crop.crop import prepare
    from hoitg.model.data.appearance import procedural_backdrops
    from hoitg.model.data.dataset import SynthDataset
    from hoitg.model.data.synth import synthesize

    export = Path(export)
    bundle = Bundle.load(export)
    out = export / "probe"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    crops = []
    with tempfile.TemporaryDirectory(prefix="hoitg-probe-") as tmp, procedural_backdrops():
        synthesize(scenes, Path(tmp), seed=seed, workers=1)  # in this process: no photo in a shipped file
        ds = SynthDataset(Path(tmp))
        for i in range(len(ds)):
            img, hm, om, gt = ds.load_raw(i)
            name = ds.catalog.names[int(gt["object_id"])]
            if name not in bundle.catalog.names:  # a bundle with another catalog: its own objects only
                continue
            crop = prepare(img, hm, om, pre=bundle.preprocessing).crop
            rgb = np.round(crop[:3].transpose(1, 2, 0) * 255).astype(np.uint8)
            masks = np.zeros(rgb.shape, np.uint8)
            masks[..., 2], masks[..., 1] = crop[3] * 255, crop[4] * 255  # BGR: red the person, green the object
            cv2.imwrite(str(out / f"{i}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
            cv2.imwrite(str(out / f"{i}_masks.png"), masks)
            crops.append({"image": f"probe/{i}.jpg", "masks": f"probe/{i}_masks.png", "object": name})
    if not crops:
        raise ValueError(f"none of the {scenes} scenes' objects is in {export}'s catalog: no probe set written")
    entry = {"crops": crops, "source": f"hoitg synth, {scenes} scenes, seed {seed}, cropped with the bundle's "
                                       "preprocessing", "use": "the runtime choice's deviation check (hoitg serve "
                                                               "--runtime auto)"}
    manifest = dict(bundle.manifest)
    manifest.pop("files", None)
    manifest["probe"] = entry
    write_manifest(export, manifest)
    Bundle.load(export)
    log.info("probe set: %d crops in %s", len(crops), out)
    return entry


def export_probe_arguments(p) -> None:
    """``hoitg export-probe``'s flags (hoitg/cli.py lists the command)."""
    p.add_argument("--export", required=True, help="the bundle folder to add the probe set to")
    p.add_argument("--scenes", type=int, default=PROBE_SCENES, help="how many synthetic scenes (crops)")
    p.add_argument("--seed", type=int, default=PROBE_SEED, help="the scenes' seed")


def export_probe_cli(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    print(json.dumps(write_probe_set(Path(args.export), args.scenes, args.seed), indent=2))
    return 0
