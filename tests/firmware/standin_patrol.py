"""A stand-in for ``rephoto patrol`` that needs no map: the real patrol (``run_patrol``: the drone client, the
mission's safety set on the vehicle, take-off, the archive, the landing) with the vision left out. Each target
is a painted photo with no anchor (no transit), and its "flight" flies a square of GUIDED position targets on
the vehicle until ``FLY_S`` pass or the vehicle leaves GUIDED, then takes a still over MAVLink.

    python tests/firmware/standin_patrol.py patrol --mission M --vehicle URL --data D --reports R

The bench's rig runs it in place of ``rephoto`` (``FaultsConfig.rephoto_cmd``), so a fault trial runs
in a test in seconds instead of after a map build of minutes. Prints the patrol's summary as the CLI does.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np

from rephoto import geometry as g
from rephoto.errors import CameraError, LinkError
from rephoto.rephotograph import RephotoResult

FLY_S = 25.0  # wall seconds of flying per target at most
SIDE_M = 1.0  # the square's side
K = g.Intrinsics(457.0, 457.0, 319.5, 239.5, 640, 480)


def _photo(path: Path) -> Path:
    rng = np.random.default_rng(0)
    small = rng.integers(30, 226, (60, 80, 3), dtype=np.uint8)
    cv2.imwrite(str(path), cv2.resize(small, (640, 480), interpolation=cv2.INTER_CUBIC))
    return path


def painted_map(mission, root, _config):
    """A SiteMap of the mission's targets: painted photos, an identity-like calibration, no anchor."""
    from rephoto.sitemap import SiteMap, TargetEntry
    from rephoto.stage1.calibration import calibrate_from_poses

    version = Path(root) / "standin-map"
    version.mkdir(parents=True, exist_ok=True)
    photo = _photo(version / "target.png")
    targets = {t.id: TargetEntry(t.id, photo, g.Pose(np.eye(3), [0.0, 0.0, 2.0]), "") for t in mission.targets}
    shots = [g.camera_pose_from_vehicle(np.array(m, float), 0.0) for m in ([0, 0, 0], [0, 1, 0], [0, 0, -1],
                                                                           [1, 0, 0])]
    return SiteMap(version, K, calibrate_from_poses(*shots), None, targets, {})


def fly_square(drone, camera_source, _localizer, _calibration, target, _K, _config, _log, capture=None, **_kw):
    """GUIDED position targets around where the vehicle is, until FLY_S pass or it leaves GUIDED."""
    t0 = time.monotonic()
    start = np.asarray(drone.telemetry().position_ned, float)
    corners = [start + np.array(c) for c in ([SIDE_M, 0, 0], [SIDE_M, SIDE_M, 0], [0, SIDE_M, 0], [0, 0, 0])]
    reason, final = "flown", None
    try:
        while time.monotonic() - t0 < FLY_S:
            for c in corners:
                drone.goto_ned(c, 0.0, timeout_s=30.0, tolerance_m=0.2)
        final = (capture or camera_source)()
    except (LinkError, CameraError) as e:  # ModeChanged is a LinkError: a failsafe took the vehicle
        reason = f"stopped: {e}"
    ok = final is not None
    return RephotoResult(
        target_id=target.id, success=ok, reason=reason, target_image=target.image, final_image=final,
        final_key_flow=np.zeros((0, 4), np.float32), e_kpa_stage1=math.nan, e_kpa_final=1.0 if ok else math.nan,
        e_kpa_history=[], decisions=[], poses=[], iterations=0, flight_s=time.monotonic() - t0,
        compute_s_per_iter=[], timings={}, coarse=None)


def no_flow(target_rgb, _current_rgb):
    """No motion: a zero flow and a small grid of still key points."""
    h, w = target_rgb.shape[:2]
    grid = np.array([(x, y) for x in (100, 300, 500) for y in (100, 240, 380)], np.float32)
    return SimpleNamespace(flow=np.zeros((h, w, 2), np.float32), keyflow=np.c_[grid, grid], e_kpa=0.0)


def main(argv: list[str]) -> int:
    from rephoto.cli.patrol import _print_patrol
    from rephoto.patrol import PatrolDeps, resolve_patrol, run_patrol

    p = argparse.ArgumentParser(prog="standin_patrol.py")
    p.add_argument("command", choices=["patrol"])
    p.add_argument("--mission", required=True)
    p.add_argument("--vehicle", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--reports", default=None)
    p.add_argument("--resume", default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    deps = PatrolDeps(site_map=painted_map, rephotograph=fly_square, localizer=lambda _sm, _p: object(),
                      aligner=no_flow)
    resume = resolve_patrol(args.data, args.resume) if args.resume else None
    res = run_patrol(args.mission, root=args.data, reports=args.reports, resume=resume, vehicle_url=args.vehicle,
                     deps=deps)
    _print_patrol(res)
    return 0 if res.status == "complete" else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
