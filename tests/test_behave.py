"""The BEHAVE converter on a tiny made-up folder in BEHAVE's layout (never real data): the
converted camera-frame body and object equal an independent computation with smplx."""
import json
import pickle

import cv2
import numpy as np
import pytest
import torch

from hoitg.core.common.geometry import axis_angle_to_matrix
from test_body import make_fake_smplh

W, H = 800, 600
SEQ = "Date01_Sub01_backpack_hand"


def rot_y(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


@pytest.fixture(scope="module")
def behave(tmp_path_factory):
    root = tmp_path_factory.mktemp("behave")
    rng = np.random.default_rng(3)
    make_fake_smplh(root / "smplh", rng)
    r_ext, t_ext = rot_y(30), np.array([0.1, -0.05, 0.2])
    for k in (0, 1):
        d = root / "calibs" / "Date01" / "config" / str(k)
        d.mkdir(parents=True)
        r = r_ext if k == 1 else np.eye(3)
        (d / "config.json").write_text(json.dumps({"rotation": r.reshape(-1).tolist(), "translation": t_ext.tolist()}))
        d = root / "calibs" / "intrinsics" / str(k)
        d.mkdir(parents=True)
        (d / "calibration.json").write_text(json.dumps({"color": {"fx": 700.0, "fy": 690.0, "cx": 410.0, "cy": 295.0}}))
    seq = root / "sequences" / SEQ
    seq.mkdir(parents=True)
    (seq / "info.json").write_text(json.dumps({"cat": "backpack", "gender": "male", "config": "Date01",
                                               "kinects": [0, 1]}))
    fits = []
    for t in range(3):
        f = seq / f"t{t:04d}.000"
        (f / "person" / "fit02").mkdir(parents=True)
        (f / "backpack" / "fit01").mkdir(parents=True)
        for k in (0, 1):
            cv2.imwrite(str(f / f"k{k}.color.jpg"), (rng.random((H, W, 3)) * 255).astype(np.uint8))
            hm = np.zeros((H, W), np.uint8)
            hm[100:500, 300:450] = 255
            om = np.zeros((H, W), np.uint8)
            om[300:450, 420:560] = 255
            cv2.imwrite(str(f / f"k{k}.person_mask.jpg"), hm)
            cv2.imwrite(str(f / f"k{k}.obj_rend_mask.jpg"), om)
        person = {"pose": rng.normal(0, 0.2, 156), "betas": rng.normal(0, 1, 10), "trans": np.array([0.2, 0.1, 2.5])}
        obj = {"angle": np.array([0.1, 0.5 + 0.1 * t, -0.2]), "trans": np.array([0.4, 0.3, 2.3])}
        pickle.dump(person, open(f / "person" / "fit02" / "person_fit.pkl", "wb"))
        pickle.dump(obj, open(f / "backpack" / "fit01" / "backpack_fit.pkl", "wb"))
        fits.append((person, obj))
    (root / "split.json").write_text(json.dumps({"train": [SEQ], "test": []}))
    return root, r_ext, t_ext, fits


def test_behave_frames_convert_to_the_camera_frame(behave, tmp_path):
    smplx = pytest.importorskip("smplx")
    from hoitg.core.bundle.catalog import load_catalog
    from hoitg.model.data.behave import convert
    from hoitg.model.body import load_body_model
    from hoitg.model.data.dataset import SynthDataset

    root, r_ext, t_ext, fits = behave
    meta = convert(root, tmp_path / "out", root / "smplh", split="train", kinects=(1,))
    assert meta["last_run"] == {"made": 3, "failed": 0} and meta["body"] == "smplh"
    ref = smplx.create(str(root), model_type="smplh", gender="neutral", num_betas=10, use_pca=False,
                       flat_hand_mean=False, ext="npz")
    body = load_body_model("smplh", root / "smplh")
    tmpl = load_catalog()["backpack"]
    for i, (person, obj) in enumerate(fits):
        gt = np.load(tmp_path / "out" / "samples" / f"{i:06d}.npz")
        p = torch.tensor(person["pose"], dtype=torch.float32)[None]
        world = ref(betas=torch.tensor(person["betas"], dtype=torch.float32)[None], global_orient=p[:, :3],
                    body_pose=p[:, 3:66], left_hand_pose=p[:, 66:111], right_hand_pose=p[:, 111:],
                    transl=torch.tensor(person["trans"], dtype=torch.float32)[None]).vertices[0].double().numpy()
        expected = (world - t_ext) @ r_ext  # world -> camera 1: R^T (x - t)
        with torch.no_grad():
            ours = body(torch.from_numpy(gt["betas"][None]), torch.from_numpy(gt["pose"][None]))["vertices"][0].numpy()
        assert np.abs(ours + gt["pelvis_cam"] - expected).max() < 1e-4
        # the object: BEHAVE moves the template centred on its mean
        v = tmpl.vertices
        exp_o = ((v - v.mean(0)) @ axis_angle_to_matrix(obj["angle"]).T + obj["trans"] - t_ext) @ r_ext
        got_o = v @ gt["object_rotation"].T + gt["object_translation"]
        assert np.abs(got_o - exp_o).max() < 1e-5
        # photos downscaled to 640 wide, intrinsics with them; 2D joints are the projections
        assert np.allclose(gt["K"], [[560, 0, 328], [0, 552, 236], [0, 0, 1]])
        proj = gt["joints_cam"][:, :2] / gt["joints_cam"][:, 2:] * [560, 552] + [328, 236]
        assert np.allclose(gt["joints_2d"], proj, atol=1e-3)
    m = cv2.imread(str(tmp_path / "out" / "samples" / "000000_human.png"), 0)
    assert m.shape == (480, 640) and m[85:395, 245:355].all() and not m[:70].any()
    # the training dataset reads it like a synthetic folder
    ds = SynthDataset(tmp_path / "out", num_vertices=6890)
    s = ds[0]
    assert s["image"].shape == (5, 512, 512) and s["contacts"].shape == (6890,)


def test_behave_layout_errors_name_the_file(behave, tmp_path):
    from hoitg.model.data.behave import BehaveError, convert, list_frames

    root = behave[0]
    with pytest.raises(BehaveError, match="sequences not found"):
        list_frames(tmp_path)
    with pytest.raises(BehaveError, match="no 'val' list"):
        list_frames(root, split="val")
    assert len(list_frames(root, kinects=(0, 1), every=2)) == 4  # frames 0 and 2, two cameras
    # a frame without its object fit is skipped with a warning, the others convert
    bad = root.parent / "behave_bad"
    import shutil

    shutil.copytree(root, bad)
    shutil.rmtree(bad / "sequences" / SEQ / "t0001.000" / "backpack")
    meta = convert(bad, tmp_path / "o", bad / "smplh", kinects=(1,))
    assert meta["last_run"] == {"made": 2, "failed": 1}


def write_annotation_set(root, rng, dataset, n=2):
    """A made-up CONTHO-style annotation file and photos/masks in the data set's layout."""
    images, anns, fits = [], [], []
    r_cam = rot_y(-20)
    t_cam = np.array([0.05, 0.1, 0.3])
    for i in range(n):
        if dataset == "behave":
            name = f"Date02_Sub02_backpack_hand/t{i:04d}.000/k1.color.jpg"
            photo = root / name
            masks = (photo.with_name("k1.person_mask.jpg"), photo.with_name("k1.obj_rend_mask.jpg"))
        else:
            name = f"sub01/obj01/seg01/Frames_Cam1/color/{i:05d}.jpg"
            photo = root / name
            masks = (photo.parent.parent / "mask" / f"{i:05d}_human.png",
                     photo.parent.parent / "mask" / f"{i:05d}_object.png")
        photo.parent.mkdir(parents=True, exist_ok=True)
        masks[0].parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(photo), (rng.random((H, W, 3)) * 255).astype(np.uint8))
        hm = np.zeros((H, W), np.uint8)
        hm[100:500, 300:450] = 255
        om = np.zeros((H, W), np.uint8)
        om[300:450, 420:560] = 255
        cv2.imwrite(str(masks[0]), hm)
        cv2.imwrite(str(masks[1]), om)
        cam = {"focal": [700.0, 690.0], "princpt": [410.0, 295.0]}
        if i == 1:  # one image with an extrinsic, one without (InterCap's and BEHAVE's files differ)
            cam.update(R=r_cam.tolist(), t=t_cam.tolist())
        images.append({"id": 10 + i, "file_name": name, "height": H, "width": W, "cam_param": cam})
        sp = {"pose": rng.normal(0, 0.2, 156).tolist(), "shape": rng.normal(0, 1, 10).tolist(),
              "trans": [0.1, 0.2, 2.4]}
        op = {"pose": [0.2, 0.4 + 0.1 * i, -0.1], "trans": [0.3, 0.25, 2.2], "name": "backpack"}
        anns.append({"id": 100 + i, "image_id": 10 + i, "bbox": [300, 100, 260, 400], "h2d_keypoints": [],
                     "h3d_keypoints": [], "h_contacts": [], "o_contacts": [], "smpl_param": sp, "obj_param": op})
        fits.append((sp, op, (r_cam, t_cam) if i == 1 else (np.eye(3), np.zeros(3))))
    path = root / f"{dataset}_train.json"
    path.write_text(json.dumps({"images": images, "annotations": anns}))
    return path, fits


