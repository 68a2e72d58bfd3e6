"""Batch inference: demo layout and manifests, in-process and against a server, resumable."""
import json
import os
import subprocess
import sys

import cv2
import httpx
import numpy as np
import pytest

from hoitg.service.batch import LocalRunner, ServerRunner, load_rows, run_batch
from test_service import start_server

W, H = 1280, 720


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo")
    for sub in ("img", "mask_h", "mask_o", "bbox", "obj_name"):
        (root / sub).mkdir()
    rng = np.random.default_rng(0)
    for i, obj in enumerate(["chairblack", "yogaball", "boxlarge", "stool"]):
        img = cv2.GaussianBlur((rng.random((H, W, 3)) * 255).astype(np.uint8), (7, 7), 2)
        cv2.imwrite(str(root / "img" / f"im{i}.jpg"), img)
        hm = np.zeros((H, W), np.uint8)
        hm[100 + 20 * i:600, 400:600] = 255
        cv2.imwrite(str(root / "mask_h" / f"im{i}.jpg"), hm)
        if i != 1:  # masks are optional per image
            om = np.zeros((H, W), np.uint8)
            om[300:650, 550:800] = 255
            cv2.imwrite(str(root / "mask_o" / f"im{i}.png"), om)
        (root / "obj_name" / f"im{i}.json").write_text(json.dumps({"obj_name": [obj]}))
    (root / "bbox" / "im3.json").write_text(json.dumps({"bbox": [350, 80, 500, 600]}))
    return root


def test_in_process_and_server_give_the_same_answers(demo, lite_bundle, tmp_path):
    rows = load_rows(demo)
    assert [r.name for r in rows] == ["im0", "im1", "im2", "im3"] and rows[3].bbox == [350, 80, 500, 600]
    # refine=none on both sides: the refinement's optimiser is not a smooth function of its start, and
    # float noise between batch 3 in-process and batch 1-3 on the server moved a random-weight answer's
    # refined R by up to 13 degrees (the Ray test below compares refined answers made in equal batches: equal)
    local = run_batch(rows, LocalRunner(lite_bundle[0], 2, batch_size=3, refine="none"), tmp_path / "local",
                      progress=False)
    assert local["done"] == 4 and local["failed"] == 0
    proc, url = start_server(lite_bundle[0])
    try:
        remote = run_batch(load_rows(demo), ServerRunner(url, concurrency=3, refine="none"), tmp_path / "server",
                           progress=False)
    finally:
        proc.terminate()
        proc.wait(10)
    assert remote["done"] == 4
    import trimesh

    for i in range(4):
        a = json.loads((tmp_path / "local" / f"im{i}.json").read_text())
        b = json.loads((tmp_path / "server" / f"im{i}.json").read_text())
        # the answers agree to float noise (batch 3 in-process, batch 1-3 on the server)
        assert np.allclose(a["object"]["rotation"], b["object"]["rotation"], atol=1e-5)
        assert np.allclose(a["object"]["translation"], b["object"]["translation"], atol=1e-5)
        assert np.allclose(a["human"]["joints"], b["human"]["joints"], atol=1e-5)
        assert a["masks"]["source"] == "given" and a["refine"]["mode"] == "none"
        scene = trimesh.load(tmp_path / "local" / f"im{i}.glb")
        assert set(scene.geometry) == {"human", "object"}
    summary = json.loads((tmp_path / "local" / "summary.json").read_text())
    assert summary["latency_ms"]["p50"] > 0 and summary["images_per_s"] > 0


