"""``rephoto drone``: talk to a running vehicle over MAVLink (status, takeoff, move, land)."""

from __future__ import annotations

import argparse
import json
from typing import Any

from rephoto.cli._common import add, parse_floats, positive


def _connect(args: argparse.Namespace):
    from rephoto.drone.client import Drone

    return Drone.connect(args.url, timeout_s=args.timeout)


def cmd_drone_status(args: argparse.Namespace) -> int:
    import dataclasses

    with _connect(args) as drone:
        tel = drone.telemetry()
        data = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in dataclasses.asdict(tel).items()}
        print(json.dumps(data, indent=2, default=str))
    return 0


def cmd_drone_takeoff(args: argparse.Namespace) -> int:
    with _connect(args) as drone:
        drone.set_mode("GUIDED")
        drone.arm()
        drone.takeoff(args.alt, wait=True, timeout_s=args.timeout + 30)
        print(f"airborne at {-drone.telemetry().position_ned[2]:.2f} m")
    return 0


def cmd_drone_move(args: argparse.Namespace) -> int:
    import numpy as np

    dx, dy, dz = parse_floats(args.offset, 3, "--offset")
    with _connect(args) as drone:
        drone.move_body(dx, dy, dz, np.deg2rad(args.yaw_deg), timeout_s=args.timeout + 30)
        p = drone.telemetry().position_ned
        print(f"at NED {p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}")
    return 0


def cmd_drone_land(args: argparse.Namespace) -> int:
    with _connect(args) as drone:
        drone.land()
        print("landing")
    return 0


def register(sub: Any) -> None:
    """``drone status|takeoff|move|land``."""
    drone = sub.add_parser("drone", help="talk to a running vehicle over MAVLink").add_subparsers(
        dest="drone_command", required=True
    )
    for name, fn, help in (
        ("status", cmd_drone_status, "print telemetry as JSON"),
        ("takeoff", cmd_drone_takeoff, "GUIDED, arm and take off"),
        ("move", cmd_drone_move, "move relative to the body frame (FRD metres)"),
        ("land", cmd_drone_land, "land where it is"),
    ):
        sp = add(drone, name, fn, help)
        sp.add_argument("--url", default="udpout:127.0.0.1:14550", help="MAVLink URL (pymavlink syntax)")
        sp.add_argument("--timeout", type=positive, default=10.0, help="seconds to wait for the vehicle")
        if name == "takeoff":
            sp.add_argument("--alt", type=positive, default=2.0, help="metres above home")
        if name == "move":
            sp.add_argument("--offset", required=True, help="forward,right,down in metres")
            sp.add_argument("--yaw-deg", type=float, default=0.0)
