"""``rephoto bench latency``: how well the loop finds the video's latency where frames carry no capture time.

Per site and conditions preset, a vehicle process flies (our vehicle or the firmware) and hovers at its
take-off spot; its first still is the target. Then ``probes`` times over the MJPEG stream: a heading probe
(``stage2.latency``, what capture on alignment runs when a stream sends no capture times) estimates the
latency from frames whose stamps it is not shown. Each probe is scored against the frames' true age in the
pipeline's clock (the vehicle time the client knows at arrival less the camera's stamp): the latency the
loop should take, beside the baselines: the receipt taken for the exposure, and the fixed prior. Writes
``latency.json`` and ``latency.md``.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rephoto.bench.common import git_commit, median, write_results

logger = logging.getLogger(__name__)

_UNFITTED_S = 2.0
COLUMNS = ("autopilot", "conditions", "site", "probes", "fitted", "median_abs_err_ms", "max_abs_err_ms",
           "median_true_ms", "prior_abs_err_ms", "err_vs_receipt", "err_vs_prior", "median_probe_s")


def _probe_once(drone: Any, watch: Any, shift: Callable[[np.ndarray], float | None], focal_px: float) -> dict[str, Any]:
    """One heading probe on frames whose stamps are hidden from it, scored by their true age."""
    from rephoto.finetune import vehicle_time
    from rephoto.stage2.latency import LatencyConfig, with_capture_times

    ages: list[float] = []
    cfg = LatencyConfig(prior_s=_UNFITTED_S)  # a fit is never ≥ 0.95·max_s: this prior marks a probe that failed
    with watch() as stamped:
        def hidden() -> tuple[np.ndarray, float]:
            rgb, t_cap = stamped()
            ages.append(vehicle_time(drone) - t_cap)
            return rgb, math.nan

        t0 = time.monotonic()
        _, found = with_capture_times(hidden, drone, shift, focal_px, cfg, lambda: vehicle_time(drone))
    found = math.nan if found == _UNFITTED_S else found
    true = float(np.median(ages))
    return {"estimated_s": found, "true_s": true, "err_ms": (found - true) * 1000.0, "frames": len(ages),
            "probe_wall_s": time.monotonic() - t0}


def bench_site(site: str, conditions: str, autopilot: str, probes: int) -> list[dict[str, Any]]:
    from rephoto.bench.rephoto_config import QUICK
    from rephoto.bench.rephoto_flight import airborne, live_video
    from rephoto.drone.camera import fetch_still
    from rephoto.rephotograph import RephotoConfig, make_aligner
    from rephoto.stage2.capture import fast_aligner
    from rephoto.stage2.latency import horizontal_shift

    cfg = replace(QUICK, video="mjpeg", autopilot=autopilot)
    with airborne(site, "noon", cfg, conditions) as (drone, _truth, info):
        time.sleep(2.0)
        target = fetch_still(drone.capture_still(timeout_s=30.0), timeout_s=30.0)
        shift = horizontal_shift(fast_aligner(make_aligner(RephotoConfig(method="dis")), target, 0.5), 8)
        focal = 0.5 * target.shape[1] / math.tan(math.radians(35.0))  # the sim camera's 70° field of view
        watch = live_video(drone, info, cfg)
        rows = []
        for k in range(probes):
            row = {"site": site, "conditions": conditions, "autopilot": autopilot, "probe": k,
                   **_probe_once(drone, watch, shift, focal)}
            logger.info("bench latency %s %s %d: %.3f s against %.3f s", site, conditions, k, row["estimated_s"],
                        row["true_s"])
            rows.append(row)
    return rows


def summarize(trials: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per autopilot, preset and site: the probes' median and largest error, beside the two baselines a
    stream without stamps leaves: the receipt taken for the exposure (an error of the whole true age) and the
    fixed prior (``LatencyConfig.prior_s``), as ratios."""
    from rephoto.stage2.latency import LatencyConfig

    out = []
    keys = sorted({(t["autopilot"], t["conditions"], t["site"]) for t in trials})
    for autopilot, conditions, site in keys:
        ts = [t for t in trials if (t["autopilot"], t["conditions"], t["site"]) == (autopilot, conditions, site)]
        errs = [abs(t["err_ms"]) for t in ts if math.isfinite(t["err_ms"])]
        err, true = median(errs), 1000.0 * median([t["true_s"] for t in ts])
        prior = median([abs(1000.0 * (LatencyConfig().prior_s - t["true_s"])) for t in ts])
        out.append({"autopilot": autopilot, "conditions": conditions, "site": site, "probes": len(ts),
                    "fitted": len(errs), "median_abs_err_ms": err, "max_abs_err_ms": max(errs) if errs else math.nan,
                    "median_true_ms": true, "prior_abs_err_ms": prior, "err_vs_receipt": err / true,
                    "err_vs_prior": err / prior, "median_probe_s": median([t["probe_wall_s"] for t in ts])})
    return out


def run(out_dir: Path, sites: list[str], presets: list[str], autopilot: str, probes: int,
        command: str) -> dict[str, Any]:
    commit = git_commit()
    trials: list[dict[str, Any]] = []
    for conditions in presets:
        for site in sites:
            trials += bench_site(site, conditions, autopilot, probes)
    rows = summarize(trials)
    write_results("latency", command, rows, out_dir, columns=COLUMNS, extra={"trials": trials}, commit=commit)
    return {"trials": trials, "table": rows}


def cmd_bench_latency(args: argparse.Namespace) -> int:
    from rephoto.sim.conditions import conditions

    for name in args.conditions:
        conditions(name, "--conditions")
    run(Path(args.out), args.sites, args.conditions, args.autopilot, args.probes,
        "rephoto " + " ".join(sys.argv[1:]))
    print((Path(args.out) / "latency.md").read_text())
    return 0


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("--sites", nargs="*", default=["indoor", "yard", "campus"])
    p.add_argument("--conditions", nargs="*", default=["paper", "windy"], help="presets (default: paper windy)")
    p.add_argument("--autopilot", default="rephoto", choices=("rephoto", "ardupilot"))
    p.add_argument("--probes", type=int, default=4, help="heading probes per site and preset")
    p.add_argument("--out", default="reports/bench/latency")
    return p


def add_parser(bench_subparsers: Any, add: Callable[..., Any]) -> Any:
    return add_arguments(add(bench_subparsers, "latency", cmd_bench_latency,
                             "the video's latency found by a heading probe where frames carry no capture time"))


__all__ = ["COLUMNS", "add_parser", "run", "summarize"]
