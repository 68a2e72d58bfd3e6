"""Synthetic data, the dataset, and a short training run that learns and resumes exactly."""

import json

import numpy as np
import pytest
import torch


def test_synth_is_reproducible_and_resumable(tiny_data, tmp_path):
    from hoitg.model.data.synth import synthesize

    meta = synthesize(3, tmp_path, seed=5, workers=1)
    assert meta["last_run"]["made"] == 3
    for i in range(3):
        a, b = np.load(tiny_data / "samples" / f"{i:06d}.npz"), np.load(tmp_path / "samples" / f"{i:06d}.npz")
        assert np.array_equal(a["object_translation"], b["object_translation"])
    assert synthesize(3, tmp_path, seed=5, workers=1)["last_run"]["made"] == 0  # nothing left to do
    with pytest.raises(ValueError, match="another seed"):
        synthesize(3, tmp_path, seed=6, workers=1)


def test_samples_are_consistent(tiny_data):
    """Masks are where the projected meshes are; contacts are near the object."""
    import cv2

    from hoitg.model.body import load_body_model
    from hoitg.model.data.dataset import SynthDataset, targets_from_batch

    body = load_body_model("anny")
    ds = SynthDataset(tiny_data)
    for i in range(len(ds)):
        img, hm, om, gt = ds.load_raw(i)
        assert img.shape == (480, 640, 3) and gt["joints_cam"].shape == (73, 3)
        if hm is not None and hm.sum() > 500:
            j2d = gt["joints_2d"]
            inside = (j2d[:, 0] >= 0) & (j2d[:, 0] < 640) & (j2d[:, 1] >= 0) & (j2d[:, 1] < 480)
            u, v = j2d[inside].astype(int).T
            near = cv2.dilate(hm.astype(np.uint8), np.ones((15, 15), np.uint8))
            assert near[v, u].mean() > 0.8  # the visible 2D joints lie on the person's mask
        b = {k: v[None] for k, v in ds[i].items()}
        t = targets_from_batch(body, b)
        # the ground-truth mesh is the camera-frame mesh minus the pelvis
        assert torch.allclose(t["joints"][0] + torch.from_numpy(gt["pelvis_cam"]),
                              torch.from_numpy(gt["joints_cam"]), atol=2e-3)


