"""Clients a user would reach for, against a running server with an API key: a Python client generated from
/openapi.json (openapi-python-client) and the Open Inference Protocol's own client (tritonclient's HTTP one)."""
import base64
import importlib
import json
import subprocess
import sys
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from test_service import start_server

KEY = "client-test-key"


@pytest.fixture(scope="module")
def keyed_server():
    from hoitg.service.settings import default_export_dir

    proc, url = start_server(default_export_dir(), api_key=KEY)
    yield url
    proc.terminate()
    proc.wait(10)


@pytest.fixture(scope="module")
def scene(tiny_data):
    from hoitg.core.bundle.catalog import load_catalog
    from hoitg.model.data.dataset import SynthDataset

    img, hm, om, gt = SynthDataset(tiny_data).load_raw(1)
    enc = lambda a: cv2.imencode(".png", a)[1].tobytes()  # noqa: E731
    return {"image": cv2.imencode(".jpg", img[..., ::-1])[1].tobytes(), "human_mask": enc(hm.astype(np.uint8) * 255),
            "object_mask": enc(om.astype(np.uint8) * 255), "object": load_catalog().names[int(gt["object_id"])]}


def v1_answer(url, scene, refine="object"):
    files = {k: (k, scene[k]) for k in ("image", "human_mask", "object_mask")}
    r = httpx.post(url + "/v1/reconstruct", files=files, data={"object": scene["object"], "refine": refine},
                   params={"include": "vertices"}, headers={"X-API-Key": KEY}, timeout=60)
    assert r.status_code == 200, r.text
    return r.json()


def test_a_generated_client_gets_the_json_and_the_glb(keyed_server, scene, tmp_path):
    """openapi-python-client builds a client from the server's own /openapi.json; its typed calls get the JSON
    answer (refine an enum) and the GLB (its own operation), with the API key as a bearer token."""
    spec = httpx.get(keyed_server + "/openapi.json").json()
    assert spec["components"]["securitySchemes"]["Bearer"] == {"type": "http", "scheme": "bearer"}
    (tmp_path / "openapi.json").write_text(json.dumps(spec))
    gen = Path(sys.executable).with_name("openapi-python-client")
    r = subprocess.run([str(gen), "generate", "--path", str(tmp_path / "openapi.json"), "--meta", "none",
                        "--output-path", str(tmp_path / "hoitg_client")], capture_output=True, text=True,
                       timeout=300, cwd=tmp_path)
    assert r.returncode == 0 and (tmp_path / "hoitg_client" / "api" / "reconstruct" / "reconstruct_glb.py").exists(), \
        r.stdout + r.stderr
    assert "Cannot parse" not in r.stdout + r.stderr, r.stdout + r.stderr  # no operation was left out
    sys.path.insert(0, str(tmp_path))
    try:
        client_mod = importlib.import_module("hoitg_client")
        from hoitg_client.api.objects import objects
        from hoitg_client.api.reconstruct import reconstruct, reconstruct_glb
        from hoitg_client.models import Answer, BodyReconstruct, BodyReconstructGlb, ErrorBody, RefineMode
        from hoitg_client.types import File

        client = client_mod.AuthenticatedClient(base_url=keyed_server, token=KEY, timeout=httpx.Timeout(60))
        names = [o.name for o in objects.sync(client=client)]
        assert scene["object"] in names and len(names) == 20
        files = {k: File(payload=scene[k], file_name=k) for k in ("image", "human_mask", "object_mask")}
        a = reconstruct.sync(client=client, body=BodyReconstruct(object_=scene["object"], **files),
                             refine=RefineMode.OBJECT)
        assert isinstance(a, Answer), a
        want = v1_answer(keyed_server, scene)
        assert np.allclose(a.object_.rotation, want["object"]["rotation"], atol=1e-9)
        glb = reconstruct_glb.sync(client=client, body=BodyReconstructGlb(
            object_=scene["object"], **{k: File(payload=scene[k], file_name=k) for k in files}), refine=RefineMode.OBJECT)
        raw = glb.payload.read()
        assert raw[:4] == b"glTF"
        n = int.from_bytes(raw[12:16], "little")
        assert np.allclose(json.loads(raw[20:20 + n])["extras"]["object_rotation"], want["object"]["rotation"])
        # without the key: the 401's message, typed
        anon = client_mod.Client(base_url=keyed_server, timeout=httpx.Timeout(60))
        refused = objects.sync(client=anon)
        assert isinstance(refused, ErrorBody) and "API key" in refused.detail
    finally:
        sys.path.remove(str(tmp_path))
        for m in [m for m in sys.modules if m == "hoitg_client" or m.startswith("hoitg_client.")]:
            del sys.modules[m]


