"""The export bundle: ORT runs it, parity with torch, tampering refused."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from hoitg.core.bundle.bundle import Bundle, BundleError
from hoitg.core.runtime.onnx_session import open_session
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
    from hoitg.core.bundle.catalog import load_catalog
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


def test_runtime_choice_measures_and_keeps_the_fastest_within_tolerance(lite_bundle, monkeypatch):
    """auto: every runtime here on the bundle's probe inputs; the chosen one is the fastest of
    those within the tolerance; an explicit runtime over the tolerance is refused."""
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.core.runtime.runtime import Runtime, RuntimeDeviates, choose_engine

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
    # asked for, it runs even where onnxruntime measured faster (the reference made artificially fast)
    import hoitg.core.runtime.runtime as runtime_mod

    real = runtime_mod.measure

    def fast_ort(engine, *a, **k):
        stats, outs = real(engine, *a, **k)
        return (dict(stats, median_ms=0.001) if engine.name == "ort" else stats), outs

    monkeypatch.setattr(runtime_mod, "measure", fast_ort)
    assert choose_engine(b, threads=1, wanted="openvino", runs=1)[0].name == "openvino"
    # the outputs carry the bundle's names whatever the runtime (the pose stage reads betas, pose6d)
    assert rt.output_names == Runtime(b, 1).output_names
    from hoitg.core.runtime.runtime import cuda_available

    if not cuda_available():  # the CUDA provider is offered only where onnxruntime has it
        assert "cuda" not in table
        with pytest.raises(RuntimeError, match="runtime cuda cannot run this bundle.*onnxruntime-gpu"):
            choose_engine(b, threads=1, wanted="cuda", runs=1)


def test_bench_export_scores_the_bundles_own_weights_on_each_runtime(lite_bundle):
    """``hoitg bench --export``: the reference's deviation is 0, OpenVINO f32 agrees with it within
    float noise and scores the same Chamfer distances; a runtime that cannot run here is listed as
    skipped with its reason."""
    pytest.importorskip("openvino")
    from hoitg.core.runtime.runtime import cuda_available
    from hoitg.model.export.bench import bench_bundle, format_bundle_table

    rep = bench_bundle(lite_bundle[0], runs=1, threads=1, scenes=2, runtimes=("ort", "openvino", "cuda"))
    rows = {r["runtime"]: r for r in rep["results"]}
    assert rows["ort"]["mean_vertex_dev_mm"] == 0 and rows["openvino"]["mean_vertex_dev_mm"] < 0.05
    assert rows["ort"]["cd_human_cm"] > 0
    assert rows["ort"]["cd_human_cm"] == pytest.approx(rows["openvino"]["cd_human_cm"], abs=0.01)
    if not cuda_available():
        assert "onnxruntime-gpu" in rep["skipped"]["cuda"] and "cuda" not in rows
    assert "| openvino | 1 |" in format_bundle_table(rep) and rep["scenes"] == 2


def test_procedural_backdrops_draw_no_photo(monkeypatch):
    """Inside ``procedural_backdrops`` (how the shipped probe set is made) no scene reads a photo."""
    from hoitg.model.data import appearance as app

    calls = []
    monkeypatch.setattr(app, "backdrops", lambda: calls.append(1) or (np.full((64, 64, 3), 7, np.uint8),))
    rng = np.random.default_rng(0)
    with app.procedural_backdrops():
        inside = [app.backdrop(rng, 32, 32) for _ in range(20)]
    assert not calls and all(b.shape == (32, 32, 3) for b in inside) and app.PHOTO_BACKDROPS
    for _ in range(20):
        app.backdrop(rng, 32, 32)
    assert calls  # outside it the photos are drawn from as before


def test_probe_set_stores_the_services_crops_of_synthetic_scenes(lite_bundle, tmp_path):
    """``export-probe``: crops of synthetic scenes, made as the service makes them, stored in the
    bundle and sealed in its manifest; the runtime choice measures on them instead of noise."""
    from hoitg.core.crop.crop import prepare
    from hoitg.core.bundle.probe import bundle_probe_crops
    from hoitg.core.runtime.runtime import probe_feeds, probe_source
    from hoitg.model.data.dataset import SynthDataset
    from hoitg.model.data.synth import synthesize
    from hoitg.model.export.probe_set import write_probe_set

    out = tmp_path / "b"
    shutil.copytree(lite_bundle[0], out)
    assert "noise photos" in probe_source(Bundle.load(out))
    entry = write_probe_set(out, scenes=2, seed=5)
    b = Bundle.load(out)  # sealed: every probe file's hash is in the manifest
    assert {c["image"] for c in entry["crops"]} <= set(b.manifest["files"]) and len(entry["crops"]) == 2
    from hoitg.model.data.appearance import procedural_backdrops

    with procedural_backdrops():  # as the probe set is made
        synthesize(2, tmp_path / "scenes", seed=5, workers=1)
    ds = SynthDataset(tmp_path / "scenes")
    crops = bundle_probe_crops(b)
    for k, (crop, oid) in enumerate(crops):
        img, hm, om, gt = ds.load_raw(k)
        want = prepare(img, hm, om, pre=b.preprocessing).crop
        assert crop.shape == (1, 5, 512, 512) and int(oid[0]) == int(gt["object_id"])
        assert np.array_equal(crop[0, 3:], want[3:])  # the masks exactly (PNG)
        assert np.abs(crop[0, :3] - want[:3]).mean() < 2 / 255  # the photo within JPEG's error
    assert len(probe_feeds(b)) == 2 and "2 crops" in probe_source(b)
    (out / "probe" / "0_masks.png").write_bytes(b"not a png")
    with pytest.raises(BundleError, match="0_masks.png"):
        Bundle.load(out)


def test_mixed_engine_cuts_the_graph_into_segments_that_compute_the_same(lite_bundle):
    """openvino-mixed's segments: every node of the bundle's graph in exactly one of them (weights
    copied where read), the cuts where the docstring says, and, all run in f32, the same outputs
    as onnxruntime on the whole file; a graph without the network's module names is refused."""
    pytest.importorskip("openvino")
    onnx = pytest.importorskip("onnx")
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.core.runtime.mixed import MixedEngine, _static_nodes, cut_points, partition
    from hoitg.core.runtime.runtime import make_engine, network_feeds, probe_feeds

    b = Bundle.load(lite_bundle[0])
    model = onnx.shape_inference.infer_shapes(onnx.load(str(b.onnx_path)))
    segs = partition(model, cut_points(model))
    assert [(s.name, s.precision) for s in segs] == [
        ("body_backbone", "bf16"), ("hand_boxes", "f32"), ("hand_backbone", "bf16"), ("heads", "f32"),
        ("encoder", "bf16"), ("tail", "f32")]
    static = _static_nodes(model.graph)
    computed = [n.name for i, n in enumerate(model.graph.node) if i not in static]
    seen = [n.name for s in segs for n in s.proto.graph.node if n.name in set(computed)]
    assert sorted(seen) == sorted(computed)  # each computing node once
    names = {s.name: [n.name for n in s.proto.graph.node if n.name in set(computed)] for s in segs}
    convs = {s.name: sum(n.op_type == "Conv" for n in s.proto.graph.node) for s in segs}
    # the body's ResNet (its first conv reads the 5-channel crop) and the hand's: all their convs
    heads = ("position_net", "box_net", "rotation_net", "objregressor", "GridSample", "tgformer", "/body/")
    assert not any(k in n for n in names["body_backbone"] + names["hand_backbone"] for k in heads)
    assert all(n.startswith("/net/init_stage/backbone/") for n in names["hand_backbone"])
    assert convs["body_backbone"] >= 17 and convs["hand_backbone"] >= 17
    assert any("box_net" in n for n in names["hand_boxes"]) and any("GridSample" in n for n in names["hand_boxes"])
    assert any("body_rotation_net" in n for n in names["heads"]) and any("trans_linear1/" in n for n in names["heads"])
    assert any("Transformer_layer" in n for n in names["encoder"])
    assert not any("trans_linear1/" in n or "trans_linear4/" in n for n in names["encoder"])
    assert any("trans_linear4/" in n for n in names["tail"])
    # all in f32: the chain reproduces the whole graph
    f32 = MixedEngine(b, threads=1, plan=tuple((s.name, "f32") for s in segs))
    ort = make_engine("ort", b, 1)
    assert f32.output_names == ort.output_names and f32.rewrites == 2  # both hands' RoIAlign sums
    for c, i in probe_feeds(b):
        feeds = network_feeds(b, c, i)
        for name, x, y in zip(ort.output_names, f32.run(feeds), ort.run(feeds)):
            assert x.shape == y.shape and np.allclose(x, y, atol=1e-4), name
    seg_model = onnx.helper.make_model(onnx.helper.make_graph(
        [onnx.helper.make_node("Relu", ["x"], ["y"], name="/plain/Relu")], "g",
        [onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])],
        [onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])]))
    with pytest.raises(ValueError, match="hand_position_net"):
        cut_points(seg_model)


