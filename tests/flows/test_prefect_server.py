"""A standing Prefect server (``runner.prefect_api_url``): a batch run against it shows up in its API,
one flow run per batch and per scene, a task run per scene and per step."""

import os
import signal
import socket
import subprocess
import sys
import time

import httpx
import pytest

from flows.config import ROOT
from tests.flows.conftest import SMALL


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def prefect_server_process(tmp_path):
    port = _free_port()
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect_home"), "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    env.pop("PREFECT_API_URL", None)
    server = subprocess.Popen([os.path.join(os.path.dirname(sys.executable), "prefect"), "server", "start", "--host", "127.0.0.1",
                               "--port", str(port), "--no-ui"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              start_new_session=True)  # fmt: skip
    url = f"http://127.0.0.1:{port}/api"
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            assert server.poll() is None, server.communicate()[0].decode()
            try:
                if httpx.get(f"{url}/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.5)
        else:
            raise TimeoutError("prefect server did not answer /api/health in 120 s")
        yield url
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()


@pytest.mark.slow
def test_a_batch_against_a_standing_server_is_listed_in_its_api(prefect_server_process, tmp_path):
    url = prefect_server_process
    cmd = [sys.executable, "-m", "flows.cli", "batch", *SMALL, "batch.seeds=[0,1]", "batch.runner=threads", "batch.workers=2",
           f"runner.prefect_api_url={url}", f"paths.store={tmp_path / 'store'}", f"paths.outputs={tmp_path / 'out'}"]  # fmt: skip
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "scenes: 2 ok, 0 failed" in out.stdout

    flows = {f["id"]: f["name"] for f in httpx.post(f"{url}/flows/filter", json={}).json()}
    runs = httpx.post(f"{url}/flow_runs/filter", json={}).json()
    names = sorted(flows[r["flow_id"]] for r in runs)
    assert names == ["reconstruct_batch", "reconstruct_scene", "reconstruct_scene"]
    assert {r["state_type"] for r in runs} == {"COMPLETED"}
    tasks = {t["name"]: t["state_type"] for t in httpx.post(f"{url}/task_runs/filter", json={"limit": 200}).json()}
    for scene in ("room0000", "room0001"):
        assert tasks[f"scene/{scene}"] == "COMPLETED"
        for step in ("frames", "poses", "tsdf", "score", "labels"):
            assert tasks[f"{scene}/{step}"] == "COMPLETED", (scene, step)
