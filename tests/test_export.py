"""The export bundle: ORT runs it, parity with torch, tampering refused."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from hoitg.core.bundle import Bundle, BundleError
from hoitg.core.onnx_session import open_session
from hoitg.model.export.export import export_onnx, parity


def test_bundle_runs_in_onnxruntime(lite_bundle):
    path, manifest = lite_bundle
    b = Bundle.load(path)
    assert manifest["provenance"]["trained"] is False and b.num_vertices == 13718
    sess = open_session(b.onnx_path, 2)
    rng = np.random.default_rng(1)
    kps, adj = b.catalog.keypoints_array()[:1], b.catalog.graphs_array()[:1]
    feed = {"image": rng.random((1, 5, 512, 512), dtype=np.float32), "object_id": np.array([0]),
            "object_keypoints": kps, "object_adjacency": adj}
    out = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, feed)))
    assert out["human_vertices"].shape == (1, 13718, 3)
    r = out["object_rotation"][0]
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-5) and np.linalg.det(r) == pytest.approx(1, abs=1e-5)
    assert b.faces.shape == (27420, 3) and b.catalog.names[0] == "backpack"
    for key in ("preprocessing", "camera", "inputs", "outputs", "files"):
        assert key in manifest


@pytest.mark.parametrize("batch", [1, 3])
def test_fp32_parity_within_a_tenth_of_a_millimetre(lite_net, lite_bundle, batch):
    path, _ = lite_bundle
    p = parity(lite_net, path / "model.onnx", batch=batch, seed=7 + batch)
    assert p["max_vertex_dev_mm"] <= 0.1


def test_paper_smplh_parity(tmp_path):
    from hoitg.model.network.hoi_tg import build_network

    torch.manual_seed(0)
    net = build_network("paper", "smplh").eval()
    export_onnx(net, tmp_path / "paper.onnx", batch=1)
    p = parity(net, tmp_path / "paper.onnx", batch=1, seed=3)
    assert p["max_vertex_dev_mm"] <= 0.1


def test_tampered_file_is_refused_by_name(lite_bundle, tmp_path):
    src, _ = lite_bundle
    dst = tmp_path / "b"
    shutil.copytree(src, dst)
    with open(dst / "objects" / "yogaball.obj", "a") as f:
        f.write("v 0 0 0\n")
    with pytest.raises(BundleError, match="objects/yogaball.obj"):
        Bundle.load(dst)


def test_truncated_model_and_missing_files_are_named(lite_bundle, tmp_path):
    src, _ = lite_bundle
    dst = tmp_path / "b"
    shutil.copytree(src, dst)
    data = (dst / "model.onnx").read_bytes()
    (dst / "model.onnx").write_bytes(data[: len(data) // 2])
    with pytest.raises(BundleError, match="model.onnx"):
        Bundle.load(dst)
    (dst / "model.onnx").unlink()
    with pytest.raises(BundleError, match="model.onnx is missing"):
        Bundle.load(dst)
    (dst / "manifest.json").write_text("{not json")
    with pytest.raises(BundleError, match="manifest.json is not valid JSON"):
        Bundle.load(dst)
    with pytest.raises(BundleError, match="not found"):
        Bundle.load(tmp_path / "nowhere")


def test_shipped_default_bundle_loads():
    from hoitg.service.settings import default_export_dir

    b = Bundle.load(default_export_dir())
    assert b.manifest["config"] == "lite" and b.manifest["body"]["model"] == "anny"
    # every shipped artifact under 40 MB (the network, the segmenter, the person model's two files)
    assert max(f["bytes"] for f in b.manifest["files"].values()) < 40e6
    assert sum(f["bytes"] for f in b.manifest["files"].values()) < 55e6
    pm = b.manifest["person_model"]
    assert pm["licence"] == "Apache-2.0" and (b.root / "person" / "LICENSE").is_file()
    assert "Apache License" in (b.root / "person" / "LICENSE").read_text()
    assert "mediapipe 0.10.14" in (b.root / "person" / "NOTICE").read_text()


def test_export_cli(tmp_path):
    out = tmp_path / "x"
    r = subprocess.run([sys.executable, "-m", "hoitg.cli", "export", "--config", "lite", "--body", "anny",
                        "--random-init", "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["parity_fp32"]["max_vertex_dev_mm"] <= 0.1
    assert Bundle.load(out).manifest["precision"] == "fp32"
    # what the bundle can reproduce: configuration, body arrays, catalog, preprocessing
    from hoitg.core.catalog import load_catalog
    from hoitg.model.body import load_body_model
    from hoitg.model.body.lbs import body_arrays_sha256

    r = subprocess.run([sys.executable, "-m", "hoitg.cli", "info", "--export", str(out), "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["body"]["arrays_sha256"] == body_arrays_sha256(load_body_model("anny"))
    assert info["catalog"]["sha256"] == load_catalog().sha256() and info["catalog"]["objects"] == 20
    assert info["configuration"]["name"] == "lite" and info["configuration"]["hand_box_signed_sizes"] is False
    assert info["preprocessing"]["box_expansion"] == 1.3 and info["trained"] is False


def test_runtime_choice_measures_and_keeps_the_fastest_within_tolerance(lite_bundle):
    """auto: every runtime here on the bundle's probe inputs; the chosen one is the fastest of
    those within the tolerance; an explicit runtime over the tolerance is refused."""
    from hoitg.core.bundle import Bundle
    from hoitg.core.runtime import Runtime, RuntimeDeviates, choose_engine

    b = Bundle.load(lite_bundle[0])
    pytest.importorskip("openvino")
    engine, report = choose_engine(b, threads=1, wanted="auto", runs=2)
    table = {t["runtime"]: t for t in report["table"]}
    assert table["ort"]["status"] == "reference" and "openvino" in table
    assert table["openvino"]["mean_vertex_dev_mm"] < 1.0  # fp32 in both: the same numbers within float noise
    usable = [t for t in report["table"] if t["status"] in ("ok", "reference")]
    assert report["chosen"] == min(usable, key=lambda t: t["median_ms"])["runtime"] == engine.name
    with pytest.raises(RuntimeDeviates, match="deviates"):
        choose_engine(b, threads=1, wanted="openvino", tolerance_mm=-1.0, runs=1)
    rt = Runtime(b, 1, runtime="openvino", tolerance_mm=-1.0, allow_deviation=True)
    assert rt.report["chosen"] == "openvino" and rt.session is None
    # the outputs carry the bundle's names whatever the runtime (the pose stage reads betas, pose6d)
    assert rt.output_names == Runtime(b, 1).output_names


def test_bundle_spec_is_what_export_writes_and_consumers_read(lite_bundle, tmp_path):
    """The spec read back from an exported manifest gives that manifest's contract fields exactly,
    the paper's preprocessing defaults and the runtime tolerance hint; a manifest without its body
    is refused naming the field."""
    import json
    import shutil

    import pytest

    from hoitg.core.bundle import Bundle, BundleError, BundleSpec, Preprocessing

    b = Bundle.load(lite_bundle[0])
    spec = b.spec
    assert spec.preprocessing == Preprocessing() == Preprocessing(512, 256, 1.3, 128)
    assert spec.runtime.tolerance_mm == 1.0 and spec.body.vertex_count == b.num_vertices
    written = spec.to_manifest()
    for key in ("name", "model_file", "config", "body", "inputs", "outputs", "preprocessing", "camera",
                "precision", "catalog", "runtime", "extras"):
        assert written[key] == b.manifest[key], key
    assert BundleSpec.from_manifest(written) == spec
    bad = tmp_path / "nobody"
    shutil.copytree(lite_bundle[0], bad)
    m = json.loads((bad / "manifest.json").read_text())
    del m["body"]
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="lacks 'body'"):
        Bundle.load(bad)