def test_roialign_sums_rewritten_as_row_sums_give_the_same_numbers():
    """The RoIAlign pattern (reshape to [b, c, O, R, O, R], sum over axes 3 and 5) becomes two sums
    over contiguous axes: onnxruntime gives the block sums numpy computes, before and after."""
    onnx = pytest.importorskip("onnx")
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    from hoitg.core.runtime.mixed import sum_blocks_by_rows

    o, r = 5, 3
    const = lambda name, v: helper.make_node("Constant", [], [name], value=numpy_helper.from_array(np.array(v, np.int64)))  # noqa: E731
    nodes = [helper.make_node("Shape", ["x"], ["shape"]),
             const("i0", [0]), const("i1", [1]), const("o", [o]), const("r", [r]), const("axes", [3, 5]),
             helper.make_node("Gather", ["shape", "i0"], ["b"], axis=0),
             helper.make_node("Gather", ["shape", "i1"], ["c"], axis=0),
             helper.make_node("Concat", ["b", "c", "o", "r", "o", "r"], ["six"], axis=0),
             helper.make_node("Reshape", ["x", "six"], ["blocks"]),
             helper.make_node("ReduceSum", ["blocks", "axes"], ["y"], keepdims=0)]
    g = helper.make_graph(nodes, "roi", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", 3, o * r, o * r])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)])
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    x = np.random.default_rng(0).random((2, 3, o * r, o * r)).astype(np.float32)
    want = x.reshape(2, 3, o, r, o, r).sum((3, 5))
    run = lambda m: ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]  # noqa: E731
    assert np.allclose(run(model), want, atol=1e-5)
    assert sum_blocks_by_rows(model) == 1
    assert [n.op_type for n in model.graph.node].count("ReduceSum") == 2 and "Concat" not in [n.op_type for n in model.graph.node]
    assert np.allclose(run(model), want, atol=1e-5)


