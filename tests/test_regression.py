"""Answers recorded before a refactor, kept as a regression test (issue #28): the served path
(``hoitg.core.reconstructor.Reconstructor``, no HTTP) on the shipped CC0 sample (docs/sample), as the
network answers it and as every fit refines it, must give what tests/data/recorded_answers.json holds.

Re-record only for a change that is meant to move answers (a new bundle, a changed fit), and say so in
the commit: ``.venv/bin/python tests/test_regression.py --record``, on each CPU kind (it replaces the record of
the kind it runs on); where another kind cannot be reached, ``--record --drop-refined-elsewhere`` leaves that
kind its network answers only, and its refined cases skip (saying how to record them) until recorded there.

Tolerances: the network's answer to 2e-5 (m, and for R), the refined ones to 2e-4; a real change moves answers
by millimetres to centimetres. One record per CPU kind (``cpu_kind``: the vector width onnxruntime's and
OpenBLAS's kernels are chosen by): between kinds the network's outputs differ by ~1e-6 m, which its answer
meets at 2e-5 against either kind's record, but the fits amplify it (the mirrored sample's pose fit lands 2 cm
away and the object search then picks another rotation: docs/SERVICE.md, "Reproducibility"), so the refined
answers are held to the record made on the kind the test runs on. On one kind the same inputs give the same
answer to the bit.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "docs" / "sample"
RECORD = ROOT / "tests" / "data" / "recorded_answers.json"
TOL = {"none": 2e-5, "refined": 2e-4}


def cpu_kind(info: dict) -> str:
    """The CPU kind a record was made on: AVX-512 or AVX2 (what onnxruntime's and OpenBLAS's kernels follow)."""
    isa = set(info.get("isa", ()))
    return "avx512" if "avx512f" in isa else "avx2" if "avx2" in isa else "other"


def records() -> dict:
    """CPU kind -> its record {"recorded_on": cpu_info(), "answers": {name: summary}}."""
    return {cpu_kind(r["recorded_on"]): r for r in json.loads(RECORD.read_text())["records"]}


def this_kind() -> str:
    from hoitg.core.runtime.machine import cpu_info

    return cpu_kind(cpu_info())


def _flipped(name: str) -> bytes:
    """A sample file mirrored left-right (another photo with the same bytes every time)."""
    img = cv2.imread(str(SAMPLE / name), cv2.IMREAD_UNCHANGED)
    ok, buf = cv2.imencode(".png", img[:, ::-1].copy())
    assert ok
    return buf.tobytes()


def cases():
    """name -> (Request fields, refine mode)."""
    photo, hm, om = ((SAMPLE / f).read_bytes() for f in ("photo.jpg", "human_mask.png", "object_mask.png"))
    masks = dict(image=photo, object="stool", human_mask=hm, object_mask=om)
    box = [float(v) for v in cv2.boundingRect((cv2.imread(str(SAMPLE / "object_mask.png"), 0) > 127).astype(np.uint8))]
    return {
        "sample_none": (masks, "none"),
        "sample_all": (masks, "all"),
        "sample_all_contact_hands": (dict(masks, contact="hands"), "all"),
        "sample_object_only": (masks, "object"),
        "sample_box_all": (dict(image=photo, object="stool", human_mask=hm, object_box=box), "all"),
        "mirrored_all": (dict(image=_flipped("photo.jpg"), object="stool", human_mask=_flipped("human_mask.png"),
                              object_mask=_flipped("object_mask.png")), "all"),
    }


def summary(answer: dict) -> dict:
    """The numbers a change must not move: R, T, the camera, the body joints, every 250th human vertex and
    every 20th object vertex (camera frame, m)."""
    return {"rotation": answer["object"]["rotation"], "translation": answer["object"]["translation"],
            "focal_px": answer["camera"]["focal_px"], "principal_px": answer["camera"]["principal_px"],
            "joints": np.asarray(answer["human"]["joints"])[:22].tolist(),
            "human_vertices": np.asarray(answer["human"]["vertices"])[::250].tolist(),
            "object_vertices": np.asarray(answer["object"]["vertices"])[::20].tolist()}


def answers(full: dict | None = None) -> dict:
    """name -> the summary of its answer; ``full``, where given, gets each whole answer (``to_answer``)."""
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.core.reconstructor import Reconstructor
    from hoitg.core.request.request import Request
    from hoitg.service.settings import default_export_dir

    rec = Reconstructor.open(Bundle.load(default_export_dir()), threads=2)
    out = {}
    try:
        for name, (fields, mode) in cases().items():
            res = rec(Request(**fields, refine=mode))
            a = res.to_answer()
            # the meshes unrounded (the answer's include=vertices rounds them to 0.01 mm)
            a["human"]["vertices"], a["object"]["vertices"] = res.human_vertices.tolist(), res.object_vertices.tolist()
            out[name] = summary(a)
            if full is not None:
                full[name] = res.to_answer(vertices=True)
    finally:
        rec.close()
    return out


FULL: dict = {}


@pytest.fixture(scope="module")
def now():
    return answers(FULL)


@pytest.fixture(scope="module")
def recorded():
    return records()


@pytest.mark.parametrize("name", list(cases()))
def test_the_served_path_gives_the_recorded_answer(now, recorded, name):
    recs, kind = recorded, this_kind()
    if name.endswith("_none"):  # the network's answer: the same on every kind, within its tolerance
        for rec in recs.values():
            _assert_close(now[name], rec["answers"][name], name, TOL["none"])
        return
    if kind not in recs or name not in recs[kind]["answers"]:
        pytest.skip(f"no refined answers recorded on this CPU kind ({kind}; recorded: {sorted(recs)}; a change meant "
                    "to move them dropped them where it could not record): record them with "
                    "`python tests/test_regression.py --record`")
    _assert_close(now[name], recs[kind]["answers"][name], name, TOL["refined"])


def _assert_close(got_summary: dict, want: dict, name: str, tol: float) -> None:
    for key, value in want.items():
        got = np.asarray(got_summary[key], np.float64)
        ref = np.asarray(value, np.float64)
        assert got.shape == ref.shape, key
        # pixels (the camera) scale with the photo: relative there, metres elsewhere
        scale = np.maximum(np.abs(ref), 1.0) if key in ("focal_px", "principal_px") else 1.0
        worst = float(np.max(np.abs(got - ref) / scale))
        assert worst <= tol, f"{name}: {key} moved by {worst:.2e} (allowed {tol:.0e}): re-record only if meant"


def test_the_answer_is_built_once_as_the_services_model(now):
    """Result.to_answer is the JSON the service sends: every key it writes is one the pydantic model
    (hoitg.service.schemas.Answer, the OpenAPI schema) declares, and the model reads it back unchanged."""
    from hoitg.service.schemas import Answer, CameraAnswer, HumanAnswer, ObjectAnswer

    for name, a in FULL.items():
        assert set(a) <= set(Answer.model_fields), (name, set(a) - set(Answer.model_fields))
        for part, model in (("object", ObjectAnswer), ("human", HumanAnswer), ("camera", CameraAnswer)):
            assert set(a[part]) <= set(model.model_fields), (name, part, set(a[part]) - set(model.model_fields))
        back = Answer.model_validate(a).model_dump(mode="json", exclude_unset=True)
        assert back["object"]["rotation"] == a["object"]["rotation"] and back["human"]["joints"] == a["human"]["joints"]
        assert back["camera"] == a["camera"] and back["refine"] == a["refine"] and back["timings_ms"] == a["timings_ms"]
    assert "network" in FULL["sample_all"]["object"] and FULL["sample_all"]["refine"]["mode"] == "all"


def test_the_recording_would_catch_a_real_change(now):
    """The test is not vacuous: the answers of different requests differ by far more than the tolerance."""
    a, b = now["sample_none"], now["sample_all"]
    assert np.abs(np.asarray(a["translation"]) - np.asarray(b["translation"])).max() > 10 * TOL["refined"]
    c = now["mirrored_all"]
    assert np.abs(np.asarray(b["joints"]) - np.asarray(c["joints"])).max() > 10 * TOL["refined"]


if __name__ == "__main__":
    if sys.argv[1:] not in (["--record"], ["--record", "--drop-refined-elsewhere"]):
        sys.exit("usage: python tests/test_regression.py --record [--drop-refined-elsewhere]\n"
                 "  writes tests/data/recorded_answers.json: this CPU kind's record replaced, the other kinds' kept;\n"
                 "  --drop-refined-elsewhere: the other kinds keep only the network's answers (a change meant to\n"
                 "  move the refined ones, made where those kinds cannot be recorded: they skip until recorded)")
    sys.path.insert(0, str(ROOT))
    from hoitg.core.runtime.machine import cpu_info

    # this kind's record replaced, the other kinds' kept (record on each kind after a meant change)
    recs = records() if RECORD.exists() else {}
    if "--drop-refined-elsewhere" in sys.argv:
        for rec in recs.values():
            rec["answers"] = {k: v for k, v in rec["answers"].items() if k.endswith("_none")}
    recs[this_kind()] = {"recorded_on": cpu_info(), "answers": answers()}
    RECORD.parent.mkdir(parents=True, exist_ok=True)
    RECORD.write_text(json.dumps({"records": [recs[k] for k in sorted(recs)]}, indent=1) + "\n")
    print(f"wrote {RECORD} ({this_kind()}; kinds recorded: {sorted(recs)})")
