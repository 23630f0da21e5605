"""``rephoto map`` (site maps: build, update, capture, survey) and ``rephoto localize``.

To add a ``map`` sub-command: write its ``cmd_map_<name>(args) -> int`` here (importing what it runs
inside the function), and register it in ``register`` beside the others with
``add(mp, "<name>", cmd_map_<name>, "help")`` and its options."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rephoto.cli._common import add, parse_floats, quiet_colmap
from rephoto.errors import ConfigError


def _known_intrinsics(text: str | None, images_dir: Path):
    """``--intrinsics fx,fy,cx,cy``, with the image size read from the first image."""
    if not text:
        return None
    from rephoto.geometry import Intrinsics
    from rephoto.stage1.features import list_images, read_image_rgb

    fx, fy, cx, cy = parse_floats(text, 4, "--intrinsics")
    names = list_images(images_dir)
    if not names:
        raise ConfigError(f"no images in {images_dir}")
    h, w = read_image_rgb(images_dir / names[0]).shape[:2]
    return Intrinsics(fx, fy, cx, cy, w, h)


def cmd_map_build(args: argparse.Namespace) -> int:
    quiet_colmap(args)
    import dataclasses

    from rephoto.stage1.mapping import MAP_PRESETS, build_map

    config = MAP_PRESETS[args.preset]
    known = _known_intrinsics(args.intrinsics, Path(args.images))
    if known is not None:
        config = dataclasses.replace(config, intrinsics=known)
    version = build_map(Path(args.images), Path(args.out), config)
    print(f"map version {version.name} is current in {args.out}")
    if known is None:
        from rephoto.stage1.mapping import map_camera

        cam = map_camera(version)
        k = cam.intrinsics
        print(f"self-calibrated camera: {cam.model} {k.width}×{k.height}, f {k.fx:.1f} px, principal point "
              f"({k.cx:.1f}, {k.cy:.1f}), distortion {', '.join(f'{d:.4g}' for d in cam.distortion) or 'none'}")
    return 0


def cmd_map_update(args: argparse.Namespace) -> int:
    quiet_colmap(args)
    from rephoto.mission import load_mission
    from rephoto.sitemap import map_status, update_map

    mission = load_mission(args.mission)
    before = map_status(mission, args.data)
    sm = update_map(mission, args.data, force=args.force)
    what = "kept" if before.fresh and not args.force else "built"
    print(f"map {what}: {sm.version} ({before.reason}); {len(sm.targets)} targets registered")
    return 0


def cmd_map_calibrate(args: argparse.Namespace) -> int:
    quiet_colmap(args)
    from rephoto.mission import load_mission
    from rephoto.sitemap import calibrate_map

    sm = calibrate_map(load_mission(args.mission), args.data)
    c = sm.calibration_summary() or {}
    moves = ", ".join(f"{m['name']} {m['length_m']:.2f} m" for m in c.get("moves", []))
    where = "planned from the map" if c.get("planned") else "where the drone hovered"
    print(f"calibration stored with {sm.version}: {where}, at NED "
          f"{[round(x, 2) for x in c.get('position_ned', [])]}, moves {moves}, residual "
          f"{100 * c.get('residual_m', float('nan')):.1f} cm; patrols reuse it under map_policy")
    return 0


def cmd_map_capture(args: argparse.Namespace) -> int:
    from rephoto.mission import load_mission
    from rephoto.stage1.photo_flight import capture, load_waypoints

    mission = load_mission(args.mission, check_files=False)
    out = capture(mission, load_waypoints(args.waypoints), Path(args.out))
    n = len(list((out / "images").glob("*.jpg")))
    print(f"{n} stills in {out}/images (map them with: rephoto map build --images {out}/images --out MAP)")
    return 0


def cmd_map_survey(args: argparse.Namespace) -> int:
    quiet_colmap(args)
    import dataclasses

    from rephoto.sim.simworld import SimWorld
    from rephoto.stage1.survey import survey, survey_preset

    config = survey_preset(args.preset)
    changes: dict = {"speedup": args.speedup}
    if args.viewpoints:
        changes["viewpoints"] = tuple(args.viewpoints.split(","))
    out = survey(SimWorld.for_site(args.site, args.lighting), Path(args.out), dataclasses.replace(config, **changes))
    n = len(list((out / "images").glob("*.jpg")))
    print(f"{n} survey images in {out}/images (map them with: rephoto map build --images {out}/images --out MAP)")
    return 0


def cmd_localize(args: argparse.Namespace) -> int:
    quiet_colmap(args)
    from rephoto.stage1.localize import localize_files

    rows = localize_files(Path(args.map), [Path(p) for p in args.images], Path(args.json) if args.json else None)
    ok = sum(r["success"] for r in rows)
    print(f"localized {ok}/{len(rows)} images" + (f"; wrote {args.json}" if args.json else ""))
    return 0 if ok == len(rows) else 1


def register(sub: Any) -> None:
    """``map build|update|calibrate|capture|survey`` and ``localize``."""
    mp = sub.add_parser("map", help="site maps (pycolmap)").add_subparsers(dest="map_command", required=True)
    mb = add(mp, "build", cmd_map_build, "build a new map version from a folder of photos")
    mb.add_argument("--images", required=True)
    mb.add_argument("--out", required=True, help="map folder (versions are kept; CURRENT moves only on success)")
    mb.add_argument("--intrinsics", default=None, help="known camera fx,fy,cx,cy in pixels (held fixed)")
    mb.add_argument("--preset", default="default", choices=["default", "colmap_defaults"])
    mu = add(mp, "update", cmd_map_update, "make a mission's patrol map current (survey, SfM, calibration, targets)")
    mu.add_argument("--mission", required=True)
    mu.add_argument("--data", default=None, help="data folder (default $REPHOTO_DATA or data/)")
    mu.add_argument("--force", action="store_true", help="rebuild even when the map is fresh")
    mc = add(mp, "calibrate", cmd_map_calibrate, "fly the drone-frame calibration now (real sites: at a spot "
             "planned from the map) and store it with the map; patrols reuse it")
    mc.add_argument("--mission", required=True)
    mc.add_argument("--data", default=None, help="data folder (default $REPHOTO_DATA or data/)")
    cp = add(mp, "capture", cmd_map_capture, "fly a waypoint file over the mission's link and save stills for a map")
    cp.add_argument("--mission", required=True, help="mission YAML (link, safety; its map need not exist yet)")
    cp.add_argument("--waypoints", required=True, help="YAML/JSON: waypoints: [{x, y, z, yaw_deg, pitch_deg}] NED")
    cp.add_argument("--out", required=True, help="folder; stills go to OUT/images (numbered after any there)")
    sv = add(mp, "survey", cmd_map_survey, "fly an automatic survey in the simulator over MAVLink, save the stills")
    sv.add_argument("--site", required=True)
    sv.add_argument("--out", required=True)
    sv.add_argument("--preset", default="default", help="survey plan: tiny, default or dense")
    sv.add_argument("--lighting", default="noon")
    sv.add_argument("--speedup", type=float, default=8.0)
    sv.add_argument("--viewpoints", default=None, help="comma-separated viewpoint names (default: all)")
    lc = add(sub, "localize", cmd_localize, "localize images in a map; JSON with R, t, inliers per image")
    lc.add_argument("--map", required=True)
    lc.add_argument("images", nargs="+")
    lc.add_argument("--json", default=None)