@pytest.mark.parametrize("dataset", ["behave", "intercap"])
def test_contho_annotations_convert_to_the_camera_frame(behave, tmp_path, dataset):
    """`hoitg behave --annotations` / `hoitg intercap`: camera-frame vertices equal smplx's own
    forward moved by the image's camera parameters, the object its template moved by its pose."""
    import subprocess
    import sys

    smplx = pytest.importorskip("smplx")
    from hoitg.core.bundle.catalog import load_catalog
    from hoitg.model.body import load_body_model

    smplh_root = behave[0]
    rng = np.random.default_rng(11)
    data = tmp_path / "data"
    ann, fits = write_annotation_set(data, rng, dataset)
    cmd = [sys.executable, "-m", "hoitg.cli", dataset, "--root", str(data), "--annotations", str(ann),
           "--smplh-dir", str(smplh_root / "smplh"), "--out", str(tmp_path / "out")]
    out = subprocess.run(cmd, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == {"made": 2, "failed": 0}
    ref = smplx.create(str(smplh_root), model_type="smplh", gender="neutral", num_betas=10, use_pca=False,
                       flat_hand_mean=False, ext="npz")
    body = load_body_model("smplh", smplh_root / "smplh")
    tmpl = load_catalog()["backpack"]
    for i, (sp, op, (r, t)) in enumerate(fits):
        gt = np.load(tmp_path / "out" / "samples" / f"{i:06d}.npz")
        p = torch.tensor(sp["pose"], dtype=torch.float32)[None]
        world = ref(betas=torch.tensor(sp["shape"], dtype=torch.float32)[None], global_orient=p[:, :3],
                    body_pose=p[:, 3:66], left_hand_pose=p[:, 66:111], right_hand_pose=p[:, 111:],
                    transl=torch.tensor(sp["trans"], dtype=torch.float32)[None]).vertices[0].double().numpy()
        expected = world @ r.T + t
        with torch.no_grad():
            ours = body(torch.from_numpy(gt["betas"][None]), torch.from_numpy(gt["pose"][None]))["vertices"][0].numpy()
        assert np.abs(ours + gt["pelvis_cam"] - expected).max() < 1e-4
        exp_o = (tmpl.vertices @ axis_angle_to_matrix(np.array(op["pose"])).T + op["trans"]) @ r.T + t
        got_o = tmpl.vertices @ gt["object_rotation"].T + gt["object_translation"]
        assert np.abs(got_o - exp_o).max() < 1e-5
        assert np.allclose(gt["K"], [[560, 0, 328], [0, 552, 236], [0, 0, 1]])  # 800 -> 640 wide


def test_annotation_errors_name_what_is_wrong(behave, tmp_path):
    from hoitg.model.data.annotations import convert_annotations
    from hoitg.model.data.behave import BehaveError

    smplh = behave[0] / "smplh"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"images": []}))
    with pytest.raises(BehaveError, match="needs 'images' and 'annotations'"):
        convert_annotations(tmp_path, bad, tmp_path / "o", smplh, "intercap")
    ann, _ = write_annotation_set(tmp_path / "d", np.random.default_rng(0), "intercap", n=1)
    db = json.loads(ann.read_text())
    db["annotations"][0]["obj_param"]["name"] = "frisbee"
    ann.write_text(json.dumps(db))
    meta = convert_annotations(tmp_path / "d", ann, tmp_path / "o2", smplh, "intercap")
    assert meta["last_run"] == {"made": 0, "failed": 1}  # skipped with the reason logged
    with pytest.raises(ValueError, match="--smplh-dir"):
        convert_annotations(tmp_path / "d", ann, tmp_path / "o3", None, "intercap")