def test_mixed_precision_is_within_the_tolerance_where_bf16_is_not():
    """On a CPU with bf16 units, the shipped default bundle: bf16 everywhere deviates beyond 1 mm
    (mean vertex, probe inputs), the mixed segments stay within it and the service's choice
    keeps the mixed one over bf16."""
    pytest.importorskip("openvino")
    pytest.importorskip("onnx")
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.core.runtime.runtime import bf16_cpu, make_engine, measure, network_feeds, probe_feeds

    if not bf16_cpu():
        pytest.skip("this CPU has no bf16 units (AVX-512-BF16 / AMX): bf16 candidates are not tried here")
    b = Bundle.load(Path(__file__).resolve().parents[1] / "exports" / "default")
    feeds = [network_feeds(b, c, i) for c, i in probe_feeds(b)]
    _, ref = measure(make_engine("ort", b, 2), feeds, None, 1)
    mixed, _ = measure(make_engine("openvino-mixed", b, 2), feeds, ref, 1)
    bf16, _ = measure(make_engine("openvino-bf16", b, 2), feeds, ref, 1)
    assert bf16["mean_vertex_dev_mm"] > 2.0  # ~4.9 mm: why the mixed engine exists
    assert mixed["mean_vertex_dev_mm"] < 1.0 < bf16["mean_vertex_dev_mm"]


def test_bundle_spec_is_what_export_writes_and_consumers_read(lite_bundle, tmp_path):
    """The spec read back from an exported manifest gives that manifest's contract fields exactly,
    the paper's preprocessing defaults and the runtime tolerance hint; a manifest without its body
    is refused naming the field."""
    import json
    import shutil

    import pytest

    from hoitg.core.bundle.bundle import Bundle, BundleError, BundleSpec, Preprocessing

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
