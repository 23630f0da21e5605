"""``rephoto bench soak``: patrols in a row in one process leave nothing behind, and the counters see leaks."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time

import pytest

from rephoto.bench import soak

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="counts through /proc")


def test_the_counters_see_a_thread_a_descriptor_a_child_and_a_port():
    before = soak.holdings()
    stop = threading.Event()
    worker = threading.Thread(target=stop.wait, daemon=True)
    worker.start()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        now = soak.holdings()
        assert now["threads"] >= before["threads"] + 1 and now["python_threads"] == before["python_threads"] + 1
        assert now["fds"] >= before["fds"] + 1 and now["children"] == before["children"] + 1
        assert f"udp:{sock.getsockname()[1]}" in now["port_list"] and now["ports"] == before["ports"] + 1
        archive = {"archive_problems": 0, "status": "complete"}
        rows = [{**before, **archive, "index_rows": 1, "entries": 1, "patrol": 1},
                {**now, **archive, "index_rows": 2, "entries": 2, "patrol": 2}]
        assert soak.drift(rows, targets=1)["leaks"] == list(soak.LEAKS) and soak.drift(rows, targets=1)["archive_ok"]
    finally:
        stop.set()
        sock.close()
        child.kill()
        child.wait(timeout=10)
        worker.join(timeout=5)
    time.sleep(0.1)
    assert soak.settled(before, 3.0)["children"] == before["children"]


@pytest.mark.slow
def test_three_patrols_in_a_row_leak_nothing_and_keep_the_archive_whole(tmp_path):
    before = soak.holdings()  # earlier tests may have left children (a session's Prefect server): not ours
    out = soak.main(soak.QUICK, tmp_path / "out", tmp_path / "work")
    rows, drift = out["rows"], out["drift"]
    assert [r["patrol"] for r in rows] == [1, 2, 3] and all(r["status"] == "complete" for r in rows), rows
    assert drift["leaks"] == [] and all(
        r["children"] == before["children"] and r["ports"] == rows[0]["ports"] for r in rows), rows
    assert drift["archive_ok"] and [r["index_rows"] for r in rows] == [1, 2, 3]  # one entry per patrol, re-read
    assert all(r["e_kpa_mean"] is not None for r in rows)  # each patrol flew and measured its target
    written = json.loads((tmp_path / "out" / "soak.json").read_text())
    assert written["drift"] == drift and len(written["rows"]) == 3
    assert "| patrol |" in (tmp_path / "out" / "soak.md").read_text()
