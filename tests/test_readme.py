"""The README's first commands, as a newcomer runs them: a fresh virtual environment in a copy of the
repository, the serve command exactly as written (the bundled default model), then the README's curl lines
on the shipped sample photo."""
import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]


def readme_blocks():
    return re.findall(r"```bash\n(.*?)```", (ROOT / "README.md").read_text(), re.S)


def commands(block: str) -> list[str]:
    """The block's commands: continuation lines joined, comments dropped."""
    out = []
    for line in block.replace("\\\n", " ").splitlines():
        line = re.sub(r"\s+#\s.*$", "", line).strip()
        if line and not line.startswith("#"):
            out.append(line)
    return out


@pytest.mark.skipif(shutil.which("curl") is None, reason="no curl here")
def test_the_readme_serves_the_default_and_its_curl_gets_a_glb(tmp_path):
    serve, _tests = commands(readme_blocks()[0])
    curls = commands(readme_blocks()[1])
    assert ".venv" in serve and "hoitg serve" in serve and len(curls) == 2
    # the repository as a fresh clone has it (tracked files, and new ones not ignored)
    listed = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"], cwd=ROOT,
                            capture_output=True, check=True).stdout.decode().split("\0")
    repo = tmp_path / "repo"
    for rel in filter(None, listed):
        src = ROOT / rel
        if src.is_file():
            (repo / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, repo / rel)
    from hoitg.service.bench import free_port

    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("VIRTUAL_ENV", "HOITG_"))}
    env["PATH"] = os.pathsep.join(p for p in env["PATH"].split(os.pathsep) if ".venv" not in p)
    env.update(HOITG_PORT=str(port), HOITG_RUNTIME="ort", HOITG_THREADS="2")
    log = open(tmp_path / "serve.log", "w")
    proc = subprocess.Popen(["bash", "-c", serve], cwd=repo, env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 600  # the install, then the start-up
        while time.time() < deadline:
            assert proc.poll() is None, (tmp_path / "serve.log").read_text()[-3000:]
            try:
                if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(1)
        else:
            pytest.fail("the README's serve command did not become ready: " + (tmp_path / "serve.log").read_text()[-3000:])
        assert not (repo / ".venv" / "lib" / "python3.11" / "site-packages" / "torch").exists()  # serving needs no torch
        for cmd in curls:
            cmd = cmd.replace("127.0.0.1:8000", f"127.0.0.1:{port}")
            r = subprocess.run(["bash", "-c", cmd + " -w '\\n%{http_code}'"], cwd=repo, capture_output=True,
                               timeout=120)
            status = r.stdout.rsplit(b"\n", 1)[-1]
            assert r.returncode == 0 and status == b"200", (cmd, r.stdout[-500:], r.stderr[-500:])
            if "-o answer.glb" in cmd:
                glb = (repo / "answer.glb").read_bytes()
                assert glb[:4] == b"glTF" and len(glb) > 100_000
            else:
                import json

                answer = json.loads(r.stdout.rsplit(b"\n", 1)[0])
                assert answer["object"]["name"] == "stool" and answer["masks"]["human"] == "person_model"
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(30)
        log.close()
