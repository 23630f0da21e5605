"""``rephoto sim``: the embedded simulator (serve a vehicle, render a snapshot, render training pairs)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rephoto.cli._common import add, parse_floats


def cmd_sim_serve(args: argparse.Namespace) -> int:
    from rephoto.sim import serve

    return serve.main(args.serve_args)


def cmd_sim_snapshot(args: argparse.Namespace) -> int:
    import numpy as np

    from rephoto import geometry
    from rephoto.sim import snapshot

    x, y, z, yaw_deg, pitch_deg = parse_floats(args.pose, 5, "--pose")
    pose = geometry.camera_pose_from_vehicle(np.array([x, y, z]), np.deg2rad(yaw_deg), np.deg2rad(pitch_deg))
    rgb_path, depth_path = snapshot.snapshot(
        site=args.site,
        lighting=args.lighting,
        changes=args.changes or (),
        pose=pose,
        out=Path(args.out),
        width=args.width,
        height=args.height,
        hfov_deg=args.hfov_deg,
        zoom=args.zoom,
        noise_seed=args.seed,
    )
    print(f"wrote {rgb_path} and {depth_path}")
    return 0


def cmd_sim_pairs(args: argparse.Namespace) -> int:
    from rephoto.sim.pairs import SimPairConfig, generate_sim_pairs

    w, h = (int(v) for v in parse_floats(args.size.replace("x", ","), 2, "--size"))
    cfg = SimPairConfig(sites=tuple(args.sites), max_viewpoints=args.viewpoints,
                        pairs_per_viewpoint=args.pairs_per_viewpoint, width=w, height=h, seed=args.seed)
    out = generate_sim_pairs(Path(args.out), cfg, progress=True)
    print(f"simulator pairs in {out} (train with: rephoto train kadfp --data {out} ...)")
    return 0


def register(sub: Any) -> None:
    """``sim serve|snapshot|pairs``."""
    sim = sub.add_parser("sim", help="the embedded simulator").add_subparsers(dest="sim_command", required=True)
    serve = add(sim, "serve", cmd_sim_serve, "run the simulated vehicle (MAVLink + camera) until stopped")
    serve.add_argument("serve_args", nargs=argparse.REMAINDER, help="see `rephoto sim serve --help`")
    snap = add(sim, "snapshot", cmd_sim_snapshot, "render one frame (PNG) and its depth (.npy) at a pose")
    snap.add_argument("--site", required=True)
    snap.add_argument("--lighting", default="noon")
    snap.add_argument("--changes", nargs="*", help="scene changes, e.g. remove:crate_1 damage:wall_east:crack")
    snap.add_argument("--pose", required=True, help="x,y,z,yaw_deg,pitch_deg: vehicle NED position, yaw, gimbal")
    snap.add_argument("--out", required=True)
    snap.add_argument("--width", type=int, default=640)
    snap.add_argument("--height", type=int, default=480)
    snap.add_argument("--hfov-deg", type=float, default=70.0)
    snap.add_argument("--zoom", type=float, default=1.0, help="focal length multiplier")
    snap.add_argument("--seed", type=int, default=None, help="sensor-noise seed (none: noise-free)")

    sp = add(sim, "pairs", cmd_sim_pairs, "render posed training pairs (lighting and scene changes) for KADFP")
    sp.add_argument("--out", required=True)
    sp.add_argument("--sites", nargs="+", default=["indoor", "yard", "campus"])
    sp.add_argument("--viewpoints", type=int, default=None, help="first N viewpoints per site (default all)")
    sp.add_argument("--pairs-per-viewpoint", type=int, default=4)
    sp.add_argument("--size", default="640x480")
    sp.add_argument("--seed", type=int, default=0)
