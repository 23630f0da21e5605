"""``rephoto drone``: talk to a running vehicle over MAVLink (status, takeoff, move, land).

Each command is a short-lived ground station: its client sends the ground-station HEARTBEAT (1 Hz of vehicle
time, on its own thread) from the connection until it exits, through every wait (take-off's wait for the EKF
and the pre-arm checks included), so the vehicle's link-loss failsafe does not fire while it runs. When the
vehicle is armed and has FS_GCS_ENABLE set, the command says on exit (one line on stderr, not an error) that
the failsafe will act FS_GCS_TIMEOUT s later unless another ground station keeps the link.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Iterator
from typing import Any

from rephoto.cli._common import add, parse_floats, positive


@contextlib.contextmanager
def _connect(args: argparse.Namespace) -> Iterator[Any]:
    """The connected drone for the command; on the way out (also after an error) the link-loss note, then close."""
    from rephoto.drone.client import Drone
    from rephoto.drone.failsafe import exit_note

    drone = Drone.connect(args.url, timeout_s=args.timeout)
    try:
        yield drone
    finally:
        try:
            note = exit_note(drone)
        finally:
            drone.close()
        if note:
            print(f"rephoto: {note}", file=sys.stderr)


def cmd_drone_status(args: argparse.Namespace) -> int:
    import dataclasses

    with _connect(args) as drone:
        tel = drone.telemetry()
        data = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in dataclasses.asdict(tel).items()}
        print(json.dumps(data, indent=2, default=str))
    return 0


def cmd_drone_takeoff(args: argparse.Namespace) -> int:
    with _connect(args) as drone:
        drone.set_mode("GUIDED")  # first: the pre-arm checks are those of the mode it arms in
        drone.wait_ready(timeout_s=args.ready_timeout)  # EKF + pre-arm; the firmware's PreArm reasons if not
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
        ("takeoff", cmd_drone_takeoff, "GUIDED, wait until ready to arm, arm and take off"),
        ("move", cmd_drone_move, "move relative to the body frame (FRD metres)"),
        ("land", cmd_drone_land, "land where it is"),
    ):
        sp = add(drone, name, fn, help)
        sp.add_argument("--url", default="udpout:127.0.0.1:14550", help="MAVLink URL (pymavlink syntax)")
        sp.add_argument("--timeout", type=positive, default=10.0, help="seconds to wait for the vehicle")
        if name == "takeoff":
            sp.add_argument("--alt", type=positive, default=2.0, help="metres above home")
            sp.add_argument("--ready-timeout", type=positive, default=90.0,
                            help="seconds to wait for the EKF and the pre-arm checks (ArduPilot SITL: ~37 s of "
                                 "simulated time after a cold start)")
        if name == "move":
            sp.add_argument("--offset", required=True, help="forward,right,down in metres")
            sp.add_argument("--yaw-deg", type=float, default=0.0)
