"""``rephoto bench``: the benchmarks (JSON + markdown).

The benchmarks of ``LAZY_BENCHES`` define their own options (``add_parser(bench, add)`` in their
module); their parsers are ``BenchParser``s that import the module only when that benchmark's
arguments are parsed or its help is shown, so that building the CLI's parser imports no benchmark."""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rephoto.cli._common import add, parse_floats, quiet_colmap
from rephoto.errors import ConfigError

# name: (the module whose ``add_parser(bench, add)`` registers it, the help it gives there); a test checks
# that the help here is the module's
LAZY_BENCHES = {
    "compare": ("rephoto.bench.compare",
                "two bench rephoto or basin runs paired trial by trial: true E_kpa, success, cm, compute, as ratios"),
    "basin": ("rephoto.bench.basin",
              "Stage 2 alone from starts at a true E_kpa of 10-200 px: success, true E_kpa, steps"),
    "faults": ("rephoto.bench.faults", "inject faults on loopback into real patrols; prove 0 archived data lost"),
    "fleet": ("rephoto.bench.fleet",
              "short patrols over 1-3 docks at once on the PostgreSQL fleet: throughput, queue wait, recovery"),
    "latency": ("rephoto.bench.latency",
                "the video's latency found by a heading probe where frames carry no capture time"),
    "night": ("rephoto.bench.night",
              "DIS's key-flow survival at dusk and night: the simulator's camera against real photos"),
    "fuzz": ("rephoto.bench.fuzz", "fuzzed missions, MAVLink and HTTP input: refused cleanly, never a crash"),
    "soak": ("rephoto.bench.soak", "patrols in a row in one process: leaked threads, fds, children, ports; archive"),
    "video": ("rephoto.bench.video", "video frame times over H.264 RTP/UDP vs the truth, per conditions preset"),
}


class BenchParser(argparse.ArgumentParser):
    """The parser of one bench sub-command. Given ``module``, that module's ``add_parser(bench, add)``
    adds its options and command here the first time the parser parses, or formats its help or usage."""

    def __init__(self, *args: Any, module: str | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.module = module

    def load(self) -> BenchParser:
        if self.module is not None:
            from rephoto.bench.common import git_commit

            git_commit()  # the code this run imported, whatever is committed while it runs
            module, self.module = importlib.import_module(self.module), None

            def add_here(_parent: Any, _name: str, fn: Any, help: str) -> BenchParser:
                self.set_defaults(func=fn)
                self.description = help
                return self

            module.add_parser(None, add_here)
        return self

    def parse_known_args(self, args: Sequence[str] | None = None,
                         namespace: argparse.Namespace | None = None) -> tuple[argparse.Namespace, list[str]]:
        self.load()
        return super().parse_known_args(args, namespace)

    def format_usage(self) -> str:
        self.load()
        return super().format_usage()

    def format_help(self) -> str:
        self.load()
        return super().format_help()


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
    suites = tuple(s for s in (args.suites or "").split(",") if s) or preset.suites
    config = replace(preset, keyflow_radius=args.keyflow_radius, suites=suites,
                     skip_sites=tuple(s for s in (args.skip_sites or "").split(",") if s),
                     warp_photos=preset.warp_photos if args.warp_photos is None else args.warp_photos)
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
                     "conditions": args.conditions, "calibration_conditions": args.calibration_conditions,
                     "autopilot": args.autopilot, "video": args.video, "start": args.start}
    if args.autopilot == "ardupilot":
        from rephoto.sim.firmware import check_binary

        check_binary(args.sitl)  # a missing or wrong binary: one line, before any map is built
        if args.sitl:
            os.environ["REPHOTO_ARDUPILOT_SITL"] = args.sitl  # the vehicle processes inherit it
    if args.modes:
        changes["modes"] = tuple(m.strip() for m in args.modes.split(",") if m.strip())
    if args.lightings:
        lightings = tuple(n.strip() for n in args.lightings.split(",") if n.strip())
        changes["current_lightings"] = dict.fromkeys(bench_rephoto.SITES, lightings)
        changes["target_lightings"] = ("noon",)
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


def cmd_bench_change(args: argparse.Namespace) -> int:
    from rephoto.bench import change

    change.run(Path(args.out), quick=args.quick)
    print((Path(args.out) / "change.md").read_text())
    return 0


def cmd_bench_realsite(args: argparse.Namespace) -> int:
    import dataclasses

    from rephoto.bench import realsite

    base = realsite.USER if args.capture == "targets" else realsite.RealSiteConfig()
    config = dataclasses.replace(base, baseline=args.baseline)
    if args.quick:
        config = dataclasses.replace(config, targets=realsite.QUICK.targets)
    lightings = tuple(args.lightings.split(",")) if args.lightings else None
    res = realsite.main(config, Path(args.out), lightings, args.runs)
    print((Path(args.out) / "realsite.md").read_text())
    if "ratio_real_to_sim" in res:
        print(f"mean final E_kpa: real site {res['mean_final_real']:.2f} px, simulator site "
              f"{res['mean_final_sim']:.2f} px (ratio {res['ratio_real_to_sim']:.2f})")
    return 0


