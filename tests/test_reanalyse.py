"""rephoto reanalyse: a 3-target archived patrol analysed anew, serially and on a local Dask cluster (real
processes) with identical results; the patrol as flown and an earlier reanalysis stay until the new one is
whole; a dead scheduler, an unknown patrol and a bad setting are one line and exit 2."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from rephoto import reanalyse as ra
from rephoto.archive import Archive, ArchiveWriteError, TargetRecord
from rephoto.cli import main

REPO = Path(__file__).resolve().parents[1]
IDS = ("gauge_1", "valve_1", "door_1")
BOX = (slice(60, 100), slice(80, 140))  # the change painted into every current photo


def _texture(seed: int, shape=(180, 240)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), 2.0)
    base = (base - base.min()) / (base.max() - base.min())
    return (255 * np.dstack([0.2 + 0.7 * base, 0.15 + 0.7 * base, 0.1 + 0.6 * base])).astype(np.uint8)


def _patrol(data: Path) -> str:
    """Three archived targets: the current photo shifted by 2-4 px, with a green box painted in."""
    ar = Archive(data / "archive")
    pid = ar.new_patrol("reanalyse test", site="indoor", targets=list(IDS))
    for i, tid in enumerate(IDS):
        target = _texture(10 + i)
        shift = np.float32([[1, 0, 2 + i], [0, 1, -1 - i]])
        current = cv2.warpAffine(target, shift, target.shape[1::-1], borderMode=cv2.BORDER_REFLECT)
        current[BOX] = (30, 200, 40)
        ar.save_target(pid, TargetRecord(tid, target, current, name=tid.title(), e_kpa_stage1=20.0, e_kpa_final=3.0,
                                         e_kpa_history=[{"stage": "final", "e_kpa": 3.0}], extra={"theta_px": 5.0}))
    ar.finish_patrol(pid, "complete")
    return pid


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> tuple[Path, str]:
    d = tmp_path_factory.mktemp("reanalyse-data")
    return d, _patrol(d)


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(**ra.local_cluster_kwargs(2)) as c:
        yield c


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _entries(data: Path, pid: str, name: str) -> list[TargetRecord]:
    sub = Archive(data / "archive").reanalysis(pid, name)
    return [sub.load_target(pid, t) for t in IDS]


def test_serial_and_dask_give_identical_results_and_leave_the_patrol_as_flown(data, cluster):
    d, pid = data
    flown = _files(Archive(d / "archive").patrol_dir(pid) / "targets")
    settings = {"method": "dis", "theta_px": 3.5}
    t0 = time.monotonic()
    serial = ra.reanalyse(d, "latest", ra.ReanalyseSettings(**settings, name="serial"), reports=d / "reports")
    t1 = time.monotonic()
    seen: list[str] = []
    on_dask = ra.reanalyse(d, pid, ra.ReanalyseSettings(**settings, name="dask"), reports=d / "reports",
                           scheduler=cluster.scheduler_address, on_done=lambda i, r: seen.append(r.target_id))
    print(f"3 targets: serial {t1 - t0:.1f} s, on the running Dask cluster {time.monotonic() - t1:.1f} s")
    assert sorted(seen) == sorted(IDS) and [r.target_id for r in on_dask.records] == list(IDS)
    for a, b in zip(_entries(d, pid, "serial"), _entries(d, pid, "dask"), strict=True):
        assert a.e_kpa_final == b.e_kpa_final and a.status == b.status and a.change_score == b.change_score
        for field in ("change_mask", "change_score_map", "flow", "aligned_rgb", "valid_mask", "keyflow"):
            assert np.array_equal(getattr(a, field), getattr(b, field)), (a.target_id, field)
        assert a.regions == b.regions
        assert 1.0 < a.e_kpa_final < 8.0  # the 2-4 px shift, measured anew
        assert a.change_mask[BOX].mean() > 0.7 and a.change_mask.mean() < 0.15  # the painted box, and little else
        assert a.e_kpa_history[-1]["stage"] == "reanalysis" and a.extra["reanalysis"]["e_kpa_flight"] == 3.0
        assert a.status == ("ok" if a.e_kpa_final < 3.5 else "failed")
    assert {r.status for r in serial.records} == {"ok", "failed"}  # θ 3.5 px splits the three
    assert serial.report.is_file() and on_dask.report.is_file() and serial.report != on_dask.report
    assert _files(Archive(d / "archive").patrol_dir(pid) / "targets") == flown  # the patrol as flown, untouched
    assert Archive(d / "archive").reanalyses(pid) == ["dask", "serial"]


def test_an_earlier_reanalysis_stays_until_the_new_one_is_whole(data, monkeypatch):
    d, pid = data
    first = ra.reanalyse(d, pid, ra.ReanalyseSettings(method="dis", name="again"), reports=None)
    before = _files(first.folder)
    real_save = Archive.save_target
    calls = []

    def save_then_fail(self, patrol_id, rec):
        calls.append(rec.target_id)
        assert _files(first.folder) == before  # while the new one is written, the old one is as it was
        if len(calls) == 2:
            raise ArchiveWriteError("disk full (test)")
        return real_save(self, patrol_id, rec)

    monkeypatch.setattr(Archive, "save_target", save_then_fail)
    with pytest.raises(ArchiveWriteError, match=r"reanalysis 'again'.*untouched"):
        ra.reanalyse(d, pid, ra.ReanalyseSettings(method="dis", theta_px=9.0, name="again"))
    assert _files(first.folder) == before
    assert not [p for p in first.folder.parent.iterdir() if p.name.startswith(".")]  # no half-written folder
    monkeypatch.setattr(Archive, "save_target", real_save)
    ra.reanalyse(d, pid, ra.ReanalyseSettings(method="dis", theta_px=9.0, name="again"))
    info = Archive(d / "archive").reanalysis(pid, "again").patrol_info(pid)
    assert info["reanalysis"]["theta_px"] == 9.0 and info["mission"] == "reanalyse test"
    assert all(r.status == "ok" for r in _entries(d, pid, "again"))  # θ 9 px: every target aligned


def test_a_target_without_photos_comes_back_as_it_was():
    rec = TargetRecord("valve_2", status="skipped", message="battery low")
    out = ra.analyse_record(rec, ra.TargetJob("valve_2", 5.0, 0.5), ra.ReanalyseSettings(), aligner=None)
    assert (out.status, out.message, out.change_mask) == ("skipped", "battery low", None)
    assert out.extra["reanalysis"]["analysed"] is False


def _dead_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # closed again on return: nothing listens there


def test_cli_dead_scheduler_is_one_line_and_exit_2_with_nothing_written(data):
    d, pid = data
    out = subprocess.run([sys.executable, "-m", "rephoto.cli", "reanalyse", "--patrol", pid, "--scheduler",
                          f"tcp://127.0.0.1:{_dead_port()}", "--name", "never", "--data", str(d)],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "no Dask scheduler answers at tcp://127.0.0.1:" in lines[0], out.stderr
    assert "never" not in Archive(d / "archive").reanalyses(pid)


@pytest.mark.parametrize(("argv", "says"), [
    (["--patrol", "no-such-patrol"], "no patrol 'no-such-patrol'"),
    (["--patrol", "latest", "--change-sensitivity", "1.5"], "ReanalyseSettings.change_sensitivity"),
    (["--patrol", "latest", "--method", "raft"], "RephotoConfig.method"),
    (["--patrol", "latest", "--change-model", "fancy"], "ReanalyseSettings.change_model"),
    (["--patrol", "latest", "--serial", "--scheduler", "tcp://127.0.0.1:1"], "exclude each other"),
])
def test_cli_bad_input_is_one_line_and_exit_2(data, capsys, argv, says):
    d, _ = data
    assert main(["reanalyse", *argv, "--data", str(d)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0], err


def test_cli_serial_shows_progress_and_writes_the_report(data, capsys):
    d, _ = data
    assert main(["reanalyse", "--patrol", "latest", "--serial", "--method", "sift", "--data", str(d),
                 "--reports", str(d / "reports")]) == 0
    out = capsys.readouterr().out
    assert all(f"/3 {t}:" in out for t in IDS), out
    page = Path(out.split("report: ")[-1].strip())
    assert page.is_file() and "sift-thetapatrol-smission-default" in str(page) and "Gauge_1" in page.read_text()


FLOW = """
import json, sys
from flows.reanalyse import reanalyse
out = reanalyse(patrol_id="latest", method="dis", theta_px=3.5, name="flow", data={data!r}, n_workers=1)
print("RESULT " + json.dumps(out))
"""


@pytest.mark.slow
def test_the_flow_runs_one_task_per_target_on_a_local_dask_cluster_like_the_serial_run(data, tmp_path):
    d, pid = data
    serial = ra.reanalyse(d, pid, ra.ReanalyseSettings(method="dis", theta_px=3.5, name="serial-for-flow"))
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect"), "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
           "DO_NOT_TRACK": "1", "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "150",
           "PREFECT_LOGGING_LEVEL": "WARNING"}
    env.pop("PREFECT_API_URL", None)
    run = subprocess.run([sys.executable, "-c", textwrap.dedent(FLOW.format(data=str(d)))], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=280)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    out = json.loads(next(line for line in run.stdout.splitlines() if line.startswith("RESULT "))[7:])
    assert out["patrol_id"] == pid and [r["target"] for r in out["rows"]] == list(IDS)
    assert Path(out["report"]).is_file()
    for a, b in zip(_entries(d, pid, "serial-for-flow"), _entries(d, pid, "flow"), strict=True):
        assert a.e_kpa_final == b.e_kpa_final and np.array_equal(a.change_mask, b.change_mask)
        assert np.array_equal(a.change_score_map, b.change_score_map) and a.status == b.status
    assert [r.e_kpa_final for r in serial.records] == [r["e_kpa"] for r in out["rows"]]
