"""Importing the official checkpoint, on made-up files of the reference's layout and shapes."""
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from hoitg.model.export.import_official import CheckpointImportError, import_official, map_state_dict, read_checkpoint
from test_body import make_fake_smplh

# the reference layout lives in shared/, beside the repository (never in it)
LAYOUT = Path(__file__).resolve().parents[2] / "shared" / "reference" / "hoitg_reference_state_dict.json"
pytestmark = pytest.mark.skipif(not LAYOUT.is_file(), reason=f"no reference layout at {LAYOUT}")


def fake_checkpoint(path, drop=None, reshape=None, extra=None):
    layout = json.loads(LAYOUT.read_text())
    g = torch.Generator().manual_seed(0)
    sd = {}
    for t in layout["tensors"]:
        k, shape = t["key"], t["shape"]
        if k == drop:
            continue
        if k == reshape:
            shape = [shape[0] + 1] + shape[1:]
        if k.endswith("num_batches_tracked"):
            sd[k] = torch.tensor(100)
        elif k.endswith("running_var"):
            sd[k] = torch.rand(shape, generator=g) + 0.5
        else:
            sd[k] = torch.randn(shape, generator=g) * 0.02
    sd.update(extra or {})
    torch.save({"epoch": 49, "model_state_dict": {"module." + k: v for k, v in sd.items()}}, path)
    return sd


def fake_base_data(root, rng):
    from hoitg.core.bundle.catalog import load_catalog
    from hoitg.core.bundle.catalog import Catalog

    hm = root / "human_models"
    hm.mkdir(parents=True)

    def one_hot(n, m):
        cols = np.sort(rng.choice(m, n, replace=False))
        return sp.csr_matrix((np.ones(n), (np.arange(n), cols)), shape=(n, m))

    def bary(n, m):
        idx = rng.integers(0, m, (n, 3))
        w = rng.random((n, 3))
        w /= w.sum(1, keepdims=True)
        return sp.csr_matrix((w.ravel(), (np.repeat(np.arange(n), 3), idx.ravel())), shape=(n, m))

    d = np.empty(2, dtype=object)
    d[0], d[1] = one_hot(1723, 6890), one_hot(431, 1723)
    u = np.empty(2, dtype=object)
    u[0], u[1] = bary(6890, 1723), bary(1723, 431)
    a = np.empty(3, dtype=object)
    a[0], a[1], a[2] = sp.eye(6890), sp.eye(1723), sp.eye(431)
    np.savez(hm / "smpl_downsampling.npz", A=a, U=u, D=d)
    np.savez(hm / "smpl_upsampling.npz", U1=u[1].toarray(), U2=u[0].toarray())
    g = root / "graph"
    g.mkdir()
    adj = (sp.random(431, 431, density=0.01, random_state=1) + sp.eye(431)).tocoo()
    torch.save(torch.tensor(np.stack([adj.row, adj.col]), dtype=torch.long), g / "smpl_431_adjmat_indices.pt")
    torch.save(torch.tensor(adj.data, dtype=torch.float32), g / "smpl_431_adjmat_values.pt")
    torch.save(torch.Size([431, 431]), g / "smpl_431_adjmat_size.pt")
    Catalog(load_catalog().objects).save(root / "object_models" / "behave")
    return root


@pytest.fixture(scope="module")
def user_files(tmp_path_factory):
    root = tmp_path_factory.mktemp("official")
    rng = np.random.default_rng(0)
    make_fake_smplh(root / "smplh", rng)
    fake_base_data(root / "base_data", rng)
    # BoxNet biases that force negative hand sizes (left: both, right: height only), the case
    # where the reference's signed box restoration differs from taking magnitudes
    # ... and an encoder head large enough that the refined object keypoints spread out (with 0.02
    # weights they collapse to a point, where the rigid fit's R is undefined and no parity can hold)
    g = torch.Generator().manual_seed(1)
    sd = fake_checkpoint(root / "hoitg_behave.pth.tar", extra={
        "hand4whole.box_net.lhand_size.2.bias": torch.tensor([-3.0, -1.5]),
        "hand4whole.box_net.rhand_size.2.bias": torch.tensor([2.0, -4.0]),
        "tgformer.trans_linear4.weight": torch.randn(3, 256, generator=g) * 0.1})
    return root, sd