def cmd_bench_localize(args: argparse.Namespace) -> int:
    quiet_colmap(args)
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


def _render_arguments(p: argparse.ArgumentParser) -> None:
    """``rephoto bench render``'s options."""
    p.add_argument("--out", default="reports/bench")
    p.add_argument("--sites", nargs="*", default=None)
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)


def _localize_arguments(p: argparse.ArgumentParser) -> None:
    """``rephoto bench localize``'s options."""
    p.add_argument("--real", action="store_true", help="the Strecha scenes in ../shared/data/real")
    p.add_argument("--sim", action="store_true", help="the simulator sites: map under one lighting, queries under all")
    p.add_argument("--quick", action="store_true",
                   help="--sim on one site with a small map (≤ 10 min); --real: Herz-Jesus-P8 at half scale, "
                        "no baselines")
    p.add_argument("--no-baseline", action="store_true", help="--real without the COLMAP-defaults maps")
    p.add_argument("--no-selfcal", action="store_true", help="--real without the self-calibrated map")
    p.add_argument("--sites", nargs="*", default=None)
    p.add_argument("--scenes", nargs="*", default=None)
    p.add_argument("--scale", type=float, default=1.0, help="image scale for the real scenes")
    p.add_argument("--work", default=None,
                   help="--sim work folder, kept: a rerun reuses the site maps built there")
    p.add_argument("--queries", type=int, default=None, help="--sim queries per lighting")
    p.add_argument("--survey", default=None,
                   help="--sim map survey plan (dense: ~1.5× the images of default)")
    p.add_argument("--flight-speedup", type=float, default=None, help="--sim flights' simulator speedup")
    p.add_argument("--out", default="reports/bench")


def _align_arguments(p: argparse.ArgumentParser) -> None:
    """``rephoto bench align``'s options."""
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default="reports/bench")
    p.add_argument("--methods", default=None, help="comma-separated, e.g. dis,sift,kadfp")
    p.add_argument("--checkpoint", action="append", help="NAME=PATH for kadfp, kadfp_cnn, kadfp_nokp")
    p.add_argument("--real-dir", default=None, help="folder of real photos (default ../shared/data/real)")
    p.add_argument("--suites", default=None,
                   help="comma-separated, from sim,real_synth,real_warps,strecha,curve (default: all)")
    p.add_argument("--warp-photos", type=int, default=None,
                   help="real photos in the real_warps suite (default 8; --quick 2)")
    p.add_argument("--skip-sites", default=None,
                   help="comma-separated Strecha sites not to score (e.g. Herz-Jesus), beside those trained on")
    p.add_argument("--keyflow-radius", type=float, default=None,
                   help="score every method with this key-flow radius r (px) instead of its own (2)")


def _cameras_arguments(p: argparse.ArgumentParser) -> None:
    """``rephoto bench cameras``'s options."""
    p.add_argument("--quick", action="store_true", help="one Strecha pair at 480 px (< 1 min)")
    p.add_argument("--out", default="reports/bench")
    p.add_argument("--methods", default=None, help="comma-separated (default kadfp,dis)")
    p.add_argument("--real-dir", default=None, help="folder of real photos (default ../shared/data/real)")


def _batch_arguments(p: argparse.ArgumentParser) -> None:
    """``rephoto bench batch``'s options."""
    p.add_argument("--pairs", type=int, default=None, help="pairs (default 24; --quick 6)")
    p.add_argument("--quick", action="store_true", help="6 pairs")
    p.add_argument("--methods", default=None, help="comma-separated (default kadfp,dis,sift)")
    p.add_argument("--checkpoint", default=None, help="KADFP weights (default: the shipped checkpoint)")
    p.add_argument("--out", default="reports/bench")
    p.add_argument("--work", default=None, help="keep the pairs and each method's output here")
    p.add_argument("--real-dir", default=None, help="folder of real photos (default ../shared/data/real)")


def _change_arguments(p: argparse.ArgumentParser) -> None:
    """``rephoto bench change``'s options."""
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default="reports/bench")


