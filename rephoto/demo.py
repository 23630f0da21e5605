"""`make demo`: the simulator end to end, as far as the pipeline exists today.

1. Renders a gallery of every site's viewpoints under two lightings.
2. Starts the simulated vehicle (a separate process speaking MAVLink) on the indoor site at dusk,
   with an injected scene change, and flies a scripted sequence through the drone client: take off,
   visit three inspection viewpoints, point the gimbal, capture a still at each, land.
3. Logs the flight as MCAP (Foxglove opens it) and writes a summary JSON.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

DEMO_SITE = "indoor"
DEMO_LIGHTING = "dusk"
DEMO_CHANGES = ("damage:wall_east_lower_1:graffiti", "remove:workbench")
DEMO_VIEWPOINTS = 3


def _save_rgb(path: Path, rgb: np.ndarray) -> None:
    import cv2

    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])


def fly_viewpoints(out: Path, *, site: str, lighting: str, changes: tuple[str, ...], n: int) -> dict:
    """Start a vehicle, visit ``n`` viewpoints of ``site`` and capture a still at each."""
    from rephoto.drone.camera import fetch_still
    from rephoto.drone.client import Drone
    from rephoto.flightlog import FlightLog
    from rephoto.sim.serve import ServeConfig, vehicle_process
    from rephoto.sim.sites import get_site
    from rephoto.sim.truth import TruthClient

    viewpoints = list(get_site(site).viewpoints.values())[:n]
    cfg = ServeConfig(site=site, lighting=lighting, changes=changes, mavlink="udpin:127.0.0.1:0", seed=7)
    captures = []
    t_start = time.monotonic()
    with (
        vehicle_process(cfg, timeout_s=240) as (_proc, info),
        Drone.connect(info.connect, timeout_s=30) as drone,
        FlightLog(out / "flight.mcap") as flog,
    ):
        truth = TruthClient(info.truth)  # scoring only: how far the commanded pose is from the true one
        print(f"vehicle up: {info.mavlink}, camera {info.camera}")
        drone.set_mode("GUIDED")
        drone.arm()
        drone.takeoff(1.5, wait=True, timeout_s=60)
        flog.log("airborne")
        for vp in viewpoints:
            print(f"  flying to {vp.name}: {vp.description}")
            flog.command("goto_ned", position=list(vp.position_ned), yaw=vp.yaw)
            drone.goto_ned(np.array(vp.position_ned), vp.yaw, timeout_s=120)
            drone.set_gimbal_pitch(vp.gimbal_pitch, wait=True, timeout_s=10)
            url = drone.capture_still(timeout_s=60)
            rgb = fetch_still(url, timeout_s=30)
            path = out / f"still_{vp.name}.jpg"
            _save_rgb(path, rgb)
            flog.image_rgb(rgb)
            true_pose = truth.camera_pose()
            flog.pose(true_pose, truth=True)
            err = float(np.linalg.norm(true_pose.center - np.asarray(vp.camera_pose().center)))
            captures.append({"viewpoint": vp.name, "still": str(path), "position_error_m": err})
            print(f"    captured {path.name} ({err * 100:.1f} cm from the viewpoint)")
        drone.land(wait=True, timeout_s=120)
        flog.log("landed")
        final = drone.telemetry()
    return {
        "site": site,
        "lighting": lighting,
        "changes": list(changes),
        "captures": captures,
        "battery_remaining_pct": final.battery_remaining_pct,
        "wall_s": time.monotonic() - t_start,
        "flight_log": str(out / "flight.mcap"),
    }


def main(out: Path) -> int:
    from rephoto.bench.render import save_gallery

    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    print("rendering the sites (noon and night) ...")
    gallery = save_gallery(out / "sites.jpg")
    print(f"  gallery: {gallery}")
    print(f"flying a scripted patrol on '{DEMO_SITE}' at {DEMO_LIGHTING} with {', '.join(DEMO_CHANGES)} ...")
    summary = fly_viewpoints(out, site=DEMO_SITE, lighting=DEMO_LIGHTING, changes=DEMO_CHANGES, n=DEMO_VIEWPOINTS)
    summary["gallery"] = str(gallery)
    summary["total_s"] = time.monotonic() - t0
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"done in {summary['total_s']:.0f} s. Results in {out}/: sites.jpg, still_*.jpg, flight.mcap, summary.json")
    print(f"  open the flight log in Foxglove, or: rephoto log summary {out}/flight.mcap")
    return 0
