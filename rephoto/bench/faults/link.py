"""Link faults: a UDP proxy between the patrol and the vehicle drops, delays, duplicates and reorders
packets, or blacks the link out; the vehicle's modes are read on a second, unproxied connection."""

from __future__ import annotations

import threading
import time
from dataclasses import asdict
from typing import Any

from rephoto.bench.faults.outcome import did, outcome
from rephoto.bench.faults.rig import Trial
from rephoto.bench.faults.udp_proxy import Impairment

IMPAIRMENTS = {
    "loss10": Impairment(drop=0.10),
    "loss30": Impairment(drop=0.30),
    "delay200": Impairment(delay_s=0.200),
    "dup_reorder": Impairment(duplicate=0.10, reorder=0.10),
}


def run_impaired(trial: Trial, fault: str) -> dict[str, Any]:
    """The whole patrol through a proxy with one of ``IMPAIRMENTS``."""
    trial.prepare()
    _, info = trial.vehicle()
    mon = trial.monitor(info)
    impair = IMPAIRMENTS[fault]
    proxy, _, _ = trial.proxies(info, impair)
    run = trial.patrol(proxy.url)
    stats = proxy.stats.to_dict()
    fs = mon.first_after(0.0, ("RTL", "BRAKE"))
    return outcome(trial, fault, {"impairment": {k: v for k, v in asdict(impair).items() if v}, "proxy": stats,
                                  "over_s": round(proxy.elapsed_s(), 1)},
                   [run], mon, system=did(run), failsafe_engaged=fs is not None, recover_s=None)


def run_blackout(trial: Trial, fault: str = "blackout") -> dict[str, Any]:
    """Blackout ``config.blackout_s`` seconds, 3 s after the vehicle is airborne in GUIDED."""
    trial.prepare()
    _, info = trial.vehicle()
    mon = trial.monitor(info)
    proxy, _, _ = trial.proxies(info, Impairment())
    window: dict[str, float] = {}

    def inject(_proc: Any, done: threading.Event) -> None:
        if not trial.until_airborne(mon, done):
            return
        if done.wait(3.0):
            return
        window["start"], window["end"] = proxy.blackout(trial.config.blackout_s)

    run = trial.patrol(proxy.url, on_start=inject)
    ended = time.monotonic()
    injected: dict[str, Any] = {"blackout_s": trial.config.blackout_s, "vehicle_fs_gcs_timeout_s":
                                trial.config.gcs_failsafe_s, "proxy": proxy.stats.to_dict()}
    extra: dict[str, Any] = {"system": did(run)}
    if "start" in window:
        fs = mon.first_after(window["start"], ("RTL", "LAND", "BRAKE"))
        extra.update(failsafe_s=None if fs is None else round(fs, 2), failsafe_engaged=fs is not None,
                     failsafe_within_6s=fs is not None and fs <= 6.0,
                     recover_s=round(ended - window["end"], 1))  # blackout end -> patrol process ended
    else:
        injected["not_injected"] = "the vehicle never got airborne"
        extra.update(failsafe_s=None, failsafe_engaged=False, failsafe_within_6s=False, recover_s=None)
    return outcome(trial, fault, injected, [run], mon, **extra)


__all__ = ["IMPAIRMENTS", "run_blackout", "run_impaired"]
