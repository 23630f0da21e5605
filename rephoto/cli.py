"""The `rephoto` command line. Each command imports its machinery lazily so `--help` stays fast.

A RephotoError becomes one line on stderr and exit status 2, with no traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from rephoto.errors import ConfigError, RephotoError

log = logging.getLogger("rephoto")


# ---- argument parsing helpers ---------------------------------------------------------------


def parse_floats(text: str, n: int | tuple[int, ...], field: str) -> list[float]:
    """'1,2,3' -> [1.0, 2.0, 3.0]; ConfigError naming ``field`` when malformed."""
    counts = (n,) if isinstance(n, int) else n
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if not all(math.isfinite(v) for v in values):
        raise ConfigError(f"{field}: numbers must be finite, got {text!r}")
    if len(values) not in counts:
        want = " or ".join(str(c) for c in counts)
        raise ConfigError(f"{field}: expected {want} comma-separated numbers, got {text!r}")
    return values


def positive(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return v


# ---- sim ------------------------------------------------------------------------------------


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


# ---- drone ----------------------------------------------------------------------------------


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


# ---- stage 1 --------------------------------------------------------------------------------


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
    _quiet_colmap(args)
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


def _quiet_colmap(args: argparse.Namespace) -> None:
    from rephoto.stage1.features import set_colmap_verbosity

    set_colmap_verbosity(args.verbose >= 2)


def cmd_map_survey(args: argparse.Namespace) -> int:
    _quiet_colmap(args)
    import dataclasses

    from rephoto.sim.world import SimWorld
    from rephoto.stage1.survey import survey, survey_preset

    config = survey_preset(args.preset)
    changes: dict = {"speedup": args.speedup}
    if args.viewpoints:
        changes["viewpoints"] = tuple(args.viewpoints.split(","))
    out = survey(SimWorld.for_site(args.site, args.lighting), Path(args.out), dataclasses.replace(config, **changes))
    n = len(list((out / "images").glob("*.jpg")))
    print(f"{n} survey images in {out}/images (map them with: rephoto map build --images {out}/images --out MAP)")
    return 0


def cmd_map_capture(args: argparse.Namespace) -> int:
    from rephoto.mission import load_mission
    from rephoto.stage1.capture import capture, load_waypoints

    mission = load_mission(args.mission, check_files=False)
    out = capture(mission, load_waypoints(args.waypoints), Path(args.out))
    n = len(list((out / "images").glob("*.jpg")))
    print(f"{n} stills in {out}/images (map them with: rephoto map build --images {out}/images --out MAP)")
    return 0


def cmd_localize(args: argparse.Namespace) -> int:
    _quiet_colmap(args)
    from rephoto.stage1.localize import localize_files

    rows = localize_files(Path(args.map), [Path(p) for p in args.images], Path(args.json) if args.json else None)
    ok = sum(r["success"] for r in rows)
    print(f"localized {ok}/{len(rows)} images" + (f"; wrote {args.json}" if args.json else ""))
    return 0 if ok == len(rows) else 1


def cmd_bench_localize(args: argparse.Namespace) -> int:
    _quiet_colmap(args)
    from rephoto.bench import localize
    from rephoto.bench.common import markdown_table

    if not (args.real or args.sim):
        raise ConfigError("bench localize: give --sim, --real or both")
    if args.sim:
        from dataclasses import replace

        from rephoto.bench import localize_sim

        work = Path(args.work) if args.work else None
        sim_cfg = localize_sim.QUICK if args.quick else localize_sim.SimBenchConfig()
        if args.queries:
            sim_cfg = replace(sim_cfg, queries_per_lighting=args.queries)
        if args.flight_speedup:
            sim_cfg = replace(sim_cfg, flight_speedup=args.flight_speedup)
        if args.survey:
            from rephoto.stage1.survey import survey_preset

            sim_cfg = replace(sim_cfg, survey=replace(survey_preset(args.survey), viewpoints=sim_cfg.survey.viewpoints,
                                                      max_viewpoints=sim_cfg.survey.max_viewpoints))
        print(markdown_table(localize_sim.run_sim(Path(args.out), args.sites, quick=args.quick, work_dir=work,
                                                  config=sim_cfg)))
        print(f"results in {args.out}/localize_sim.json and .md")
    if args.real:
        scenes, scale, baseline = args.scenes, args.scale, not args.no_baseline
        if args.quick:  # one scene at half resolution, no COLMAP baselines
            scenes, scale, baseline = scenes or ["Herz-Jesus-P8"], 0.5 if args.scale == 1.0 else args.scale, False
        rows = localize.run_real(Path(args.out), scenes, scale=scale, with_baseline=baseline,
                                 selfcal=not args.no_selfcal)
        print(markdown_table(rows, localize.COLUMNS))
        print(f"results in {args.out}/localize_real.json and .md")
    return 0


# ---- stage 2 --------------------------------------------------------------------------------


def cmd_align(args: argparse.Namespace) -> int:
    from rephoto.stage2 import align
    from rephoto.stage2.keyflow import KeyFlowConfig
    from rephoto.stage2.methods import KADFPInferenceConfig

    positional = [a for a in (args.target, args.current) if a is not None]
    if len(positional) != (0 if args.pairs is not None else 2):
        raise ConfigError("align: give TARGET and CURRENT, or --pairs FILE.csv")
    if args.pairs is not None:
        return _align_batch(args)
    Ks = []  # 3×3 K per photo from 'fx,fy,cx,cy' (its own pixels, centres at integers), or None
    for who, text in (("target", args.target_intrinsics), ("current", args.current_intrinsics)):
        fx, fy, cx, cy = parse_floats(text, 4, f"--{who}-intrinsics") if text is not None else (1, 1, 0, 0)
        if fx <= 0 or fy <= 0:
            raise ConfigError(f"--{who}-intrinsics: focal lengths must be > 0, got {text!r}")
        Ks.append(None if text is None else [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if (Ks[0] is None) != (Ks[1] is None):
        raise ConfigError("--target-intrinsics and --current-intrinsics: give both or neither")
    result = align.align_files(
        Path(args.target), Path(args.current), Path(args.out), method=args.method,
        checkpoint=Path(args.checkpoint) if args.checkpoint else None,
        cfg=KeyFlowConfig() if args.no_refine else None,
        kadfp=KADFPInferenceConfig(fuse=None) if args.no_fuse else None,
        K_target=Ks[0], K_current=Ks[1],
    )
    if not result.aligned:
        print(f"not aligned ({args.method}): {result.reason}; wrote {args.out}", file=sys.stderr)
        return 3
    print(f"E_kpa {result.e_kpa:.2f} px over {result.n_keyflow} key flows ({args.method}); wrote {args.out}")
    return 0


def _align_batch(args: argparse.Namespace) -> int:
    from rephoto.stage2.batch import align_pairs
    from rephoto.stage2.keyflow import KeyFlowConfig
    from rephoto.stage2.methods import KADFPInferenceConfig

    if args.target_intrinsics or args.current_intrinsics:
        raise ConfigError("--pairs: give intrinsics per pair in the file (target_intrinsics, current_intrinsics)")
    s = align_pairs(args.pairs, args.out, method=args.method, checkpoint=args.checkpoint,
                    cfg=KeyFlowConfig() if args.no_refine else None,
                    kadfp=KADFPInferenceConfig(fuse=None) if args.no_fuse else None)
    for r in s["rows"]:
        e = "-" if r["e_kpa"] is None else f"{r['e_kpa']:.2f} px"
        print(f"{r['name']}: {'aligned' if r['aligned'] else 'not aligned'}, E_kpa {e}, {r['n_keyflow']} key flows")
    median = "-" if s["median_pair_s"] is None else f"{s['median_pair_s']:.2f} s"
    print(f"{s['aligned']}/{s['pairs']} aligned ({s['method']}); model loaded in {s['model_load_s']:.2f} s, "
          f"{median} per pair (median); wrote {args.out}/pairs.csv")
    return 0 if s["aligned"] == s["pairs"] else 3


def cmd_train_kadfp(args: argparse.Namespace) -> int:
    from rephoto.stage2.kadfp import train

    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    from dataclasses import replace

    from rephoto.stage2.kadfp.config import EncoderKind

    cfg = train.resolve_config(args.preset)
    if args.encoder:  # the Table II ablations: RAFT's CNN encoder, no keypoints loss
        cfg = replace(cfg, model=replace(cfg.model, encoder=EncoderKind(args.encoder)))
    if args.no_kp_loss:
        cfg = replace(cfg, loss=replace(cfg.loss, alpha_kp=0.0))
    if args.hold_out is not None:  # scene folder names that never train ("" holds none out)
        cfg = replace(cfg, data=replace(cfg.data, hold_out=tuple(n for n in args.hold_out.split(",") if n)))
    ckpt = train.train(
        cfg, Path(args.out), data_dirs=[Path(d) for d in args.data], resume=not args.no_resume,
        max_steps=args.max_steps, init=Path(args.init) if args.init else None,
    )
    print(f"checkpoint: {ckpt}")
    return 0


def cmd_train_export(args: argparse.Namespace) -> int:
    from rephoto.stage2.kadfp.checkpoint import export_weights, load_model
    from rephoto.stage2.kadfp.model import count_parameters
    from rephoto.stage2.kadfp.provenance import loss_summary, training_markdown

    src = Path(args.checkpoint)
    model, blob = load_model(src)
    record = {"command": args.command or "", "data": list(args.data), "preset": args.preset or "",
              "wall": args.wall or "", "machine": args.machine or "", "note": args.note or "",
              "parameters": count_parameters(model), "loss": loss_summary(src.parent / "loss_log.jsonl")}
    out = export_weights(model, blob, Path(args.out), training=record)
    record["size_mb"] = round(out.stat().st_size / 1e6, 2)
    md = out.with_name("TRAINING.md")
    md.write_text(training_markdown(record))
    print(f"inference weights: {out} ({record['size_mb']} MB, step {blob.get('step')}); how: {md}")
    return 0


# ---- missions and logs ----------------------------------------------------------------------


def cmd_mission_validate(args: argparse.Namespace) -> int:
    """Every file is checked; every problem is one ``file:line: field: message`` line on stderr; exit 2 if any."""
    from rephoto.mission import MissionError, load_mission

    failed = False
    for path in args.missions:
        try:
            m = load_mission(path)
        except MissionError as e:
            print("\n".join(e.errors), file=sys.stderr)
            failed = True
        except RephotoError as e:  # an unreadable file: the message names it
            print(e, file=sys.stderr)
            failed = True
        else:
            print(f"{path}: ok ({m.site.kind} site {m.site.name!r}, {len(m.targets)} targets)")
    return 2 if failed else 0


def cmd_mission_schema(args: argparse.Namespace) -> int:
    from rephoto.mission import mission_json_schema

    text = json.dumps(mission_json_schema(), indent=2) + "\n"
    if args.out:
        Path(args.out).write_text(text)
    else:
        print(text, end="")
    return 0


def cmd_log_summary(args: argparse.Namespace) -> int:
    from rephoto.flightlog import format_summary, summarize

    print(format_summary(summarize(args.file)))
    return 0


# ---- benchmarks -----------------------------------------------------------------------------


def cmd_bench_render(args: argparse.Namespace) -> int:
    from rephoto.bench import render

    rows = render.run(Path(args.out), sites=args.sites, frames=args.frames, width=args.width, height=args.height)
    from rephoto.bench.common import markdown_table

    print(markdown_table(rows))
    print(f"results in {args.out}/render.json and render.md")
    return 0


def _named_checkpoints(items: list[str] | None) -> dict[str, Path]:
    """``--checkpoint NAME=PATH`` (repeated) for the KADFP variants (``bench.align.KADFP_VARIANTS``)."""
    from rephoto.bench.align import KADFP_VARIANTS

    out = {}
    for item in items or []:
        name, sep, path = item.partition("=")
        if not sep or name not in KADFP_VARIANTS:
            raise ConfigError(f"--checkpoint: expected {'|'.join(KADFP_VARIANTS)}=PATH, got {item!r}")
        out[name] = Path(path)
    return out


def cmd_bench_align(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from rephoto.bench import align

    checkpoints = _named_checkpoints(args.checkpoint)
    methods = tuple(args.methods.split(",")) if args.methods else align.DEFAULT_METHODS
    preset = align.BENCH_PRESETS["quick" if args.quick else "full"]
    config = replace(preset, keyflow_radius=args.keyflow_radius,
                     skip_sites=tuple(s for s in (args.skip_sites or "").split(",") if s))
    align.run(Path(args.out), methods=methods, checkpoints=checkpoints, quick=args.quick, config=config,
              real_dir=Path(args.real_dir) if args.real_dir else align.REAL_DIR)
    print((Path(args.out) / "align.md").read_text())
    return 0


def cmd_bench_cameras(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from rephoto.bench import cameras

    config = None
    if args.methods:
        config = replace(cameras.BENCH_PRESETS["quick" if args.quick else "full"],
                         methods=tuple(args.methods.split(",")))
    cameras.run(Path(args.out), quick=args.quick, config=config,
                real_dir=Path(args.real_dir) if args.real_dir else cameras.REAL_DIR)
    print((Path(args.out) / "cameras.md").read_text())
    return 0


def cmd_bench_batch(args: argparse.Namespace) -> int:
    from rephoto.bench import batch

    config = batch.config_from(args.quick, args.pairs, args.methods, args.checkpoint)
    batch.run(Path(args.out), quick=args.quick, config=config, work_dir=Path(args.work) if args.work else None,
              real_dir=Path(args.real_dir) if args.real_dir else batch.REAL_DIR)
    print((Path(args.out) / "batch.md").read_text())
    return 0


def cmd_bench_rephoto(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from rephoto.bench import rephoto as bench_rephoto

    config = bench_rephoto.QUICK if args.quick else bench_rephoto.RephotoBenchConfig()
    changes: dict = {"checkpoints": _named_checkpoints(args.checkpoint), "method": args.method,
                     "conditions": args.conditions, "calibration_conditions": args.calibration_conditions}
    if args.modes:
        changes["modes"] = tuple(m.strip() for m in args.modes.split(",") if m.strip())
    if args.trials is not None:
        counts = [int(v) for v in parse_floats(args.trials, (1, len(bench_rephoto.SITES)), "--trials")]
        changes["trials"] = dict(zip(bench_rephoto.SITES, counts * (len(bench_rephoto.SITES) // len(counts)),
                                     strict=True))
    config = replace(config, **changes)
    bench_rephoto.run(Path(args.out), sites=args.sites, quick=args.quick, config=config,
                      json_out=Path(args.json) if args.json else None,
                      work_dir=Path(args.work) if args.work else None,
                      command="rephoto " + " ".join(sys.argv[1:]))
    print((Path(args.out) / "rephoto.md").read_text())
    return 0


def cmd_sim_pairs(args: argparse.Namespace) -> int:
    from rephoto.sim.pairs import SimPairConfig, generate_sim_pairs

    w, h = (int(v) for v in parse_floats(args.size.replace("x", ","), 2, "--size"))
    cfg = SimPairConfig(sites=tuple(args.sites), max_viewpoints=args.viewpoints,
                        pairs_per_viewpoint=args.pairs_per_viewpoint, width=w, height=h, seed=args.seed)
    out = generate_sim_pairs(Path(args.out), cfg, progress=True)
    print(f"simulator pairs in {out} (train with: rephoto train kadfp --data {out} ...)")
    return 0


def cmd_bench_change(args: argparse.Namespace) -> int:
    from rephoto.bench import change

    change.run(Path(args.out), quick=args.quick)
    print((Path(args.out) / "change.md").read_text())
    return 0


def cmd_bench_realsite(args: argparse.Namespace) -> int:
    import dataclasses

    from rephoto.bench import realsite

    config = dataclasses.replace(realsite.QUICK if args.quick else realsite.RealSiteConfig(), baseline=args.baseline)
    res = realsite.main(config, Path(args.out))
    print((Path(args.out) / "realsite.md").read_text())
    if "ratio_real_to_sim" in res:
        print(f"mean final E_kpa: real site {res['mean_final_real']:.2f} px, simulator site "
              f"{res['mean_final_sim']:.2f} px (ratio {res['ratio_real_to_sim']:.2f})")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from rephoto.report.html import build_for

    page = build_for(args.run, Path(args.archive), Path(args.out))
    print(f"report: {page}")
    return 0


def _print_patrol(res) -> None:
    print(f"patrol {res.patrol_id}: {res.status}; archive {res.archive_root}/patrols/{res.patrol_id}")
    for r in res.rows:
        print(f"  {r['target_id']}: {r['status']} E_kpa stage1 {r.get('e_kpa_stage1')} final {r.get('e_kpa_final')} "
              f"change {r.get('change_score')}")
    if res.report is not None:
        print(f"report: {res.report}")


def cmd_patrol(args: argparse.Namespace) -> int:
    _quiet_colmap(args)
    from rephoto.patrol import resolve_patrol, run_patrol

    resume = resolve_patrol(args.data, args.resume) if args.resume else None
    res = run_patrol(args.mission, root=args.data, reports=args.reports, resume=resume, vehicle_url=args.vehicle)
    _print_patrol(res)
    return 0 if res.status == "complete" else 1


def cmd_fly(args: argparse.Namespace) -> int:
    _quiet_colmap(args)
    from rephoto.mission import RealSite, load_mission
    from rephoto.patrol import run_patrol, running_vehicle

    mission = load_mission(args.mission)
    mission.target(args.target)
    url = args.vehicle
    if url is None and not isinstance(mission.site, RealSite) and running_vehicle(mission.link.mavlink):
        url = mission.link.mavlink
    print(f"flying {args.target} on " + (url or "the mission's own simulated vehicle (none answered at "
                                               f"{mission.link.mavlink})"))
    res = run_patrol(args.mission, root=args.data, reports=args.reports, vehicle_url=url, only=[args.target])
    _print_patrol(res)
    return 0 if res.rows and res.rows[0]["status"] == "ok" else 1


def cmd_map_update(args: argparse.Namespace) -> int:
    _quiet_colmap(args)
    from rephoto.mission import load_mission
    from rephoto.sitemap import map_status, update_map

    mission = load_mission(args.mission)
    before = map_status(mission, args.data)
    sm = update_map(mission, args.data, force=args.force)
    what = "kept" if before.fresh and not args.force else "built"
    print(f"map {what}: {sm.version} ({before.reason}); {len(sm.targets)} targets registered")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    _quiet_colmap(args)
    from rephoto import demo

    return demo.main(Path(args.out))


# ---- parser ---------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rephoto", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    p.add_argument("--signing-key-file", default=None, metavar="PATH",
                   help="MAVLink 2 signing key for every link this command opens, and the simulated vehicles it "
                        "starts (64 hex digits or 32 bytes; default $REPHOTO_MAVLINK_KEY(_FILE); never in a mission)")
    sub = p.add_subparsers(dest="command", required=True)

    def add(parent, name: str, fn: Callable[[argparse.Namespace], int], help: str) -> argparse.ArgumentParser:
        sp = parent.add_parser(name, help=help, description=help)
        sp.set_defaults(func=fn)
        return sp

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

    al = add(sub, "align", cmd_align, "dense flow, key flow and E_kpa between a target photo and a current view")
    al.add_argument("target", nargs="?")
    al.add_argument("current", nargs="?")
    al.add_argument("--pairs", default=None, metavar="FILE.csv",
                    help="align every pair of a CSV file (target,current[,name,target_intrinsics,"
                         "current_intrinsics]) with one model load, into --out/NAME/")
    al.add_argument("--out", required=True)
    al.add_argument("--method", default="kadfp", choices=["kadfp", "dis", "sift"])
    al.add_argument("--checkpoint", default=None, help="KADFP weights (default: the shipped checkpoint)")
    al.add_argument("--no-refine", action="store_true",
                    help="key flow on the raw flow ends (the paper's rule), without the Lucas–Kanade "
                         "refinement at keypoints that KADFP uses by default")
    al.add_argument("--no-fuse", action="store_true",
                    help="KADFP's dense flow as the network gives it, without the per-pixel fusion with DIS")
    for who in ("target", "current"):
        al.add_argument(f"--{who}-intrinsics", default=None, metavar="FX,FY,CX,CY",
                        help=f"the {who} camera's intrinsics in its photo's pixels (give both: the current photo "
                             "is put on the target's grid by K_t K_c^-1; else, for photos of different sizes, "
                             "by a similarity fitted to SIFT matches)")

    train = sub.add_parser("train", help="train models").add_subparsers(dest="train_command", required=True)
    tk = add(train, "kadfp", cmd_train_kadfp, "train KADFP (resumes from the checkpoint in --out)")
    tk.add_argument("--preset", default="small")
    tk.add_argument("--out", required=True)
    tk.add_argument("--data", nargs="*", default=[], help="folders of photos for the synthetic-warp losses")
    tk.add_argument("--max-steps", type=int, default=None)
    tk.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    tk.add_argument("--no-resume", action="store_true")
    tk.add_argument("--encoder", choices=("twins", "cnn"), default=None, help="override the preset's feature encoder")
    tk.add_argument("--no-kp-loss", action="store_true", help="train without the keypoints loss (α = 0)")
    tk.add_argument("--init", default=None, help="start from this checkpoint's weights (a new run; same model)")
    tk.add_argument("--hold-out", default=None, metavar="NAME[,NAME...]",
                    help="Strecha-style scene folders that never train (overrides the preset's), e.g. Herz-Jesus-P8")
    te = add(train, "export", cmd_train_export, "strip a training checkpoint to inference weights")
    te.add_argument("checkpoint")
    te.add_argument("--out", required=True)
    te.add_argument("--command", default=None, help="the training command, recorded in the weights")
    te.add_argument("--data", nargs="*", default=[], help="the training data folders, recorded")
    te.add_argument("--preset", default=None, help="the training preset, recorded")
    te.add_argument("--wall", default=None, help="the wall-clock time of the training, recorded")
    te.add_argument("--machine", default=None, help="where it was trained, recorded")
    te.add_argument("--note", default=None, help="a remark for TRAINING.md")

    mission = sub.add_parser("mission", help="patrol missions").add_subparsers(dest="mission_command", required=True)
    mv = add(mission, "validate", cmd_mission_validate, "check mission files (schema, names, files)")
    mv.add_argument("missions", nargs="+")
    ms = add(mission, "schema", cmd_mission_schema, "print the mission JSON Schema (for editors)")
    ms.add_argument("--out", default=None)

    lg = sub.add_parser("log", help="flight logs (MCAP)").add_subparsers(dest="log_command", required=True)
    add(lg, "summary", cmd_log_summary, "topics, schemas and counts of an MCAP flight log").add_argument("file")

    bench = sub.add_parser("bench", help="benchmarks (JSON + markdown)").add_subparsers(
        dest="bench_command", required=True
    )
    br = add(bench, "render", cmd_bench_render, "renderer milliseconds per frame, per site")
    br.add_argument("--out", default="reports/bench")
    br.add_argument("--sites", nargs="*", default=None)
    br.add_argument("--frames", type=int, default=30)
    br.add_argument("--width", type=int, default=640)
    br.add_argument("--height", type=int, default=480)

    bl = add(bench, "localize", cmd_bench_localize, "localization accuracy against ground truth")
    bl.add_argument("--real", action="store_true", help="the Strecha scenes in ../shared/data/real")
    bl.add_argument("--sim", action="store_true", help="the simulator sites: map under one lighting, queries under all")
    bl.add_argument("--quick", action="store_true",
                    help="--sim on one site with a small map (≤ 10 min); --real: Herz-Jesus-P8 at half scale, "
                         "no baselines")
    bl.add_argument("--no-baseline", action="store_true", help="--real without the COLMAP-defaults maps")
    bl.add_argument("--no-selfcal", action="store_true", help="--real without the self-calibrated map")
    bl.add_argument("--sites", nargs="*", default=None)
    bl.add_argument("--scenes", nargs="*", default=None)
    bl.add_argument("--scale", type=float, default=1.0, help="image scale for the real scenes")
    bl.add_argument("--work", default=None,
                    help="--sim work folder, kept: a rerun reuses the site maps built there")
    bl.add_argument("--queries", type=int, default=None, help="--sim queries per lighting")
    bl.add_argument("--survey", default=None,
                    help="--sim map survey plan (dense: ~1.5× the images of default)")
    bl.add_argument("--flight-speedup", type=float, default=None, help="--sim flights' simulator speedup")
    bl.add_argument("--out", default="reports/bench")

    ba = add(bench, "align", cmd_bench_align, "dense flow and key flow against ground truth (sim + real photos)")
    ba.add_argument("--quick", action="store_true")
    ba.add_argument("--out", default="reports/bench")
    ba.add_argument("--methods", default=None, help="comma-separated, e.g. dis,sift,kadfp")
    ba.add_argument("--checkpoint", action="append", help="NAME=PATH for kadfp, kadfp_cnn, kadfp_nokp")
    ba.add_argument("--real-dir", default=None, help="folder of real photos (default ../shared/data/real)")
    ba.add_argument("--skip-sites", default=None,
                    help="comma-separated Strecha sites not to score (e.g. Herz-Jesus), beside those trained on")
    ba.add_argument("--keyflow-radius", type=float, default=None,
                    help="score every method with this key-flow radius r (px) instead of its own (2)")
    bm = add(bench, "cameras", cmd_bench_cameras,
             "align real pairs whose current photo comes from another camera (size, zoom, crop, EXIF rotation)")
    bm.add_argument("--quick", action="store_true", help="one Strecha pair at 480 px (< 1 min)")
    bm.add_argument("--out", default="reports/bench")
    bm.add_argument("--methods", default=None, help="comma-separated (default kadfp,dis)")
    bm.add_argument("--real-dir", default=None, help="folder of real photos (default ../shared/data/real)")

    bb = add(bench, "batch", cmd_bench_batch,
             "seconds per 640×480 pair of `rephoto align --pairs`: KADFP against DIS and SIFT in the same run")
    bb.add_argument("--pairs", type=int, default=None, help="pairs (default 24; --quick 6)")
    bb.add_argument("--quick", action="store_true", help="6 pairs")
    bb.add_argument("--methods", default=None, help="comma-separated (default kadfp,dis,sift)")
    bb.add_argument("--checkpoint", default=None, help="KADFP weights (default: the shipped checkpoint)")
    bb.add_argument("--out", default="reports/bench")
    bb.add_argument("--work", default=None, help="keep the pairs and each method's output here")
    bb.add_argument("--real-dir", default=None, help="folder of real photos (default ../shared/data/real)")

    bc = add(bench, "change", cmd_bench_change, "change detection against ground-truth masks, vs plain differencing")
    bc.add_argument("--quick", action="store_true")
    bc.add_argument("--out", default="reports/bench")

    brs = add(bench, "realsite", cmd_bench_realsite,
              "a kind: real patrol end to end against a separate vehicle process (capture, map without intrinsics)")
    brs.add_argument("--quick", action="store_true", help="two targets")
    brs.add_argument("--baseline", action="store_true", help="also patrol the same targets as a kind: sim mission")
    brs.add_argument("--out", default="reports/bench/realsite")

    bp = add(bench, "rephoto", cmd_bench_rephoto, "closed-loop rephotography in the simulator: Tables I and II")
    bp.add_argument("--quick", action="store_true", help="stage1 and full, 3 trials per site (≤ 10 min)")
    bp.add_argument("--json", default=None, help="also write {trials, tables} here")
    bp.add_argument("--out", default="reports/bench/rephoto")
    bp.add_argument("--sites", nargs="*", default=None)
    bp.add_argument("--modes", default=None, help="comma-separated, of stage1,full,cnn_encoder,no_kp_loss,"
                    "no_interleave,6dof,capture")
    bp.add_argument("--trials", default=None, help="trials per site: N, or N,N,N for indoor,yard,campus "
                    "(default 12,7,5; quick 3)")
    bp.add_argument("--method", default="dis", choices=("dis", "sift", "kadfp"), help="flow method without KADFP")
    bp.add_argument("--conditions", default="calm",
                    help="flight conditions preset of the vehicle: calm | gnss | windy | paper (default calm)")
    bp.add_argument("--calibration-conditions", default=None,
                    help="fly the drone-frame calibration under this preset instead (e.g. calm, for windy)")
    bp.add_argument("--checkpoint", action="append", help="kadfp=PATH (full), kadfp_cnn=PATH, kadfp_nokp=PATH")
    bp.add_argument("--work", default=None, help="keep maps here and reuse them (default: a temporary folder)")

    from rephoto.bench import faults as bench_faults
    from rephoto.bench import fuzz as bench_fuzz
    from rephoto.bench import soak as bench_soak

    for bench_module in (bench_faults, bench_fuzz, bench_soak):  # each defines its own options
        bench_module.add_parser(bench, add)

    rp = add(sub, "report", cmd_report, "HTML + CSV report of a patrol (RUN: patrol id, latest or all) and the index")
    rp.add_argument("run")
    rp.add_argument("--archive", default="data/archive")
    rp.add_argument("--out", default="reports")

    pt = add(sub, "patrol", cmd_patrol, "run a patrol of a mission: map if stale, every target, archive, report")
    pt.add_argument("--mission", required=True)
    pt.add_argument("--resume", default=None, metavar="PATROL_ID", help="resume a patrol (or 'latest')")
    pt.add_argument("--vehicle", default=None, help="MAVLink URL of a running vehicle (default: the mission's sim)")
    pt.add_argument("--data", default=None, help="data folder (default $REPHOTO_DATA or data/)")
    pt.add_argument("--reports", default=None, help="report folder (default $REPHOTO_REPORTS or DATA/reports)")
    fl = add(sub, "fly", cmd_fly, "rephotograph one target of a mission (a running vehicle at its link, else its sim)")
    fl.add_argument("--mission", required=True)
    fl.add_argument("--target", required=True)
    fl.add_argument("--vehicle", default=None, help="MAVLink URL of a running vehicle")
    fl.add_argument("--data", default=None)
    fl.add_argument("--reports", default=None)

    demo = add(sub, "demo", cmd_demo, "the demo on the simulator (what `make demo` runs)")
    demo.add_argument("--out", default="reports/demo")
    return p


def use_signing_key(path: str) -> None:
    """Check the key file, and hand it to every link and vehicle process of this command (through the environment)."""
    from rephoto.drone import signing

    signing.load_key(path)
    os.environ[signing.KEY_FILE_ENV] = str(Path(path).resolve())
    os.environ.pop(signing.KEY_ENV, None)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    for i in range(len(argv) - 1):  # `sim serve` options belong to the vehicle process's own parser
        if argv[i : i + 2] == ["sim", "serve"]:
            argv = [*argv[: i + 2], "--", *argv[i + 2 :]]
            break
    args = build_parser().parse_args(argv)
    level = logging.DEBUG if args.verbose else logging.INFO
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.signing_key_file:
            use_signing_key(args.signing_key_file)
        return int(args.func(args) or 0)
    except RephotoError as e:
        print(f"rephoto: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a bad --out or input path the command did not check itself
        print(f"rephoto: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rephoto: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