def reference_hand_box(centre, size, extension=2.0):
    """The reference's restoration as shared/reference/ARCHITECTURE.md states it, per box:
    corners c -/+ s/2 in 8-units scaled to px256; square on the signed sizes (where w > h, h takes
    w; where w < h, w takes h, both compared before the change); extended about the centre."""
    x1, y1 = (centre[0] - size[0] / 2) / 8 * 256, (centre[1] - size[1] / 2) / 8 * 256
    x2, y2 = (centre[0] + size[0] / 2) / 8 * 256, (centre[1] + size[1] / 2) / 8 * 256
    w, h = x2 - x1, y2 - y1
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    if w > h:
        h = w
    elif w < h:
        w = h
    w, h = w * extension, h * extension
    return np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])


def test_import_serves_and_matches_torch(user_files):
    from hoitg.core.bundle.bundle import Bundle

    root, sd = user_files
    res = import_official(root / "hoitg_behave.pth.tar", root / "smplh", root / "base_data", root / "bundle")
    rep = res["report"]
    layout = json.loads(LAYOUT.read_text())
    # 12 encoder layers x (linear, norm1) x (weight, bias) + 16 graph blocks x skip_conv (W, b)
    assert rep["never_called"] == 12 * 4 + 16 * 2 == sum(t["kind"] == "unused" for t in layout["tensors"])
    assert rep["user_smplh_arrays"] == 0
    assert res["export"]["parity_fp32"]["max_vertex_dev_mm"] <= 0.1
    # every output of the ONNX graph reproduces the torch forward pass (which reproduces the reference).
    # R is left out here: random weights predict keypoints that are no rigid copy of the template, so
    # the rigid fit's eigenproblem is degenerate and R is not determined (the next test checks the
    # fit itself in ONNX where it is well posed); T and the keypoints it is fitted to are checked
    dev = res["export"]["parity_fp32"]["max_abs_dev"]
    for k in ("human_vertices", "human_joints", "object_keypoints_refined", "object_translation",
              "camera_translation", "hand_boxes_px256"):
        assert dev[k] <= (1e-3 if k == "hand_boxes_px256" else 1e-4), (k, dev[k])
    b = Bundle.load(root / "bundle")
    assert b.trained and b.manifest["config"] == "paper" and b.num_vertices == 6890
    assert b.manifest["provenance"]["import"]["mapped"] > 0


def test_the_rigid_fit_is_the_same_in_onnx(tmp_path):
    """The exported rigid fit (object keypoints -> R, T) equals torch's on template keypoints turned,
    moved and jittered by 5 mm."""
    import onnxruntime as ort
    from scipy.spatial.transform import Rotation

    from hoitg.core.bundle.catalog import load_catalog
    from hoitg.model.network.geometry import procrustes

    class Fit(torch.nn.Module):
        def forward(self, src, dst):
            _, r, t = procrustes(src, dst)
            return r, t

    kps = torch.as_tensor(load_catalog().keypoints_array()[:4])
    r_true = torch.as_tensor(Rotation.random(4, random_state=3).as_matrix(), dtype=torch.float32)
    g = torch.Generator().manual_seed(0)
    dst = kps @ r_true.transpose(1, 2) + torch.tensor([0.1, -0.2, 2.5]) + 0.005 * torch.randn(kps.shape, generator=g)
    torch.onnx.export(Fit(), (kps, dst), str(tmp_path / "fit.onnx"), input_names=["src", "dst"],
                      output_names=["r", "t"], opset_version=17, dynamo=False)
    r_ort, t_ort = ort.InferenceSession(str(tmp_path / "fit.onnx"), providers=["CPUExecutionProvider"]).run(
        None, {"src": kps.numpy(), "dst": dst.numpy()})
    with torch.no_grad():
        r_t, t_t = Fit()(kps, dst)
    assert np.abs(r_ort - r_t.numpy()).max() <= 1e-4 and np.abs(t_ort - t_t.numpy()).max() <= 1e-4
    assert np.abs(r_t.numpy() - r_true.numpy()).max() < 0.02  # and it is the rotation that was applied


def test_parameters_equal_the_checkpoint_one_for_one(user_files):
    from hoitg.model.body import load_body_model
    from hoitg.model.export.import_official import load_base_data, to_reference_key
    from hoitg.model.network.hoi_tg import HOITG, get_config

    root, sd = user_files
    hier, _ = load_base_data(root / "base_data")
    net = HOITG(get_config("paper"), load_body_model("smplh", root / "smplh"), hier)
    mapped, _ = map_state_dict(net, read_checkpoint(root / "hoitg_behave.pth.tar"))
    net.load_state_dict(mapped, strict=False)
    n = 0
    for k, p in net.named_parameters():
        if k.startswith("body."):
            continue
        assert torch.equal(p.detach(), sd[to_reference_key(k)]), k
        n += p.numel()
    assert n == 110_724_233


