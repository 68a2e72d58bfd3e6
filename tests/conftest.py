import numpy as np
import pytest
import torch


@pytest.fixture(scope="session")
def anny():
    from hoitg.model.body import load_body_model

    return load_body_model("anny")


@pytest.fixture(scope="session")
def lite_net():
    from hoitg.model.network.hoi_tg import build_network

    torch.manual_seed(0)
    return randomise_encoder_head(build_network("lite", "anny")).eval()


def randomise_encoder_head(net):
    """A fresh residual encoder's last linear is zero (it returns the init meshes); give it small
    random weights so that tests of a random network exercise the whole encoder."""
    from torch import nn

    head = getattr(net.tgformer, f"trans_linear{len(net.cfg.encoder_dims) + 1}")
    nn.init.normal_(head.weight, std=0.05)
    nn.init.normal_(head.bias, std=0.05)
    return net


@pytest.fixture(scope="session")
def lite_bundle(tmp_path_factory, lite_net):
    """A fp32 bundle of the (random) lite network, exported once for the session."""
    from hoitg.model.export.export import write_bundle

    out = tmp_path_factory.mktemp("bundles") / "lite"
    manifest = write_bundle(lite_net, out, "fp32", provenance={"trained": False}, check_parity=False)
    return out, manifest


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    """Six synthetic scenes (seed 5), made once for the session."""
    from hoitg.model.data.synth import synthesize

    out = tmp_path_factory.mktemp("synth")
    synthesize(6, out, seed=5, workers=1)
    return out


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="module")
def default_url():
    """A server on the bundled default bundle (onnxruntime), one per test module; its URL."""
    from test_service import start_server

    from hoitg.service.settings import default_export_dir

    proc, url = start_server(default_export_dir())
    yield url
    proc.terminate()
    proc.wait(10)