def test_training_lowers_the_loss_and_resumes_to_the_same_state(tiny_data, tmp_path, capsys):
    from hoitg.model.training.train import TrainConfig, train

    kw = dict(config="lite", body="anny", data=tiny_data, epochs=100, batch_size=2, val_fraction=0.0, workers=0,
              ckpt_every=100, val_every=1000, seed=1, precision="fp32", progress=False, augment=False)
    train(TrainConfig(out=tmp_path / "a", max_steps=6, **kw))
    log = (tmp_path / "a" / "log.csv").read_text().splitlines()
    header = log[0].split(",")
    totals = [float(r.split(",")[header.index("total")]) for r in log[1:]]
    assert len(totals) == 6
    train(TrainConfig(out=tmp_path / "b", max_steps=3, **kw))
    train(TrainConfig(out=tmp_path / "b", max_steps=6, resume=tmp_path / "b" / "last.pt", **kw))
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=False)
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=False)
    assert a["state"]["step"] == b["state"]["step"] == 6
    # the run's configuration rides in the checkpoint, and `hoitg info --checkpoint` prints it
    assert a["state"]["train_config"]["max_steps"] == 6 and a["state"]["train_config"]["batch_size"] == 2
    assert b["state"]["train_config"]["resume"] == str(tmp_path / "b" / "last.pt")
    from hoitg.cli import main

    assert main(["info", "--checkpoint", str(tmp_path / "a" / "last.pt"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["train_config"]["data"] == str(tiny_data) and info["step"] == 6
    # the checkpoint records the body arrays and the catalog it was trained with
    from hoitg.core.bundle.catalog import load_catalog
    from hoitg.model.body import load_body_model
    from hoitg.model.body.lbs import body_arrays_sha256

    assert a["state"]["body_sha256"] == body_arrays_sha256(load_body_model("anny"))
    assert a["state"]["catalog_sha256"] == load_catalog().sha256()
    for k in a["model"]:
        assert torch.allclose(a["model"][k].float(), b["model"][k].float(), atol=1e-6), k
    # the same 3 batches again and again (batch 2, 4 training samples): the loss comes down
    assert np.mean(totals[3:]) < np.mean(totals[:3])


def test_init_from_an_absolute_output_checkpoint_restarts_the_encoder_head(tiny_data, tmp_path):
    """A checkpoint of the reference's absolute-output encoder, fine-tuned into the residual lite:
    its encoder head restarts at zero (one Adam step of lr 1e-4 moves it at most ~1e-4), the rest
    is kept; exporting such a checkpoint as lite is refused with what to do."""
    from hoitg.model.export.export import load_checkpoint_into
    from hoitg.model.network.hoi_tg import build_network
    from hoitg.model.training.train import TrainConfig, train

    kw = dict(config="lite", body="anny", data=tiny_data, epochs=100, batch_size=2, val_fraction=0.0, workers=0,
              ckpt_every=100, val_every=1000, seed=1, precision="fp32", progress=False, augment=False, lr=1e-4)
    train(TrainConfig(out=tmp_path / "a", max_steps=1, **kw))
    old = torch.load(tmp_path / "a" / "last.pt", weights_only=False)
    head = "tgformer.trans_linear4.weight"
    old["model"][head] = torch.ones_like(old["model"][head])
    old["model"]["tgformer.trans_linear1.bias"] = torch.full_like(old["model"]["tgformer.trans_linear1.bias"], 0.5)
    del old["state"]["refine_residual"]  # as checkpoints made before the residual refinement
    torch.save(old, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="refine_residual=False.*hoitg train --init"):
        load_checkpoint_into(build_network("lite", "anny"), tmp_path / "old.pt")
    train(TrainConfig(out=tmp_path / "b", max_steps=1, init=tmp_path / "old.pt", **kw))
    new = torch.load(tmp_path / "b" / "last.pt", weights_only=False)
    assert new["state"]["provenance"]["init"]["encoder_head_reset"] is True
    assert float(new["model"][head].abs().max()) < 1e-3
    kept = new["model"]["tgformer.trans_linear1.bias"]
    assert float((kept - 0.5).abs().max()) < 1e-3
    load_checkpoint_into(build_network("lite", "anny"), tmp_path / "b" / "last.pt")  # fits now


def test_pa_vertex_error_ignores_similarity_and_measures_the_rest():
    from hoitg.core.common.geometry import axis_angle_to_matrix
    from hoitg.model.training.train import pa_vertex_error

    g = torch.Generator().manual_seed(0)
    gt = torch.randn(2, 500, 3, generator=g, dtype=torch.float64)
    r = torch.from_numpy(axis_angle_to_matrix(np.array([0.3, -1.1, 0.7])))
    moved = 1.7 * gt @ r.T + torch.tensor([0.5, -2.0, 3.0], dtype=torch.float64)
    assert float(pa_vertex_error(moved, gt).max()) < 1e-6
    noise = 0.01 * torch.randn(2, 500, 3, generator=g, dtype=torch.float64)
    # small noise: the alignment barely moves, the error is the noise's mean length (0.01 * 1.596)
    assert torch.allclose(pa_vertex_error(gt + noise, gt), noise.norm(dim=-1).mean(1), rtol=0.05)


def test_smplh_without_its_files_is_refused_naming_the_flag(tmp_path):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "hoitg.cli", "train", "--body", "smplh", "--data", str(tmp_path),
                        "--out", str(tmp_path / "run")], capture_output=True, text=True)
    assert r.returncode != 0 and "--smplh-dir" in r.stderr
    for cmd, flags in (("train", ["--smplh-dir", "--catalog"]), ("evaluate", ["--smplh-dir", "--contact-on"]),
                       ("behave", ["--smplh-dir", "--annotations"]), ("intercap", ["--smplh-dir", "--annotations"])):
        h = subprocess.run([sys.executable, "-m", "hoitg.cli", cmd, "--help"], capture_output=True, text=True)
        assert h.returncode == 0 and all(f in h.stdout for f in flags), (cmd, h.stdout)


def test_checkpoint_of_other_body_arrays_is_refused(lite_net, tmp_path):
    from hoitg.model.export.export import load_checkpoint_into

    ck = tmp_path / "other_body.pt"
    torch.save({"model": {k: v for k, v in lite_net.state_dict().items() if not k.startswith("body.")},
                "state": {"config": "lite", "refine_residual": True, "body_sha256": "ab" * 32}}, ck)
    with pytest.raises(ValueError, match="other body-model arrays.*--smplh-dir"):
        load_checkpoint_into(lite_net, ck)


def test_appearance_changes_the_look_not_the_geometry(anny, tmp_path):
    from hoitg.core.bundle.catalog import load_catalog
    from hoitg.model.data.synth import make_sample, synthesize

    cat = load_catalog()
    for i in (0, 1):
        a = make_sample(i, 9, anny, cat, appearance=True)
        b = make_sample(i, 9, anny, cat, appearance=False)
        assert np.array_equal(a["human_mask"], b["human_mask"]) and np.array_equal(a["object_mask"], b["object_mask"])
        for k in ("pose", "betas", "object_rotation", "object_translation", "joints_2d", "contacts"):
            assert np.array_equal(a["gt"][k], b["gt"][k]), k
        # the look differs: the background (outside both masks) is another image
        bg = ~(a["human_mask"] | a["object_mask"])
        assert np.abs(a["image"].astype(int) - b["image"].astype(int))[bg].mean() > 20
    synthesize(1, tmp_path / "s", seed=3, workers=1, appearance=False)
    with pytest.raises(ValueError, match="appearance"):
        synthesize(2, tmp_path / "s", seed=3, workers=1, appearance=True)


def test_adds_in_the_photos_camera_differs_from_the_pelvis_relative_one_by_the_pelvis(tiny_data):
    """``hoitg evaluate --camera scene`` also scores ADD-S in the photo's camera: the answer put in the scene's own
    camera moves rigidly (the pelvis keeps its pixel), so the pelvis-relative ADD-S is the virtual camera's, and the
    camera-frame one differs from it by at most the pelvis' own error (the closest-point distances of two point sets
    each moved by a vector change by at most the vectors' difference)."""
    from hoitg.model.training.evaluate import evaluate
    from hoitg.service.settings import default_export_dir

    virtual = evaluate(tiny_data, export=default_export_dir(), masks="gt", threads=2)
    scene = evaluate(tiny_data, export=default_export_dir(), masks="gt", threads=2, camera="scene")
    assert "object_adds_abs_cm" not in virtual and "object_adds_abs_recall" not in virtual
    assert abs(scene["object_adds_cm"] - virtual["object_adds_cm"]) < 1e-3
    assert 0 < scene["object_adds_abs_cm"] <= scene["object_adds_cm"] + scene["pelvis_error_cm"] + 1e-6
    assert abs(scene["object_adds_abs_cm"] - scene["object_adds_cm"]) > 0.1  # it is another measure
    assert 0.0 <= scene["object_adds_abs_recall"] <= 1.0
    for k in ("object_adds_recall_true_depth", "object_adds_recall_true_offset"):  # the same in either camera
        assert 0.0 <= virtual[k] <= 1.0 and virtual[k] == scene[k]


def test_evaluate_scores_the_landmarks_it_was_given_against_the_scenes_true_joints(tiny_data):
    """``person_landmark_error_px``: the landmarks the fits were given against the scene's true 2D joints. The
    simulated person (``--landmarks simulated``) puts each at its joint with 2 px of Gaussian noise per axis, so the
    mean distance is 2 * sqrt(pi / 2) = 2.51 px (about 70 landmarks over 4 scenes: within 1.6-3.6 px with a wide
    margin), not the fit's error (0 for a fit to exact landmarks) and not the network's; where no landmarks were
    sought, nothing is reported."""
    from hoitg.model.training.evaluate import evaluate
    from hoitg.service.settings import default_export_dir

    sim = evaluate(tiny_data, export=default_export_dir(), masks="gt", threads=2, refine="pose",
                   landmarks="simulated", limit=4)
    assert sim["person_found"] == 1.0
    assert 1.6 < sim["person_landmark_error_px"] < 3.6
    assert sim["person_landmark_error_px_median"] > 1.0
    none = evaluate(tiny_data, export=default_export_dir(), masks="gt", threads=2, limit=2)
    assert "person_found" not in none and "person_landmark_error_px" not in none


def test_evaluate_scores_the_start_and_splits_the_recall_by_the_chosen_candidate(tiny_data):
    """``object_adds_recall_start`` scores the pose the fits began from: without fits it is the answer itself (the
    same recall, no chosen candidate); with the object fit from the network's start it is the network's own recall
    as a run without fits measures it, and ``object_adds_recall_by_chosen`` splits the scenes by the candidate
    the fit chose, every scene counted once, each part's start recall the network's on those scenes."""
    from hoitg.model.training.evaluate import evaluate
    from hoitg.service.settings import default_export_dir

    none = evaluate(tiny_data, export=default_export_dir(), masks="gt", threads=2, limit=4)
    assert none["object_adds_recall_start"] == none["object_adds_recall"]
    assert list(none["object_adds_recall_by_chosen"]) == ["none"]
    fit = evaluate(tiny_data, export=default_export_dir(), masks="gt", threads=2, limit=4, refine="object")
    assert fit["object_adds_recall_start"] == none["object_adds_recall"]
    assert none["object_adds_start_cm"] == pytest.approx(none["object_adds_cm"], abs=1e-9)
    assert fit["object_adds_start_cm"] == pytest.approx(none["object_adds_cm"], abs=1e-9)
    assert fit["object_adds_cm"] != pytest.approx(none["object_adds_cm"], abs=0.1)  # the fit moved the object
    parts = fit["object_adds_recall_by_chosen"]
    assert set(parts) <= {"network", "search", "none"} and sum(p["n"] for p in parts.values()) == fit["n"] == 4
    assert sum(p["n"] * p["recall"] for p in parts.values()) == pytest.approx(4 * fit["object_adds_recall"])
    assert sum(p["n"] * p["recall_start"] for p in parts.values()) == pytest.approx(4 * none["object_adds_recall"])
    # the touching parts the object fit assumed, scored against the truth: none without an object fit
    assert "contact_assumed_scenes" not in none
    if "contact_assumed_scenes" in fit:
        assert 1 <= fit["contact_assumed_scenes"] <= 4 and fit["contact_assumed_true_cm_median"] > 0
        assert fit["contact_assumed_real"] * fit["contact_assumed_scenes"] in range(fit["contact_assumed_scenes"] + 1)