def test_rerun_skips_and_a_corrupt_image_is_one_failure(demo, lite_bundle, tmp_path):
    (demo / "img" / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated")
    (demo / "obj_name" / "broken.json").write_text(json.dumps({"obj_name": ["stool"]}))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "hoitg.cli", "batch", "--input", str(demo), "--out", str(out), "--export",
           str(lite_bundle[0]), "--runtime", "ort", "--quiet"]
    first = subprocess.run(cmd, capture_output=True, text=True)
    assert first.returncode == 1, first.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["done"] == 4 and s["failed"] == 1 and s["failures"][0]["name"] == "broken"
    assert "corrupt" in s["failures"][0]["reason"]
    second = subprocess.run(cmd, capture_output=True, text=True)
    assert "0 done, 4 skipped" in second.stdout
    assert [p.name for p in out.glob(".*")] == [".done"]  # the completion records; no temporary files
    assert sorted(p.name for p in (out / ".done").iterdir()) == [f"im{i}.json" for i in range(4)]
    # a GLB cut short (a full disk, a copy interrupted) is not counted done: the next run redoes it
    glb = out / "im2.glb"
    glb.write_bytes(glb.read_bytes()[:1000])
    (out / "im3.json").write_text("{")
    third = subprocess.run(cmd, capture_output=True, text=True)
    assert "2 done, 2 skipped" in third.stdout, third.stdout
    assert glb.stat().st_size > 1000 and json.loads((out / "im3.json").read_text())["object"]
    (demo / "img" / "broken.jpg").unlink()
    (demo / "obj_name" / "broken.json").unlink()


def test_manifest_validation_and_strict(tmp_path, demo, lite_bundle):
    man = tmp_path / "m.jsonl"
    man.write_text("\n".join([
        json.dumps({"image": str(demo / "img" / "im0.jpg"), "object": "chairblack"}),
        json.dumps({"image": str(demo / "img" / "nope.jpg"), "object": "chairblack"}),
        json.dumps({"image": str(demo / "img" / "im2.jpg"), "object": "sofa"}),
    ]))
    r = subprocess.run([sys.executable, "-m", "hoitg.cli", "batch", "--input", str(man), "--out", str(tmp_path / "o"),
                        "--export", str(lite_bundle[0]), "--runtime", "ort", "--strict", "--quiet"], capture_output=True, text=True)
    assert r.returncode == 2 and "nope.jpg not found" in r.stderr and "unknown object 'sofa'" in r.stderr
    assert not (tmp_path / "o" / "im0.json").exists()  # nothing ran
    csv = tmp_path / "m.csv"
    csv.write_text(f"image,object,bbox\n{demo / 'img' / 'im0.jpg'},yogaball,\"[300, 50, 600, 650]\"\n")
    rows = load_rows(csv)
    assert rows[0].object == "yogaball" and rows[0].bbox == [300, 50, 600, 650]


