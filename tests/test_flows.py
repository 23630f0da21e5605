"""The Prefect flows against a real local Prefect server (SQLite, temporary PREFECT_HOME), and prefect.yaml."""

from __future__ import annotations

import contextlib
import json
import os
import signal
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


PATROL_CODE = """
import json, sys
sys.path.insert(0, {tests!r})
from pathlib import Path
import test_patrol as tp
import flows.tasks, rephoto.sitemap
from rephoto.errors import LinkError, LinkTimeout

tmp = Path({tmp!r})
flown = []

class FlakyDrone(tp.FakeDrone):
    failed_once = False

    def telemetry(self):  # the link drops once, just before the second target: nothing of it has moved
        if flown and not self.failed_once:
            self.failed_once = True
            raise LinkTimeout("no telemetry within 1 s")
        return super().telemetry()

deps = tp.deps_for(tmp, FlakyDrone(), [], flown, flown_file=tmp / "flown.txt")
fake_fly = deps.rephotograph

def fly(drone, source, loc, cal, target, *a, **kw):
    res = fake_fly(drone, source, loc, cal, target, *a, **kw)
    if target.id == "valve_1":  # it flew, then the link dropped: never retried
        raise LinkError("link dropped mid-flight")
    return res

flows.tasks.patrol_deps = deps.__class__(**{{**deps.__dict__, "rephotograph": fly}})
site_map = deps.site_map
rephoto.sitemap.update_map = lambda m, root=None, config=None, force=False: site_map(m, root, config)
from flows.patrol import patrol
out = patrol(mission=str(tp.write_mission(tmp)), data=str(tmp / "data"), reports=str(tmp / "reports"))
print("RESULT " + json.dumps(out, default=str))
"""


def test_patrol_flow_has_one_task_run_per_target_with_its_e_kpa_and_retries_only_unstarted_ones(server, tmp_path):
    api, env = server
    code = PATROL_CODE.format(tests=str(Path(__file__).parent), tmp=str(tmp_path))
    env = {**env, "PREFECT_LOGGING_LEVEL": "ERROR"}
    run = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    out = json.loads(next(line for line in run.stdout.splitlines() if line.startswith("RESULT "))[7:])
    assert {r["target"]: r["status"] for r in out["rows"]} == {"gauge_1": "ok", "gauge_2": "ok", "valve_1": "failed"}
    # the unstarted target flew once (after its retry), the one that flew and failed was not flown again
    assert (tmp_path / "flown.txt").read_text().split() == ["gauge_1", "gauge_2", "valve_1"]

    flow_runs = [r for r in _post(api, "/flow_runs/filter", {"limit": 50})
                 if _get(api, f"/flows/{r['flow_id']}")["name"] == "patrol"]
    assert len(flow_runs) == 1 and flow_runs[0]["state"]["type"] == "COMPLETED"
    task_runs = _post(api, "/task_runs/filter", {"flow_runs": {"id": {"any_": [flow_runs[0]["id"]]}}, "limit": 50})
    by_name = {t["name"]: t for t in task_runs}
    assert {"gauge_1", "gauge_2", "valve_1"} <= set(by_name)
    g1, g2, v1 = by_name["gauge_1"], by_name["gauge_2"], by_name["valve_1"]
    assert g1["state"]["type"] == "COMPLETED" and "E_kpa 1.20 px" in g1["state"]["message"]
    assert g2["state"]["type"] == "COMPLETED" and g2["run_count"] == 2  # retried once: its flight had not started
    assert v1["state"]["type"] == "FAILED" and v1["run_count"] == 1 and "link dropped" in v1["state"]["message"]
    assert all(t["total_run_time"] >= 0 and t["end_time"] for t in (g1, g2, v1))
    arts = {a["task_run_id"]: a for a in _post(api, "/artifacts/filter", {"limit": 100}) if a.get("task_run_id")}
    for t, e_kpa in ((g1, 1.2), (g2, 1.2), (v1, None)):
        data = arts[t["id"]]["data"]
        (row,) = data if isinstance(data, list) else json.loads(data)
        assert row["target"] == t["name"] and row["e_kpa_final"] == e_kpa


