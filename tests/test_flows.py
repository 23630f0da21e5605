"""The Prefect flows against a real local Prefect server (SQLite, temporary PREFECT_HOME), and prefect.yaml."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import yaml

prefect = pytest.importorskip("prefect")

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _post(api: str, path: str, body: dict) -> list | dict:
    req = urllib.request.Request(f"{api}{path}", data=json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read())


def _get(api: str, path: str) -> dict:
    with urllib.request.urlopen(f"{api}{path}", timeout=30) as r:
        return json.loads(r.read())


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    from flows.serve import wait_healthy

    home = tmp_path_factory.mktemp("prefect-home")
    port = _free_port()
    api = f"http://127.0.0.1:{port}/api"
    env = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_API_URL": api, "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
           "DO_NOT_TRACK": "1", "PREFECT_SERVER_UI_ENABLED": "false", "PREFECT_LOGGING_LEVEL": "WARNING"}
    log = open(home / "server.log", "wb")  # noqa: SIM115 - closed below
    proc = subprocess.Popen([str(Path(sys.executable).with_name("prefect")), "server", "start", "--host", "127.0.0.1",
                             "--port", str(port), "--no-ui"], env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        wait_healthy(api, 150, proc)
        yield api, env
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


def _archive(data: Path) -> str:
    """A patrol with one archived target (a change painted in) and one planned target never archived."""
    from rephoto.archive import Archive, TargetRecord

    rng = np.random.default_rng(3)
    target = (rng.random((60, 80, 3)) * 200 + 20).astype(np.uint8)
    current = target.copy()
    current[20:40, 30:60] = 10
    mask = np.zeros((60, 80), bool)
    mask[20:40, 30:60] = True
    ar = Archive(data / "archive")
    pid = ar.new_patrol("flow test", site="indoor", targets=["gauge_1", "valve_1"])
    ar.save_target(pid, TargetRecord("gauge_1", target, current, name="Gauge", aligned_rgb=current,
                                     e_kpa_history=[{"stage": "stage1", "e_kpa": 9.0},
                                                    {"stage": "final", "e_kpa": 1.5}],
                                     e_kpa_stage1=9.0, e_kpa_final=1.5, change_mask=mask,
                                     change_score_map=mask.astype(np.float32), change_score=float(mask.mean()),
                                     regions=[{"bbox": [30, 20, 30, 20], "area": 600, "score": 1.0}]))
    ar.finish_patrol(pid, "partial")
    return pid


def test_report_flow_runs_on_a_real_prefect_server_and_leaves_artifacts(server, tmp_path):
    api, env = server
    pid = _archive(tmp_path / "data")
    code = textwrap.dedent(f"""
        import json
        from flows.report import report
        out = report(patrol_id="latest", data={str(tmp_path / "data")!r}, reports={str(tmp_path / "reports")!r})
        print("RESULT " + json.dumps(out, default=str))
    """)
    t0 = time.monotonic()
    run = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    out = json.loads(next(line for line in run.stdout.splitlines() if line.startswith("RESULT "))[7:])
    assert out["patrol_id"] == pid and Path(out["report"]).is_file()
    assert [r["target"] for r in out["rows"]] == ["gauge_1", "valve_1"]
    print(f"flow run through the server in {time.monotonic() - t0:.0f} s")

    runs = _post(api, "/flow_runs/filter", {"limit": 50})
    ours = [r for r in runs if _get(api, f"/flows/{r['flow_id']}")["name"] == "report"]
    assert len(ours) == 1 and ours[0]["state"]["type"] == "COMPLETED"
    assert ours[0]["parameters"]["patrol_id"] == "latest"
    arts = _post(api, "/artifacts/filter", {"limit": 50})
    by_key = {a["key"]: a for a in arts if a.get("key")}
    table, link = by_key["flow-test-targets"], by_key["flow-test-report"]
    assert table["type"] == "table" and table["flow_run_id"] == ours[0]["id"]
    data = table["data"] if isinstance(table["data"], list) else json.loads(table["data"])
    rows = {r["target"]: r for r in data}
    assert rows["gauge_1"]["success"] is True and rows["gauge_1"]["e_kpa_final"] == 1.5
    assert rows["gauge_1"]["change_score"] == pytest.approx(0.125) and rows["valve_1"]["status"] == "missing"
    assert link["flow_run_id"] == ours[0]["id"] and Path(out["report"]).resolve().as_uri() in str(link["data"])


def test_prefect_yaml_declares_scheduled_deployments_of_loadable_flows():
    from prefect.client.schemas.schedules import CronSchedule
    from prefect.flows import load_flow_from_entrypoint

    spec = yaml.safe_load((REPO / "prefect.yaml").read_text())
    deps = spec["deployments"]
    names = {(d["entrypoint"].rsplit(":", 1)[1], d["name"]) for d in deps}
    assert {("patrol", "demo-indoor"), ("patrol", "demo-yard"), ("update_map", "demo-indoor"),
            ("report", "latest")} <= names
    flows = {}
    cwd = os.getcwd()
    os.chdir(REPO)
    try:
        for d in deps:
            ep = d["entrypoint"]
            if ep not in flows:
                flows[ep] = load_flow_from_entrypoint(ep)
            assert flows[ep].name == ep.rsplit(":", 1)[1]
            for key in d["parameters"]:
                assert key in flows[ep].parameters.properties, (ep, key)
            if "mission" in d["parameters"]:
                assert (REPO / d["parameters"]["mission"]).is_file()
            for s in d.get("schedules", []):
                CronSchedule(cron=s["cron"], timezone=s.get("timezone"))  # raises on a bad cron
    finally:
        os.chdir(cwd)
    patrols = [d for d in deps if d["entrypoint"].endswith(":patrol")]
    assert all(d["schedules"] and d["work_pool"]["name"] == "rephoto-local" for d in patrols)
    assert len({d["work_pool"]["work_queue_name"] for d in patrols}) == len(patrols)  # one queue per drone