def test_predict_writes_an_overlay(demo, lite_bundle, tmp_path):
    r = subprocess.run([sys.executable, "-m", "hoitg.cli", "predict", "--image", str(demo / "img" / "im0.jpg"),
                        "--human-mask", str(demo / "mask_h" / "im0.jpg"), "--object", "chairblack",
                        "--export", str(lite_bundle[0]), "--out", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    ov = cv2.imread(str(tmp_path / "im0_overlay.png"))
    assert ov.shape == (H, W, 3)
    assert r.stdout.startswith("im0: chairblack at T = [")  # one line; --json prints the answer


def test_ray_mode_matches_in_process(demo, lite_bundle, tmp_path):
    pytest.importorskip("ray")
    from hoitg.service.batch import RayRunner

    rows = load_rows(demo)[:3]
    local = run_batch(rows, LocalRunner(lite_bundle[0], 1, batch_size=2), tmp_path / "local", progress=False)
    ray_sum = run_batch(load_rows(demo)[:3], RayRunner(lite_bundle[0], actors=2, batch_size=2), tmp_path / "ray",
                        progress=False)
    assert local["done"] == ray_sum["done"] == 3
    for r in rows:
        a = json.loads((tmp_path / "local" / f"{r.name}.json").read_text())
        b = json.loads((tmp_path / "ray" / f"{r.name}.json").read_text())
        assert np.allclose(a["object"]["rotation"], b["object"]["rotation"], atol=1e-5)
        assert np.allclose(a["object"]["translation"], b["object"]["translation"], atol=1e-5)
        assert (tmp_path / "ray" / f"{r.name}.glb").read_bytes()[:4] == b"glTF"


def test_sigint_finishes_what_is_in_flight(demo, lite_bundle, tmp_path):
    """Ctrl-C during a batch against a server: every answer the server gave is written (the
    server's count of 200s equals the images done), the summary says interrupted and how many
    were not started, and a re-run does only those."""
    import signal
    import time

    rows = [{"image": str(demo / "img" / f"im{i % 4}.jpg"), "object": "stool", "name": f"n{i}"} for i in range(24)]
    man = tmp_path / "m.jsonl"
    man.write_text("\n".join(json.dumps(r) for r in rows))
    proc, url = start_server(lite_bundle[0], max_batch=1, max_wait_ms=0)
    try:
        out = tmp_path / "out"
        cmd = [sys.executable, "-m", "hoitg.cli", "batch", "--input", str(man), "--out", str(out), "--server", url,
               "--concurrency", "3", "--quiet", "--refine", "none"]
        b = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        t_end = time.time() + 120
        while time.time() < t_end and not (out / ".done").is_dir():
            time.sleep(0.05)
        time.sleep(0.3)
        b.send_signal(signal.SIGINT)
        t = time.time()
        _, err = b.communicate(timeout=60)
        assert time.time() - t < 30 and b.returncode == 130, err
        assert "stopping: finishing the images in flight" in err
        s = json.loads((out / "summary.json").read_text())
        assert s["state"] == "interrupted" and 0 < s["done"] < 24 and s["failed"] == 0
        assert s["done"] + s["not_started"] == 24
        metrics = httpx.get(url + "/metrics").text
        served = sum(float(line.rsplit(" ", 1)[1]) for line in metrics.splitlines()
                     if line.startswith("hoitg_requests_total{") and 'endpoint="/v1/reconstruct"' in line
                     and 'code="200"' in line)
        assert served == s["done"]  # nothing the server answered was thrown away
        assert len(list((out / ".done").glob("*.json"))) == s["done"]
        again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert f"{24 - s['done']} done, {s['done']} skipped" in again.stdout, again.stdout
        assert json.loads((out / "summary.json").read_text())["state"] == "finished"
    finally:
        proc.terminate()
        proc.wait(10)


def test_bad_rows_are_failures_with_reasons_and_nothing_is_written_outside_out(demo, lite_bundle, tmp_path):
    """Every kind of bad row is one failure naming what is wrong (never a traceback for the job); names
    are made safe inside OUT; a symbolic link out of the input folder is refused."""
    from hoitg.cli import main

    home = tmp_path / "in"
    home.mkdir()
    img = str(demo / "img" / "im0.jpg")
    hm = str(demo / "mask_h" / "im0.jpg")
    (home / "corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated")
    cv2.imwrite(str(home / "small_mask.png"), np.full((50, 50), 255, np.uint8))
    cv2.imwrite(str(home / "empty_mask.png"), np.zeros((H, W), np.uint8))
    outside = tmp_path / "secret.jpg"
    outside.write_bytes((demo / "img" / "im0.jpg").read_bytes())
    (home / "link.jpg").symlink_to(outside)
    good = [{"image": img, "object": "stool", "name": "plain"},
            {"image": img, "object": 12, "name": "../../escape"},  # a catalog id as a number
            {"image": img, "object": "stool", "name": "/tmp/absolute"},
            {"image": img, "object": "stool", "name": "sub/dir"},
            {"image": img, "object": "stool", "name": "summary"}]
    bad = [[img, "stool"], "just a string", 5,
           {"image": 5, "object": "stool"}, {"image": img, "object": "stool", "human_mask": True},
           {"image": img, "object": "stool", "bbox": 5}, {"image": img, "object": "stool", "bbox": [1, 2, 3]},
           {"image": img, "object": "stool", "bbox": [0, 0, "a", 5]}, {"image": img, "object": "stool", "bbox": "[0,"},
           {"image": img, "object": "stool", "object_box": {"x": 1}}, {"image": img, "object": "\u00b2"},
           {"image": img, "object": ["stool"]}, {"image": img, "object": "sofa"}, {"image": img},
           {"image": "", "object": "stool"}, {"image": str(home / "nope.jpg"), "object": "stool"},
           {"image": img, "object": "stool", "contact": "elbow"}, {"image": img, "object": "stool", "name": {"a": 1}},
           {"image": str(home / "link.jpg"), "object": "stool"},
           {"image": str(home / "corrupt.jpg"), "object": "stool"},
           {"image": img, "object": "stool", "human_mask": str(home / "small_mask.png")},
           {"image": img, "object": "stool", "human_mask": hm, "object_mask": str(home / "empty_mask.png")},
           {"image": img, "object": "stool", "instances": "[{\"label\": 3"}]
    man = home / "rows.jsonl"
    man.write_text("\n".join([json.dumps(r) for r in good] + [json.dumps(r) for r in bad] + ["{not json"]))
    out = tmp_path / "out"
    before = sorted(p.name for p in tmp_path.iterdir())
    code = main(["batch", "--input", str(man), "--out", str(out), "--export", str(lite_bundle[0]), "--runtime", "ort", "--refine",
                 "none", "--quiet"])
    assert code == 1
    s = json.loads((out / "summary.json").read_text())
    assert s["done"] == 5 and s["failed"] == len(bad) + 1 and s["state"] == "finished", s
    reasons = [f["reason"] for f in s["failures"]]
    assert all(reasons) and not any("Traceback" in r for r in reasons)
    for needle in ("not an object", "image must be a path", "human_mask must be a path", "bbox must be [x, y, w, h]",
                   "object_box must be", "unknown object '\u00b2'", "object must be a catalog name", "unknown object 'sofa'",
                   "no object name", "no image path", "nope.jpg not found", "contact:", "name must be a string",
                   "symbolic link out of the input folder", "corrupt", "not JSON"):
        assert any(needle in r for r in reasons), (needle, reasons)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(before + ["out"])  # nothing beside OUT
    names = sorted(p.stem for p in out.glob("*.json") if p.name != "summary.json")
    assert names == sorted(["plain", "_.._escape", "_tmp_absolute", "sub_dir", "summary-1"]), names
    umask = os.umask(0)
    os.umask(umask)
    modes = {p.stat().st_mode & 0o777 for p in out.rglob("*") if p.is_file()}
    assert modes == {0o666 & ~umask}, modes  # as open() makes them: 0644 under the usual umask 022
    # with --follow-symlinks the link is read
    code = main(["batch", "--input", str(man), "--out", str(out), "--export", str(lite_bundle[0]), "--runtime", "ort", "--refine",
                 "none", "--quiet", "--follow-symlinks"])
    s = json.loads((out / "summary.json").read_text())
    assert not any("symbolic link" in f["reason"] for f in s["failures"]) and s["done"] == 1  # link.jpg, as 'link'


def _mount_tmpfs(path, size_kb: int) -> bool:
    path.mkdir()
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def test_a_full_or_read_only_out_stops_with_exit_3_and_a_failed_summary(demo, lite_bundle, tmp_path, monkeypatch, capsys):
    import errno

    from hoitg.cli import main
    from hoitg.service import batch

    cmd = ["batch", "--input", str(demo), "--export", str(lite_bundle[0]), "--runtime", "ort", "--refine", "none", "--quiet",
           "--batch-size", "1"]
    small = tmp_path / "small"
    if _mount_tmpfs(small, 400):  # room for the summary and about one answer (a GLB is ~600 KB... or less)
        try:
            assert main(cmd + ["--out", str(small / "out")]) == 3
            err = capsys.readouterr().err
            assert "No space left on device" in err and "run it again" in err, err
            s = json.loads((small / "out" / "summary.json").read_text())
            assert s["state"] == "failed" and s["done"] < 4
            subprocess.run(["mount", "-o", "remount,ro", str(small)], check=True)
            assert main(cmd + ["--out", str(small / "out"), "--overwrite"]) == 3
            assert "Read-only file system" in capsys.readouterr().err
        finally:
            subprocess.run(["umount", str(small)])
    else:  # no mount here: the same through a write that fails as a full disk does
        real = batch.atomic_write

        def full(path, data):
            if path.name != "summary.json" and path.suffix == ".glb":
                raise OSError(errno.ENOSPC, "No space left on device")
            return real(path, data)

        monkeypatch.setattr(batch, "atomic_write", full)
        assert main(cmd + ["--out", str(tmp_path / "out")]) == 3
        s = json.loads((tmp_path / "out" / "summary.json").read_text())
        assert s["state"] == "failed" and s["done"] == 0
