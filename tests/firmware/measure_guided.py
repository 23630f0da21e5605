"""Measure a vehicle's GUIDED behaviour through rephoto's own client: the figures of docs/FIRMWARE.md.

Run against any running vehicle (the same script for the firmware and for rephoto's own simulated vehicle)::

    python -m rephoto.sim.firmware -I 3 --speedup 10 --udp-port 0 &          # ArduCopter SITL
    python tests/firmware/measure_guided.py --url tcp:127.0.0.1:5790

    rephoto sim serve --no-camera --no-truth --speedup 10 --nav-drift 0 --mavlink udpin:127.0.0.1:14600 &
    python tests/firmware/measure_guided.py --url udpout:127.0.0.1:14600

or let it start one itself: ``--firmware`` (instance ``-I 3``) or ``--ours`` (in-process, ``--nav-drift``).
It flies, from a 5 m hover in GUIDED: four 2 cm position steps (north and back); a 15 m/s velocity target; a
60 m position move at the default speeds; DO_CHANGE_SPEED 2 m/s set after a velocity target, between position
targets and before GUIDED is entered again; a velocity target left to time out; position and velocity targets sent
in BRAKE; and, after a landing and a second take-off, DO_CHANGE_SPEED set before the first position target. It
prints one JSON object (vehicle seconds, metres). With ``--failsafe``: the GCS failsafe's action under FS_OPTIONS,
in LAND, BRAKE and GUIDED.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from rephoto.drone.client import ClientConfig, Drone

ALT_M = 5.0


class Recorder:
    """LOCAL_POSITION_NED samples (t, x, y, z, vx, vy, vz) and STATUSTEXTs, from the client's listener."""

    def __init__(self, drone: Drone) -> None:
        self.drone = drone
        self.rows: list[tuple[float, ...]] = []
        self.texts: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        drone.add_listener(self._on)

    def _on(self, direction: str, msg: Any) -> None:
        if direction != "rx" or msg.get_srcSystem() != self.drone.target_system:
            return
        t = msg.get_type()
        with self._lock:
            if t == "LOCAL_POSITION_NED":
                self.rows.append((msg.time_boot_ms / 1000.0, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
            elif t == "STATUSTEXT":
                self.texts.append((self.now(), msg.text.rstrip("\0") if isinstance(msg.text, str) else str(msg.text)))

    def now(self) -> float:
        return self.rows[-1][0] if self.rows else math.nan

    def since(self, t0: float) -> np.ndarray:
        with self._lock:
            rows = [r for r in self.rows if r[0] >= t0]
        return np.array(rows, float).reshape(-1, 7)

    def texts_since(self, t0: float) -> list[str]:
        with self._lock:
            return [s for t, s in self.texts if t >= t0]


def sleep_vehicle(drone: Drone, seconds: float) -> None:
    """Sleep ``seconds`` of vehicle time (by its telemetry clock)."""
    end = drone.telemetry().time_s + seconds
    while drone.telemetry().time_s < end:
        time.sleep(0.01)


def smooth(x: np.ndarray, n: int) -> np.ndarray:
    if len(x) < n:
        return x
    return np.convolve(x, np.ones(n) / n, mode="valid")


def kinematics(rows: np.ndarray, window_s: float = 0.1) -> dict[str, float]:
    """Peak horizontal speed, acceleration and jerk (finite differences of the reported velocity, each smoothed
    over ``window_s``)."""
    t, v = rows[:, 0], rows[:, 4:6]
    keep = np.concatenate([[True], np.diff(t) > 1e-6])
    t, v = t[keep], v[keep]
    dt = float(np.median(np.diff(t)))
    n = max(1, round(window_s / dt))
    speed = np.hypot(v[:, 0], v[:, 1])
    ax, ay = (smooth(np.gradient(v[:, i], t), n) for i in (0, 1))
    acc = np.hypot(ax, ay)
    tj = t[: len(ax)]
    jerk = np.hypot(smooth(np.gradient(ax, tj), n), smooth(np.gradient(ay, tj), n))
    return {"peak_speed_mps": round(float(speed.max()), 2), "peak_accel_mps2": round(float(acc.max()), 2),
            "peak_jerk_mps3": round(float(jerk.max()), 1), "sample_dt_s": round(dt, 3)}


def airborne(drone: Drone, ready_timeout_s: float) -> None:
    drone.wait_ready(timeout_s=ready_timeout_s)
    drone.set_mode("GUIDED")
    drone.arm()
    drone.takeoff(ALT_M, timeout_s=60.0)
    sleep_vehicle(drone, 3.0)


def position_step(drone: Drone, rec: Recorder, step_m: float = 0.02, watch_s: float = 8.0,
                  steps: int = 4) -> dict[str, Any]:
    """``steps`` position targets ``step_m`` apart, north and back, each held ``watch_s`` (after 6 s holding where it
    is): does it move, how far past the step it goes, how long until it stays within a quarter step of where it
    ends (means over the steps)."""
    here = drone.telemetry().position_ned.copy()
    t_hold = drone.telemetry().time_s
    while drone.telemetry().time_s < t_hold + 6.0:
        drone.send_position_ned(here, 0.0)
        time.sleep(0.02)
    moved, over, reach, settle, noise, peak = [], [], [], [], [], []
    for k in range(steps):
        target = here + np.array([step_m if k % 2 == 0 else 0.0, 0.0, 0.0])
        sign = 1.0 if k % 2 == 0 else -1.0
        t0 = drone.telemetry().time_s
        before = rec.since(t0 - 2.0)
        while drone.telemetry().time_s < t0 + watch_s:
            drone.send_position_ned(target, 0.0)
            time.sleep(0.02)
        rows = rec.since(t0)
        n = sign * (rows[:, 1] - float(np.mean(before[:, 1])))
        final = float(np.mean(n[rows[:, 0] > t0 + watch_s - 2.0]))
        moved.append(final)
        over.append(float(n.max()) - final)
        hit = rows[n >= 0.9 * step_m, 0]
        reach.append(float(hit[0] - t0) if len(hit) else math.nan)
        out = np.abs(n - final) > 0.25 * step_m
        settle.append(float(rows[out, 0].max() - t0) if out.any() else 0.0)
        noise.append(float(np.std(before[:, 1])))
        peak.append(float(np.max(np.hypot(rows[:, 4], rows[:, 5]))))
    return {"step_m": step_m, "steps": steps, "moved_m": round(float(np.mean(moved)), 4),
            "overshoot_m": round(float(np.mean(over)), 4), "hover_noise_std_m": round(float(np.mean(noise)), 4),
            "time_to_90pct_s": round(float(np.nanmean(reach)), 2) if not np.all(np.isnan(reach)) else None,
            "reached_90pct": int(np.sum(~np.isnan(reach))),
            f"settled_within_{0.25 * step_m * 1000:.0f}mm_s": round(float(np.mean(settle)), 2),
            "peak_speed_mps": round(float(np.mean(peak)), 3)}


def move(drone: Drone, rec: Recorder, offset: tuple[float, float, float], timeout_s: float = 60.0) -> dict[str, Any]:
    here = drone.telemetry().position_ned.copy()
    t0 = drone.telemetry().time_s
    tel = drone.goto_ned(here + np.array(offset), 0.0, timeout_s=timeout_s, tolerance_m=0.2)
    sleep_vehicle(drone, 1.0)
    out = kinematics(rec.since(t0))
    out["duration_s"] = round(tel.time_s - t0, 2)
    return out


def raw_speed(drone: Drone, mps: float) -> None:
    """DO_CHANGE_SPEED (ground speed) without the client's own re-send after the next position target."""
    drone.command_long(drone._d.MAV_CMD_DO_CHANGE_SPEED, (1, mps, -1, 0))


def speed_reset(drone: Drone, rec: Recorder) -> dict[str, Any]:
    """DO_CHANGE_SPEED 2 m/s, then a 10 m position move: set after a velocity target; set while under position
    control; no command before the next move; set, then GUIDED entered again (from BRAKE)."""
    out: dict[str, Any] = {}
    for _ in range(10):  # velocity control for a moment: does the position controller restart at the next target?
        drone.send_velocity_ned(0.0, 0.0, 0.0)
        sleep_vehicle(drone, 0.1)
    raw_speed(drone, 2.0)
    out["set_after_a_velocity_target"] = move(drone, rec, (0.0, 10.0, 0.0))["peak_speed_mps"]
    raw_speed(drone, 2.0)
    out["set_between_position_targets"] = move(drone, rec, (0.0, -10.0, 0.0))["peak_speed_mps"]
    out["next_target_no_command"] = move(drone, rec, (0.0, 10.0, 0.0))["peak_speed_mps"]
    raw_speed(drone, 2.0)
    drone.set_mode("BRAKE")
    sleep_vehicle(drone, 1.0)
    drone.set_mode("GUIDED")
    out["set_then_guided_again"] = move(drone, rec, (0.0, -10.0, 0.0))["peak_speed_mps"]
    return out


def velocity_clamp(drone: Drone, rec: Recorder, speed: float = 15.0, hold_s: float = 8.0) -> dict[str, Any]:
    """A velocity target faster than WPNAV_SPEED, for ``hold_s``: the speed it reaches."""
    t0 = drone.telemetry().time_s
    while drone.telemetry().time_s < t0 + hold_s:
        drone.send_velocity_ned(-speed, 0.0, 0.0)
        sleep_vehicle(drone, 0.1)
    drone.hover()
    out = kinematics(rec.since(t0))
    out["asked_mps"] = speed
    for _ in range(40):
        drone.hover()
        sleep_vehicle(drone, 0.1)
    return out


def velocity_timeout(drone: Drone, rec: Recorder, speed: float = 2.0, hold_s: float = 3.0) -> dict[str, Any]:
    """Velocity targets north for ``hold_s``, then none: how long it goes on, how it stops."""
    t0 = drone.telemetry().time_s
    while drone.telemetry().time_s < t0 + hold_s:
        drone.send_velocity_ned(speed, 0.0, 0.0)
        sleep_vehicle(drone, 0.1)
    last = drone.telemetry().time_s
    sleep_vehicle(drone, 8.0)
    rows = rec.since(last)
    s = np.hypot(rows[:, 4], rows[:, 5])
    t = rows[:, 0] - last
    slow = t[s < 0.5 * speed]
    still = t[(s < 0.1) & (t > (slow[0] if len(slow) else 0.0))]
    after = rec.since(last + (slow[0] if len(slow) else 0.0))
    k = kinematics(after) if len(after) > 5 else {}
    drift = float(np.hypot(*(rows[-1, 1:3] - rows[0, 1:3])))
    return {"speed_mps": speed, "kept_going_s": round(float(slow[0]), 2) if len(slow) else None,
            "stopped_after_s": round(float(still[0]), 2) if len(still) else None,
            "distance_after_last_m": round(drift, 2), "stop_peak_decel_mps2": k.get("peak_accel_mps2"),
            "stop_peak_jerk_mps3": k.get("peak_jerk_mps3")}


def outside_guided(drone: Drone, rec: Recorder, mode: str = "BRAKE") -> dict[str, Any]:
    """Position, then velocity targets sent in ``mode``: does it move, and what does it say."""
    drone.set_mode(mode)
    sleep_vehicle(drone, 1.0)
    t0 = drone.telemetry().time_s
    here = drone.telemetry().position_ned.copy()
    while drone.telemetry().time_s < t0 + 3.0:
        drone.send_position_ned(here + np.array([5.0, 0.0, 0.0]), 0.0)
        sleep_vehicle(drone, 0.1)
    pos_moved = float(np.linalg.norm(drone.telemetry().position_ned - here))
    t1 = drone.telemetry().time_s
    while drone.telemetry().time_s < t1 + 3.0:
        drone.send_velocity_ned(2.0, 0.0, 0.0)
        sleep_vehicle(drone, 0.1)
    vel_moved = float(np.linalg.norm(drone.telemetry().position_ned - here)) - pos_moved
    texts = rec.texts_since(t0)
    drone.set_mode("GUIDED")
    return {"mode": mode, "position_target_moved_m": round(pos_moved, 2),
            "velocity_target_moved_m": round(vel_moved, 2), "statustexts": sorted(set(texts))[:5]}


def gcs_failsafe_options(url: str, ready_timeout_s: float = 120.0) -> dict[str, Any]:
    """FS_GCS_ENABLE 1 (RTL), FS_GCS_TIMEOUT 5 s: the mode after the heartbeat stops in LAND, LOITER, BRAKE and
    GUIDED under FS_OPTIONS 16 (Copter's default), 24 (+ CONTINUE_IF_LANDING) and 0, with what it said."""
    out: dict[str, Any] = {}
    for options, mode in ((16, "LAND"), (24, "LAND"), (16, "BRAKE"), (0, "BRAKE"), (0, "GUIDED")):
        with Drone.connect(url, timeout_s=15.0) as d:
            if not d.telemetry().armed:
                d.wait_ready(timeout_s=ready_timeout_s)
            d.set_param("FS_GCS_ENABLE", 1, d._d.MAV_PARAM_TYPE_INT8)
            d.set_param("FS_GCS_TIMEOUT", 5.0)
            d.set_param("FS_OPTIONS", options, d._d.MAV_PARAM_TYPE_INT32)
            d.set_mode("GUIDED")
            if not d.telemetry().armed:
                d.arm()
                d.takeoff(15.0, timeout_s=60.0)
            else:
                d.goto_ned(np.array([*d.telemetry().position_ned[:2], -15.0]), timeout_s=60.0, tolerance_m=0.3)
            d.land() if mode == "LAND" else d.set_mode(mode)
            d.wait_for(lambda t, m=mode: t.mode == m, 10.0, f"mode {mode}")
            sleep_vehicle(d, 0.5)
            mark = len(d.statustexts())
            t0 = d.telemetry().time_s
            d.stop_heartbeat()
            changed = d.wait_for(lambda t, m=mode, t0=t0: t.mode != m or t.time_s > t0 + 9.0, 60.0, "the failsafe")
            sleep_vehicle(d, 1.0)  # its words may follow the HEARTBEAT
            out[f"FS_OPTIONS {options}, in {mode}"] = {
                "then": changed.mode, "after_s": round(changed.time_s - t0, 1) if changed.mode != mode else None,
                "said": [t for t in d.statustexts()[mark:] if "Failsafe" in t][:2]}
            if changed.mode == "LAND":
                d.wait_for(lambda t: not t.armed, 60.0, "landed")
    return out


def measure(url: str, ready_timeout_s: float = 120.0) -> dict[str, Any]:
    with Drone.connect(url, timeout_s=15.0, config=ClientConfig(telemetry_hz=50.0)) as drone:
        rec = Recorder(drone)
        airborne(drone, ready_timeout_s)
        out: dict[str, Any] = {"autopilot": drone.autopilot, "time_scale": round(drone.time_scale, 1)}
        out["param_WPNAV_SPEED"] = drone.get_param("WPNAV_SPEED")
        out["position_step_2cm"] = position_step(drone, rec)
        out["velocity_target_15mps"] = velocity_clamp(drone, rec)
        out["position_move_60m"] = move(drone, rec, (60.0, 0.0, 0.0))
        out["do_change_speed_2mps"] = speed_reset(drone, rec)
        out["velocity_timeout"] = velocity_timeout(drone, rec)
        out["targets_in_brake"] = outside_guided(drone, rec)
        drone.land(wait=True, timeout_s=60.0)
        drone.set_mode("GUIDED")
        drone.arm()
        drone.takeoff(ALT_M, timeout_s=60.0)
        raw_speed(drone, 2.0)  # after the take-off, before the first position target
        out["do_change_speed_2mps"]["set_after_take_off"] = move(drone, rec, (10.0, 0.0, 0.0))["peak_speed_mps"]
        with contextlib.suppress(Exception):
            drone.land(wait=True, timeout_s=60.0)
        return out


@contextlib.contextmanager
def own_vehicle(args: argparse.Namespace) -> Iterator[str]:
    """A vehicle this script starts: the firmware (-I 3) or rephoto's simulated vehicle, in process."""
    if args.firmware:
        from rephoto.sim.firmware import FirmwareConfig, running_firmware

        with running_firmware(FirmwareConfig(speedup=args.speedup, instance=args.instance, udp_port=0)) as fw:
            yield fw.url
        return
    from rephoto.drone import link
    from rephoto.sim.autopilot import Autopilot, SimClock, running
    from rephoto.sim.vehicle import Fence, Vehicle, VehicleConfig

    server = link.UdpServerLink("udpin:127.0.0.1:0")
    vehicle = Vehicle(VehicleConfig(nav_drift_m=args.nav_drift, turbulence_mps2=args.turbulence, yaw_drift_deg=0.0),
                      fence=Fence((-200.0, -200.0, -30.0), (200.0, 200.0, 0.0)), seed=1)
    with running(Autopilot(vehicle, server, SimClock(args.speedup))):
        yield link.peer_url(server.url)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", help="a running vehicle (pymavlink URL)")
    p.add_argument("--firmware", action="store_true", help="start ArduCopter SITL (-I --instance)")
    p.add_argument("--ours", action="store_true", help="start rephoto's simulated vehicle in this process")
    p.add_argument("--instance", type=int, default=3)
    p.add_argument("--speedup", type=float, default=10.0)
    p.add_argument("--nav-drift", type=float, default=0.0, help="--ours: position-estimate wander std (m)")
    p.add_argument("--turbulence", type=float, default=0.05, help="--ours: hover turbulence (m/s²)")
    p.add_argument("--failsafe", action="store_true", help="the GCS failsafe under FS_OPTIONS instead")
    args = p.parse_args(argv)
    if sum(map(bool, (args.url, args.firmware, args.ours))) != 1:
        p.error("give one of --url, --firmware, --ours")
    run = gcs_failsafe_options if args.failsafe else measure
    if args.url:
        print(json.dumps(run(args.url), indent=1))
        return 0
    with own_vehicle(args) as url:
        print(json.dumps(run(url), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