def test_missing_or_misshaped_tensor_is_named(tmp_path, user_files):
    from hoitg.model.body import load_body_model
    from hoitg.model.export.import_official import load_base_data
    from hoitg.model.network.hoi_tg import HOITG, get_config

    root, _ = user_files
    hier, _ = load_base_data(root / "base_data")
    net = HOITG(get_config("paper"), load_body_model("smplh", root / "smplh"), hier)
    ok = read_checkpoint(root / "hoitg_behave.pth.tar")
    bad = dict(ok)
    del bad["tgformer.graphResBlock2.1.conv.weight"]
    with pytest.raises(CheckpointImportError, match="tgformer.graphResBlock2.1.conv.weight"):
        map_state_dict(net, bad)
    bad = dict(ok)
    bad["hand4whole.box_net.lhand_size.0.weight"] = torch.zeros(257, 256)
    with pytest.raises(CheckpointImportError, match=r"hand4whole.box_net.lhand_size.0.weight.*\(257, 256\)"):
        map_state_dict(net, bad)
    bad = dict(ok, **{"hand4whole.extra_head.weight": torch.zeros(3)})
    with pytest.raises(CheckpointImportError, match="extra_head"):
        map_state_dict(net, bad)
    # the user's SMPL-H buffers inside the file are ignored, not imported
    with_smplh = dict(ok, **{"smplh_layer.shapedirs": torch.zeros(6890, 3, 10)})
    assert map_state_dict(net, with_smplh)[1]["user_smplh_arrays"] == 1


def test_missing_base_data_file_is_named(tmp_path, user_files):
    root, _ = user_files
    with pytest.raises(CheckpointImportError, match="smpl_downsampling.npz"):
        import_official(root / "hoitg_behave.pth.tar", root / "smplh", tmp_path, tmp_path / "b")


def test_metro_downsampling_file_reads_as_a_hierarchy(user_files):
    from hoitg.model.network.mesh_hierarchy import from_metro_npz

    root, _ = user_files
    h = from_metro_npz(root / "base_data" / "human_models" / "smpl_downsampling.npz")
    assert h.sizes == [6890, 1723, 431]
    assert np.allclose(h.adjacency_431, np.eye(431))  # A[2] of the fake file is the identity
    with pytest.raises(ValueError, match="METRO"):
        from_metro_npz(root / "base_data" / "human_models" / "smpl_upsampling.npz")


def test_paper_hand_boxes_follow_the_reference_rule_in_torch_and_onnx(user_files, tmp_path):
    """Negative BoxNet sizes: torch and the exported ONNX restore the boxes exactly as the
    reference does (x2 < x1 where the reference's rule gives it), not from magnitudes."""
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.model.body import load_body_model
    from hoitg.model.export.import_official import load_base_data
    from hoitg.model.network.hoi_tg import HOITG, example_inputs, get_config
    from hoitg.core.runtime.runtime import Runtime

    root, _ = user_files
    hier, _ = load_base_data(root / "base_data")
    net = HOITG(get_config("paper"), load_body_model("smplh", root / "smplh"), hier).eval()
    net.load_state_dict(map_state_dict(net, read_checkpoint(root / "hoitg_behave.pth.tar"))[0], strict=False)
    image, ids, kps, adj = example_inputs(net, 2, seed=3)
    with torch.no_grad():
        out = net(image, ids, kps, adj)
    centres, sizes = out["hand_centres_grid"].numpy(), out["hand_sizes_grid"].numpy()
    assert (sizes[:, 0] < 0).all() and (sizes[:, 1, 1] < 0).all()  # the biases did their job
    expected = np.array([[reference_hand_box(centres[b, h], sizes[b, h]) for h in range(2)] for b in range(2)])
    assert (expected[:, 0, 2] < expected[:, 0, 0]).all()  # the left box is inverted, as the reference's
    np.testing.assert_allclose(out["hand_boxes_px256"].numpy(), expected, atol=1e-3)

    bundle_dir = root / "bundle"
    if not (bundle_dir / "manifest.json").is_file():
        import_official(root / "hoitg_behave.pth.tar", root / "smplh", root / "base_data", bundle_dir)
    rt = Runtime(Bundle.load(bundle_dir), threads=2)
    onnx_boxes = rt.run(image.numpy(), ids.numpy())["hand_boxes_px256"]
    np.testing.assert_allclose(onnx_boxes, expected, atol=2e-3)
