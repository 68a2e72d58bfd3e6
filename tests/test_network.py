"""The HOI-TG network: sizes, outputs, gradients, determinism, configuration."""
import json
import subprocess
import sys

import pytest
import torch

from hoitg.model.network.hoi_tg import HOITG, build_network, count_params, example_inputs, get_config, per_module_params


def test_paper_config_has_the_reference_parameter_count():
    net = build_network("paper", "smplh")
    assert count_params(net) == 110_724_233
    p = per_module_params(net)
    # reference per-module counts (shared/reference, used layers only)
    assert p["init_stage.backbone"] == 23_515_584 and p["init_stage.hand_roi_net"] == 23_508_032
    assert p["init_stage.box_net"] == 11_439_622 and p["tgformer.Transformer_layer1"] == 25_206_784
    assert p["tgformer.ographResBlock2"] == 1_323_008


def test_cli_info_reports_total():
    out = subprocess.run([sys.executable, "-m", "hoitg.cli", "info", "--config", "lite", "--body", "anny", "--json"],
                         capture_output=True, text=True, check=True)
    info = json.loads(out.stdout)
    assert info["tokens"] == {"joints": 73, "human": 431, "object": 64}
    assert info["params"]["total"] == sum(v for k, v in info["params"].items() if k != "total")
    assert info["gmacs"] > 1


@pytest.mark.parametrize("batch", [1, 3])
def test_output_shapes_and_rotation(lite_net, batch):
    with torch.no_grad():
        out = lite_net(*example_inputs(lite_net, batch))
    assert out["human_vertices"].shape == (batch, 13718, 3)
    assert out["human_vertices_431"].shape == (batch, 431, 3)
    assert out["human_joints"].shape == (batch, 73, 3)
    assert out["object_keypoints_refined"].shape == (batch, 64, 3)
    assert out["object_translation"].shape == (batch, 3)
    r = out["object_rotation"]
    assert torch.allclose(r @ r.transpose(1, 2), torch.eye(3).expand(batch, 3, 3), atol=1e-5)
    assert torch.allclose(torch.det(r), torch.ones(batch), atol=1e-5)


def test_zero_masks_are_accepted_and_deterministic(lite_net):
    image, ids, kps, adj = example_inputs(lite_net, 2)
    image[:, 3:] = 0  # the paper's "w/o seg." mode
    with torch.no_grad():
        a = lite_net(image, ids, kps, adj)
        b = lite_net(image, ids, kps, adj)
    assert torch.isfinite(a["human_vertices"]).all()
    assert torch.equal(a["human_vertices"], b["human_vertices"])
    assert torch.equal(a["object_rotation"], b["object_rotation"])


def test_object_rotation_is_the_fit_of_the_template_to_the_refined_keypoints(lite_net):
    from hoitg.model.network.geometry import procrustes

    image, ids, kps, adj = example_inputs(lite_net, 1)
    with torch.no_grad():
        out = lite_net(image, ids, kps, adj)
        _, r, t = procrustes(kps.double(), out["object_keypoints_refined"].double(), scale=True)
    assert torch.allclose(out["object_rotation"].double(), r, atol=1e-4)


def test_every_parameter_gets_a_gradient():
    from hoitg.model.network.geometry import rot6d_to_matrix
    from hoitg.model.training.losses import HOITGLoss

    from conftest import randomise_encoder_head

    torch.manual_seed(0)
    net = randomise_encoder_head(build_network("lite", "anny")).train()
    image, ids, kps, adj = example_inputs(net, 2)
    pose6d, betas = torch.randn(2, 52, 6), torch.randn(2, 10)
    with torch.no_grad():
        body = net.body(betas, pose6d)
    loss_fn = HOITGLoss(net)
    # hand joints inside the predicted hand boxes (truncated joints are not supervised)
    with torch.no_grad():
        boxes = net(image, ids, kps, adj)["hand_boxes_px256"]
    joints_2d = torch.rand(2, 73, 2) - 0.5
    for h in range(2):
        centre = (boxes[:, h, :2] + boxes[:, h, 2:]) / 2 / 256 - 0.5
        joints_2d[:, loss_fn.hand_idx[h]] = centre[:, None] + 0.01 * torch.randn(2, 20, 2)
    targets = dict(vertices=body["vertices"], joints=body["joints"], joints_2d=joints_2d,
                   pose6d=pose6d, betas=betas, object_rotation=rot6d_to_matrix(torch.randn(2, 6)),
                   object_translation=torch.randn(2, 3), object_keypoints=kps,
                   hand_boxes_px256=torch.tensor([[[50, 60, 90, 100], [150, 60, 190, 100.0]]]).expand(2, 2, 4))
    terms = loss_fn(net(image, ids, kps, adj), targets)
    assert set(terms) >= {"vertices_full", "edge_length", "object_vertices", "hand_boxes", "total"}
    terms["total"].backward()
    dead = [n for n, p in net.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert dead == []


@pytest.mark.parametrize("blocks", [(1,), (3,), (1, 2, 3)])
def test_object_graph_block_placement(blocks):
    from hoitg.model.body import load_body_model
    from hoitg.model.network.mesh_hierarchy import hierarchy_for

    body = load_body_model("anny")
    h = hierarchy_for(body)
    base = HOITG(get_config("lite"), body, h)
    moved = HOITG(get_config("lite", object_graph_blocks=blocks), body, h)
    names = {n.split(".")[1] for n, _ in moved.tgformer.named_parameters(prefix="t")}
    assert {f"ographResBlock{b}" for b in blocks} == {n for n in names if n.startswith("ograph")}
    dims = get_config("lite").encoder_dims
    per_block = {i + 1: 4 * (2 * d + d * d // 2 + d // 2 + (d // 2) ** 2 + d // 2 + d // 2 * d + d + 4 * d // 2)
                 for i, d in enumerate(dims)}
    # graph block params: LN(d) + lin1 + LN(d/2) + conv + LN(d/2) + lin2, four layers a block
    expected = sum(per_block[b] for b in blocks) - per_block[2]
    assert count_params(moved) - count_params(base) == expected


def test_untrained_residual_encoder_returns_the_init_meshes():
    """lite refines by residual: before training, the refined joints, object keypoints and meshes
    (full, 1723 and 431 vertices) are the init stage's; the paper's encoder is not residual."""
    torch.manual_seed(0)
    net = build_network("lite", "anny").eval()
    x = example_inputs(net, 2)
    with torch.no_grad():
        out = net(*x)
    assert torch.equal(out["human_joints"], out["init_joints"])
    assert torch.equal(out["object_keypoints_refined"], out["object_keypoints_init"])
    assert torch.equal(out["human_vertices"], out["init_vertices"])
    assert torch.allclose(out["human_vertices_1723"], net.down_1723(out["init_vertices"]), atol=1e-6)
    assert torch.allclose(out["human_vertices_431"], net.down_431(net.down_1723(out["init_vertices"])), atol=1e-6)
    assert not get_config("paper").refine_residual
