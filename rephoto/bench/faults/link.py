"""Link faults: a proxy between the patrol and the vehicle (UDP, or whole frames on the firmware's TCP port)
drops, delays, duplicates and reorders packets, or blacks the link out; the vehicle's modes are read on a
second, unproxied connection.

A blackout is also timed as the firmware's own failsafe is specified: from the last ground-station
HEARTBEAT the vehicle received to the first HEARTBEAT in the mission's link-loss mode, on the vehicle's
clock, against its FS_GCS_TIMEOUT + 1 s. On the firmware both ends are what the monitor sees on its own
port (the heartbeat as the firmware routes it on, the mode at 10 Hz, the clock from SYSTEM_TIME); on our
vehicle the heartbeat is the proxy's last one up, the mode at its 1 Hz HEARTBEAT and the clock nominal.
"""

from __future__ import annotations

import threading
import time
from dataclasses import asdict
from typing import Any

from rephoto.bench.faults.monitor import VehicleMonitor
from rephoto.bench.faults.outcome import did, outcome
from rephoto.bench.faults.rig import Trial
from rephoto.netem.udp_proxy import Impairment, Relay

IMPAIRMENTS = {
    "loss10": Impairment(drop=0.10),
    "loss30": Impairment(drop=0.30),
    "delay200": Impairment(delay_s=0.200),
    "dup_reorder": Impairment(duplicate=0.10, reorder=0.10),
}
# the modes each link-loss action puts the vehicle in (ArduPilot's FS_GCS_ENABLE 1, 5, 7; ours the same)
LINK_LOSS_MODES = {"RTL": ("RTL",), "LAND": ("LAND",), "HOLD": ("BRAKE", "LOITER")}
MARGIN_S = 1.0  # the target: the mode within FS_GCS_TIMEOUT + this of the last heartbeat


def run_impaired(trial: Trial, fault: str) -> dict[str, Any]:
    """The whole patrol through a proxy with one of ``IMPAIRMENTS``."""
    impair = IMPAIRMENTS[fault]
    opened = trial.open(impair)
    mon, proxy = opened.monitor, opened.proxy
    run = trial.patrol(proxy.url)
    stats = proxy.stats.to_dict()
    fs = mon.first_after(0.0, ("RTL", "BRAKE"))
    return outcome(trial, fault, {"impairment": {k: v for k, v in asdict(impair).items() if v}, "proxy": stats,
                                  "over_s": round(proxy.elapsed_s(), 1)},
                   [run], mon, system=did(run), failsafe_engaged=fs is not None, recover_s=None)


def run_blackout(trial: Trial, fault: str = "blackout") -> dict[str, Any]:
    """Blackout ``config.blackout_s`` seconds, 3 s after the vehicle is airborne in GUIDED."""
    opened = trial.open(Impairment())
    mon, proxy = opened.monitor, opened.proxy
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
        extra["link_loss"] = after_last_heartbeat(trial, mon, proxy, window["start"])
    else:
        injected["not_injected"] = "the vehicle never got airborne"
        extra.update(failsafe_s=None, failsafe_engaged=False, failsafe_within_6s=False, recover_s=None,
                     link_loss={"within_target": False, "why": "not injected"})
    return outcome(trial, fault, injected, [run], mon, **extra)


def after_last_heartbeat(trial: Trial, mon: VehicleMonitor, proxy: Relay, start: float) -> dict[str, Any]:
    """The link-loss mode's latency after the vehicle's last ground-station heartbeat (see the module doc)."""
    modes = LINK_LOSS_MODES[trial.config.link_loss_action]
    timeout = mon.param("FS_GCS_TIMEOUT") if mon.tcp else None
    out: dict[str, Any] = {"expected_modes": list(modes), "within_target": False,
                           "fs_gcs_timeout_s": trial.config.gcs_failsafe_s if timeout is None else timeout,
                           "fs_gcs_timeout_from": "the firmware (PARAM_VALUE)" if timeout is not None else "the config",
                           "mode_resolution_s": mon.heartbeat_gap_s()}
    mode_t = mon.first_mode_at(start, modes)
    if mode_t is None:
        return {**out, "why": f"no HEARTBEAT in {'/'.join(modes)} after the blackout began"}
    beats = [b for b in mon.gcs_beats if b < mode_t]
    last = max(beats) if beats else proxy.last_heartbeat_up(mode_t)
    if last is None:
        return {**out, "why": "no ground-station heartbeat before the mode change"}
    wall = mode_t - last
    v0, v1 = mon.vehicle_s(last), mon.vehicle_s(mode_t)
    vehicle = v1 - v0 if v0 is not None and v1 is not None else wall * trial.config.speedup
    limit = out["fs_gcs_timeout_s"] + MARGIN_S
    sent = proxy.last_heartbeat_up(mode_t)  # a cross-check: the proxy's last one up, wall seconds
    out["mode_after_proxy_heartbeat_wall_s"] = None if sent is None else round(mode_t - sent, 3)
    text = mon.first_after(last, ())  # the first failsafe STATUSTEXT: sent at once, finer than a 1 Hz mode
    out["failsafe_text_after_last_heartbeat_wall_s"] = None if text is None else round(text, 3)
    return {**out, "last_heartbeat_from": "the monitor (routed on by the firmware)" if beats else "the proxy",
            "clock": "the firmware's SYSTEM_TIME" if v0 is not None and v1 is not None else "wall × speedup",
            # (one read of the link may carry the HEARTBEAT before it too, with the same arrival time)
            "mode_seen": next(s.mode for s in mon.samples if s.t == mode_t and s.mode in modes),
            "last_heartbeat_before_blackout_s": round(start - last, 3),
            "mode_after_last_heartbeat_s": round(vehicle, 3), "mode_after_last_heartbeat_wall_s": round(wall, 3),
            "limit_s": limit, "within_target": vehicle <= limit}


__all__ = ["IMPAIRMENTS", "LINK_LOSS_MODES", "after_last_heartbeat", "run_blackout", "run_impaired"]
