"""Hash what the simulator and the pipeline compute from fixed seeds, to show a refactor changed nothing.

    python scripts/behaviour_hash.py > before.json    # on the old commit
    python scripts/behaviour_hash.py > after.json     # on the new one
    diff before.json after.json                       # no output: the same behaviour

Each entry is the SHA-256 of one seeded computation, rounded where floating point may differ in the
last bits between runs of the same code:

- ``render/<site>/<lighting>``: a frame (RGB and metric depth) at the site's first viewpoint;
- ``vehicle/<site>/<preset>``: our vehicle, stepped in-process (no network, no wall clock) through
  take-off, a goto, a body move and a yaw under the preset's wind and position estimate: its true and
  estimated states every 0.1 s;
- ``align/<site>``: DIS flow and key flow between the viewpoint's frame and one 0.3 m to the right;
- ``missions``: what the mission loader makes of every ``missions/*.yaml``.

Flights over MAVLink run on threads and the wall clock, so they are not bit-reproducible; the vehicle
model they fly is what this hashes.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SITES = ("indoor", "yard", "campus")
PRESETS = ("calm", "gnss", "windy", "paper")


def _sha(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def _renders(out: dict[str, str]) -> dict[str, tuple]:
    from rephoto import geometry
    from rephoto.sim.lighting import get_lighting
    from rephoto.sim.render import Renderer
    from rephoto.sim.sites import get_site

    K = geometry.Intrinsics.from_hfov(320, 240, np.deg2rad(70.0))
    frames = {}
    for name in SITES:
        site = get_site(name)
        vp = next(iter(site.viewpoints.values()))
        right = vp.camera_pose()
        moved = geometry.camera_pose_from_vehicle(
            np.asarray(vp.position_ned) + geometry.frd_to_ned(np.array([0.0, 0.3, 0.0]), vp.yaw), vp.yaw,
            vp.gimbal_pitch)
        for lighting in ("noon", "night"):
            with Renderer(site, get_lighting(lighting), []) as r:
                f = r.render(right, K, noise_seed=7)
                out[f"render/{name}/{lighting}"] = _sha(f.rgb, np.round(np.nan_to_num(f.depth, posinf=-1), 4))
                if lighting == "noon":
                    frames[name] = (f.rgb, r.render(moved, K, noise_seed=8).rgb)
    return frames


def _vehicle_flight(site_name: str, preset: str) -> str:
    from rephoto.sim.serve import ServeConfig, vehicle_of

    v, _ = vehicle_of(ServeConfig(site=site_name, conditions=preset, seed=5))
    start = v.state().position_ned.copy()
    v.run(40.0)  # the estimate settles, as pre-arm waits for it
    v.set_mode("GUIDED")
    v.arm()
    v.takeoff(2.0)
    track = []
    script = [(8.0, None), (8.0, ("goto", np.asarray(start) + np.array([1.0, 0.5, -2.5]))),
              (6.0, ("velocity", (0.3, -0.2, 0.0))), (6.0, ("yaw", 0.6)), (6.0, None)]
    for duration, cmd in script:
        if cmd is not None and cmd[0] == "goto":
            v.set_position_target(cmd[1])  # the estimate frame
        elif cmd is not None and cmd[0] == "velocity":
            v.set_velocity_target(np.asarray(cmd[1]))
        elif cmd is not None:
            v.set_yaw(cmd[1])
        for _ in range(round(duration / 0.1)):
            v.run(0.1)
            s = v.state()
            angles = [s.yaw, s.est_yaw, s.roll, s.pitch]
            track.append(np.concatenate([s.position_ned, s.velocity_ned, s.est_position_ned, angles]))
    return _sha(np.round(np.asarray(track), 6))


def _align(out: dict[str, str], frames: dict[str, tuple]) -> None:
    from rephoto.stage2.align import align_images
    from rephoto.stage2.methods import make_method

    method = make_method("dis")
    for name, (a, b) in frames.items():
        res = align_images(a, b, method)
        out[f"align/{name}"] = _sha(np.round(res.flow, 3), np.round(res.keyflow, 3),
                                    np.array([round(res.e_kpa, 4)]))


def _missions(out: dict[str, str]) -> None:
    from rephoto.mission import load_mission

    seen = {}
    for p in sorted((REPO / "missions").glob("*.yaml")):
        try:
            seen[p.name] = repr(load_mission(p))
        except Exception as e:  # a refusal is behaviour too
            seen[p.name] = f"{type(e).__name__}: {e}"
    out["missions"] = hashlib.sha256(json.dumps(seen, sort_keys=True).encode()).hexdigest()[:16]


def main() -> int:
    out: dict[str, str] = {}
    frames = _renders(out)
    for name in SITES:
        for preset in PRESETS:
            out[f"vehicle/{name}/{preset}"] = _vehicle_flight(name, preset)
    _align(out, frames)
    _missions(out)
    json.dump(out, sys.stdout, indent=1, sort_keys=True)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())