def _realsite_arguments(p: argparse.ArgumentParser) -> None:
    """``rephoto bench realsite``'s options."""
    p.add_argument("--quick", action="store_true", help="two targets")
    p.add_argument("--baseline", action="store_true", help="also patrol the same targets as a kind: sim mission")
    p.add_argument("--capture", default="site", choices=["site", "targets"],
                   help="map photos: site (the survey planner's and the take-off area) or targets (only around "
                        "the targets, as a user photographs; take-off from a dock away from them)")
    p.add_argument("--lightings", default=None, help="comma-separated patrol lightings (default dusk)")
    p.add_argument("--runs", type=int, default=1, help="patrols per lighting on the same map and calibration")
    p.add_argument("--out", default="reports/bench/realsite")


def _rephoto_arguments(p: argparse.ArgumentParser) -> None:
    """``rephoto bench rephoto``'s options."""
    p.add_argument("--quick", action="store_true", help="stage1 and full, 3 trials per site (≤ 10 min)")
    p.add_argument("--json", default=None, help="also write {trials, tables} here")
    p.add_argument("--out", default="reports/bench/rephoto")
    p.add_argument("--sites", nargs="*", default=None)
    p.add_argument("--modes", default=None, help="comma-separated, of stage1,full,cnn_encoder,no_kp_loss,"
                   "no_interleave,6dof,capture")
    p.add_argument("--trials", default=None, help="trials per site: N, or N,N,N for indoor,yard,campus "
                   "(default 12,7,5; quick 3)")
    p.add_argument("--method", default="dis", choices=("dis", "sift", "kadfp"), help="flow method without KADFP")
    p.add_argument("--lightings", default=None,
                   help="comma-separated patrol lightings, the same at every site, against target photos at noon "
                        "(default: the preset's, e.g. night indoors and dusk outdoors with --quick)")
    p.add_argument("--conditions", default="calm",
                   help="flight conditions preset of the vehicle: calm | gnss | windy | paper (default calm)")
    p.add_argument("--calibration-conditions", default=None,
                   help="fly the drone-frame calibration under this preset instead (e.g. calm, for windy)")
    p.add_argument("--checkpoint", action="append", help="kadfp=PATH (full), kadfp_cnn=PATH, kadfp_nokp=PATH")
    p.add_argument("--work", default=None, help="keep maps here and reuse them (default: a temporary folder)")
    p.add_argument("--video", default="mjpeg", choices=("mjpeg", "rtp", "unstamped"),
                   help="the live video capture on alignment watches: MJPEG over HTTP (each part stamped), H.264 "
                        "over RTP/UDP, or MJPEG without capture times (the loop estimates the latency)")
    p.add_argument("--start", default="transit", choices=("transit", "near"),
                   help="where trials start: where the drone's own estimate puts the viewpoint, as a patrol's "
                   "transit arrives (default), or 0.3-0.7 m and ±8° from it (the tables before issue 24)")
    p.add_argument("--autopilot", default="rephoto", choices=("rephoto", "ardupilot"),
                   help="who flies: our vehicle emulation, or the real flight firmware (ArduCopter SITL)")
    p.add_argument("--sitl", default=None, metavar="PATH", help="the SITL binary (default $REPHOTO_ARDUPILOT_SITL, "
                   "else ../shared/tools/ardupilot/arducopter)")


def register(sub: Any) -> None:
    """``bench render|localize|align|cameras|batch|change|realsite|rephoto`` and the ``LAZY_BENCHES``."""
    bench = sub.add_parser("bench", help="benchmarks (JSON + markdown)").add_subparsers(
        dest="bench_command", required=True, parser_class=BenchParser
    )
    p = add(bench, "render", cmd_bench_render, "renderer milliseconds per frame, per site")
    _render_arguments(p)
    p = add(bench, "localize", cmd_bench_localize, "localization accuracy against ground truth")
    _localize_arguments(p)
    p = add(bench, "align", cmd_bench_align, "dense flow and key flow against ground truth (sim + real photos)")
    _align_arguments(p)
    p = add(bench, "cameras", cmd_bench_cameras,
            "align real pairs whose current photo comes from another camera (size, zoom, crop, EXIF rotation)")
    _cameras_arguments(p)
    p = add(bench, "batch", cmd_bench_batch,
            "seconds per 640×480 pair of `rephoto align --pairs`: KADFP against DIS and SIFT in the same run")
    _batch_arguments(p)
    p = add(bench, "change", cmd_bench_change, "change detection against ground-truth masks, vs plain differencing")
    _change_arguments(p)
    p = add(bench, "realsite", cmd_bench_realsite,
            "a kind: real patrol end to end against a separate vehicle process (capture, map without intrinsics)")
    _realsite_arguments(p)
    p = add(bench, "rephoto", cmd_bench_rephoto, "closed-loop rephotography in the simulator: Tables I and II")
    _rephoto_arguments(p)

    for name, (module, help) in LAZY_BENCHES.items():  # each defines its own options, loaded on use
        bench.add_parser(name, help=help, description=help, module=module)
