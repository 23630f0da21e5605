"""Camera faults: an HTTP proxy in front of the vehicle's camera (its URLs rewritten in the MAVLink
that announces them) stalls the MJPEG stream and the stills, or corrupts the JPEGs."""

from __future__ import annotations

import threading
import time
from dataclasses import asdict
from typing import Any

from rephoto.bench.faults.camera_proxy import CameraFault
from rephoto.bench.faults.outcome import did, outcome
from rephoto.bench.faults.rig import Trial
from rephoto.netem.udp_proxy import Impairment

FAULTS = {
    # two 8 s stalls of stills, 20 s apart, from 2 s after take-off; the first two streams opened
    # freeze 8 s, 1 s after they open
    "camera_stall": CameraFault(stall_at_s=2.0, stall_s=8.0, stalls=2, stall_every_s=20.0,
                                stream_stall_after_open_s=1.0),
    # 30 % of stills and stream parts corrupt: half with flipped bytes, half truncated
    "camera_corrupt": CameraFault(corrupt=0.30, flip_bytes=16),
}


def run_camera(trial: Trial, fault: str) -> dict[str, Any]:
    cfg = FAULTS[fault]
    opened = trial.open(Impairment(), camera=cfg)
    mon, proxy, cam, rewriter = opened.monitor, opened.proxy, opened.camera, opened.rewriter
    assert cam is not None
    began: dict[str, float] = {}

    def start_faults(_proc: Any, done: threading.Event) -> None:
        if trial.until_airborne(mon, done):
            cam.begin()
            began["t"] = time.monotonic()

    run = trial.patrol(proxy.url, on_start=start_faults if cfg.stall_at_s is not None else None)
    stats = cam.stats.to_dict()
    injected = {"fault": {k: v for k, v in asdict(cfg).items() if v}, "camera_proxy": stats,
                "urls_rewritten": rewriter.edited, "stall_started": "t" in began or cfg.stall_at_s is None}
    recover = None
    if "t" in began and cfg.stall_at_s is not None:
        last_end = began["t"] + max(b for _, b in cfg.stall_windows())
        recover = round(time.monotonic() - last_end, 1)  # last stall's end -> the patrol process ended
    return outcome(trial, fault, injected, [run], mon, system=did(run), recover_s=recover)


__all__ = ["FAULTS", "run_camera"]