# ---- `make serve` stops on a signal -----------------------------------------------------------------


def _proc_table() -> dict[int, tuple[int, int]]:
    """pid -> (ppid, process group), from /proc."""
    out = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                fields = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            out[int(d)] = (int(fields[1]), int(fields[2]))
    return out


def _descendants(root: int) -> set[int]:
    table, found = _proc_table(), {root}
    while True:
        more = {pid for pid, (ppid, _) in table.items() if ppid in found} - found
        if not more:
            return found - {root}
        found |= more


def _alive(pids: set[int]) -> set[int]:
    table = _proc_table()
    return {p for p in pids if p in table}


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_serve_leaves_nothing_running_after_a_sigterm_to_its_process_group(tmp_path):
    port = _free_port()
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "home"), "PREFECT_API_URL": f"http://127.0.0.1:{port}/api",
           "PREFECT_SERVER_UI_ENABLED": "false", "PREFECT_LOGGING_LEVEL": "WARNING", "REPHOTO_REPO": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "flows.serve"], cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    children: set[int] = set()
    try:
        deadline = time.monotonic() + 150
        for line in proc.stdout:  # until the worker is up (serve prints that line once it started it)
            if "served by a process worker" in line or time.monotonic() > deadline:
                break
        assert proc.poll() is None, "serve exited before its worker started"
        children = _descendants(proc.pid)
        assert len(children) >= 2 and not _port_free(port)  # the server and the worker
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=40) == 0  # worker and server: each 10 s at most from SIGTERM to SIGKILL
        while (_alive(children) or not _port_free(port)) and time.monotonic() - t0 < 30:
            time.sleep(0.2)
        assert not _alive(children), f"still running {time.monotonic() - t0:.0f} s after SIGTERM"
        assert _port_free(port)
        with pytest.raises(ProcessLookupError):
            os.killpg(proc.pid, 0)  # nothing left in serve's process group
    finally:
        for pid in _alive(children | {proc.pid}):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        proc.wait(timeout=10)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_serve_children_die_with_serve_even_when_it_is_sigkilled(tmp_path):
    code = textwrap.dedent("""
        import os, sys, time
        from flows.serve import spawn
        child = spawn(["sleep", "120"], dict(os.environ))
        print(child.pid, flush=True)
        time.sleep(120)
    """)
    parent = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True,
                              start_new_session=True)
    child = None
    try:
        child = int(parent.stdout.readline())
        assert _alive({child}) and os.getpgid(child) == child  # a process group of its own
        parent.kill()
        parent.wait(timeout=10)
        deadline = time.monotonic() + 10
        while _alive({child}) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive({child}), "the child outlived its SIGKILLed parent"
    finally:
        if child is not None and _alive({child}):
            os.kill(child, signal.SIGKILL)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(parent.pid, signal.SIGKILL)
        parent.wait(timeout=10)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_CHILD_SUBREAPER is Linux's")
def test_serve_stops_what_a_child_left_behind_in_a_session_of_its_own():
    code = textwrap.dedent("""
        import json, os, sys
        from flows import serve
        serve._prctl(serve._PR_SET_CHILD_SUBREAPER, 1)
        orphaner = "import subprocess; print(subprocess.Popen(['sleep', '120'], start_new_session=True).pid)"
        child = serve.spawn([sys.executable, "-c", orphaner], dict(os.environ))  # exits at once: an orphan
        child.wait(timeout=30)
        left = serve.descendants(os.getpid())
        serve.stop_orphans(wait_s=5.0)
        print(json.dumps({"before": sorted(left), "after": sorted(serve.descendants(os.getpid()))}), flush=True)
    """)
    run = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr[-2000:]
    orphan, report = run.stdout.split()[0], json.loads(run.stdout.splitlines()[-1])
    try:
        assert report["before"] == [int(orphan)]  # handed to serve (the subreaper), not to init
        assert report["after"] == [] and not _alive({int(orphan)})
    finally:
        if _alive({int(orphan)}):
            os.kill(int(orphan), signal.SIGKILL)
