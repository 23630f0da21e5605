"""The flight set-up the simulator benchmarks share (``bench rephoto``, ``bench basin``, ``bench localize
--sim``): a vehicle process with the client connected to it and its truth channel, and the climb.

The climb is not ``flightsafety.take_off``: that one puts a mission's safety settings on the vehicle
first (the link-loss failsafe, the geofence, the speed cap), which a benchmark's vehicle does not fly
under; these flights keep the vehicle's own settings, so GUIDED, arm and take off is all there is.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any


@contextlib.contextmanager
def sim_vehicle(serve: Any) -> Iterator[tuple[Any, Any, Any]]:
    """A vehicle process (``sim.serve``, started from the ServeConfig ``serve``), the client connected to it
    and its truth channel: (drone, truth, ready info); the process is stopped on exit."""
    from rephoto.drone.client import Drone
    from rephoto.sim.serve import vehicle_process
    from rephoto.sim.truth import TruthClient

    with vehicle_process(serve, timeout_s=180) as (_proc, info), Drone.connect(info.connect, timeout_s=30) as drone:
        yield drone, TruthClient(info.truth), info


def climb(drone: Any, altitude_m: float, *, ready_timeout_s: float | None = None) -> None:
    """GUIDED, arm and take off to ``altitude_m`` (waiting up to 60 s for it), after waiting up to
    ``ready_timeout_s`` for the vehicle to be ready to arm where given."""
    if ready_timeout_s is not None:
        drone.wait_ready(ready_timeout_s)
    drone.set_mode("GUIDED")
    drone.arm()
    drone.takeoff(altitude_m, wait=True, timeout_s=60)


def firmware_version(drone: Any) -> str:
    """The flight code's version from AUTOPILOT_VERSION (major.minor.patch and its type), '' without one."""
    from rephoto.errors import LinkError

    try:
        m = drone.request_message("AUTOPILOT_VERSION", 3.0)
    except (LinkError, AttributeError):
        return ""
    v = int(m.flight_sw_version)
    kind = {0: "-dev", 64: "-alpha", 128: "-beta", 192: "-rc", 255: ""}.get(v & 0xFF, f"-type{v & 0xFF}")
    commit = bytes(m.flight_custom_version).rstrip(b"\0").decode("ascii", "replace")
    return f"{v >> 24}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}{kind}" + (f" ({commit})" if commit else "")


__all__ = ["climb", "firmware_version", "sim_vehicle"]