def test_tritonclient_infers_r_t_meshes_and_the_glb(keyed_server, scene):
    """tritonclient's HTTP client (binary tensors by default) against /v2/models/default/infer and the
    /versions/{v} form: R, T and the meshes as FP32, the GLB as BYTES, equal to /v1's answer; its errors are
    v2's {"error"}."""
    import tritonclient.http as triton
    from tritonclient.utils import InferenceServerException

    c = triton.InferenceServerClient(keyed_server.removeprefix("http://"), network_timeout=120.0,
                                     connection_timeout=60.0)
    auth = lambda: {"X-API-Key": KEY}  # noqa: E731 (a fresh dict a call: tritonclient adds its own headers to it)
    assert c.is_server_live(headers=auth()) and c.is_model_ready("default", headers=auth())
    meta = c.get_model_metadata("default", headers=auth())
    assert {t["name"]: t["datatype"] for t in meta["inputs"]}["image"] == "BYTES"
    assert {"object_rotation", "object_translation", "glb"} <= {t["name"] for t in meta["outputs"]}

    def tensor(name, value, binary=True):
        t = triton.InferInput(name, [1], "BYTES")
        t.set_data_from_numpy(np.array([value], dtype=np.object_), binary_data=binary)
        return t

    inputs = [tensor("image", scene["image"]), tensor("object", scene["object"].encode()),
              tensor("human_mask", scene["human_mask"]), tensor("object_mask", scene["object_mask"])]
    outputs = [triton.InferRequestedOutput(n) for n in ("object_rotation", "object_translation", "human_vertices",
                                                         "object_vertices", "glb", "answer")]
    want = v1_answer(keyed_server, scene)
    for version in ("", meta["versions"][0]):
        r = c.infer("default", inputs, model_version=version, outputs=outputs, headers=auth(),
                    parameters={"refine": "object"})
        assert np.allclose(r.as_numpy("object_rotation"), want["object"]["rotation"], atol=1e-6)
        assert np.allclose(r.as_numpy("object_translation"), want["object"]["translation"], atol=1e-6)
        assert np.allclose(r.as_numpy("human_vertices"), want["human"]["vertices"], atol=1e-4)
        assert np.allclose(r.as_numpy("object_vertices"), want["object"]["vertices"], atol=1e-4)
        glb = r.as_numpy("glb")[0]
        assert glb[:4] == b"glTF"
        assert json.loads(r.as_numpy("answer")[0])["object"]["name"] == scene["object"]
    # plain JSON tensors (no binary extension): the files as base64 strings, the outputs as JSON data
    r = httpx.post(keyed_server + "/v2/models/default/infer", headers=auth(), timeout=60, json={
        "id": "plain-1", "parameters": {"refine": "object"},
        "inputs": [{"name": "image", "datatype": "BYTES", "shape": [1],
                    "data": [base64.b64encode(scene["image"]).decode()]},
                   {"name": "object", "datatype": "BYTES", "shape": [1], "data": [scene["object"]]},
                   *[{"name": k, "datatype": "BYTES", "shape": [1], "data": [base64.b64encode(scene[k]).decode()]}
                     for k in ("human_mask", "object_mask")]],
        "outputs": [{"name": "object_rotation"}, {"name": "glb"}]})
    assert r.status_code == 200 and r.headers["content-type"] == "application/json", r.text
    body = r.json()
    assert body["id"] == "plain-1" and body["model_name"] == "default"
    rot = next(o for o in body["outputs"] if o["name"] == "object_rotation")
    assert rot["shape"] == [3, 3] and np.allclose(np.reshape(rot["data"], (3, 3)), want["object"]["rotation"], atol=1e-6)
    glb = next(o for o in body["outputs"] if o["name"] == "glb")
    assert base64.b64decode(glb["data"][0])[:4] == b"glTF"
    # errors: v2's shape, and tritonclient shows the message
    with pytest.raises(InferenceServerException, match="unknown model 'nosuch'"):
        c.infer("nosuch", inputs, headers=auth())
    with pytest.raises(InferenceServerException, match="input 'image' is missing"):
        c.infer("default", inputs[1:], headers=auth())
    with pytest.raises(InferenceServerException, match="unknown object"):
        c.infer("default", [inputs[0], tensor("object", b"no-such-object")], headers=auth())
    r = httpx.post(keyed_server + "/v2/models/default/infer", content=b"{not json", headers=auth())
    assert r.status_code == 400 and "not JSON" in r.json()["error"]
    r = httpx.post(keyed_server + "/v2/models/default/infer", content=b"{}",
                   headers={**auth(), "Inference-Header-Content-Length": "x1"})
    assert r.status_code == 400 and "JSON header's length in bytes" in r.json()["error"]
    r = httpx.post(keyed_server + "/v2/models/default/infer", json={"inputs": []})
    assert r.status_code == 401 and "API key" in r.json()["error"]
    c.close()
