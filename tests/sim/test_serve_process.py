"""The vehicle process's start (rephoto.sim.serve.serve_in_subprocess): a simulator that crashes before READY
is started once more, with its last lines in the warning; a refusal (exit 2) or a second crash is not."""

import logging
import subprocess
import sys

import pytest

from rephoto.errors import LinkError
from rephoto.sim import serve
from rephoto.sim.serve import ServeConfig, VehicleProcess


def _process(code: str) -> VehicleProcess:
    return VehicleProcess(subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL,
                                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))


CRASH = "import os, signal, sys; sys.stderr.write('free(): corrupted\\n'); os.kill(os.getpid(), signal.SIGABRT)"
READY = "print('READY mavlink=udp:127.0.0.1:1 connect=udpin:127.0.0.1:1', flush=True); import time; time.sleep(60)"
REFUSE = "import sys; sys.stderr.write('rephoto: error: --site: unknown\\n'); sys.exit(2)"


def _starts(monkeypatch, *codes: str) -> list[str]:
    started: list[str] = []
    queue = list(codes)

    def start(_config):
        started.append(queue[0])
        return _process(queue.pop(0))

    monkeypatch.setattr(serve, "_start_vehicle_process", start)
    monkeypatch.setattr(serve.time, "sleep", lambda _s: None)
    return started


def test_a_crash_before_ready_is_started_once_more_with_its_last_lines_logged(monkeypatch, caplog):
    started = _starts(monkeypatch, CRASH, READY)
    with caplog.at_level(logging.WARNING, logger="rephoto.sim.serve"):
        vp, info = serve.serve_in_subprocess(ServeConfig(), timeout_s=30)
    try:
        assert started == [CRASH, READY] and info.mavlink == "udp:127.0.0.1:1"
        assert "(-6)" in caplog.text and "free(): corrupted" in caplog.text
    finally:
        vp.stop()


@pytest.mark.parametrize("codes, why", [((REFUSE, READY), "(2)"), ((CRASH, CRASH, READY), "(-6)")])
def test_a_refusal_or_a_second_crash_is_not_started_again(monkeypatch, codes, why):
    started = _starts(monkeypatch, *codes)
    with pytest.raises(LinkError) as e:
        serve.serve_in_subprocess(ServeConfig(), timeout_s=30)
    assert why in str(e.value) and len(started) == len(codes) - 1
