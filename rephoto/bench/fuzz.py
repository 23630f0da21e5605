"""``rephoto bench fuzz``: fuzzed missions through ``rephoto mission validate``, and malformed MAVLink
and HTTP bursts against an in-process simulated vehicle and camera.

Missions come from our own seeded mutator (``fuzz_mission``, a ``random.Random``; the tests drive the
same mutator with hypothesis). Each case's validity is known by construction and cross-checked with
jsonschema (``fuzz_mission.oracle``). Writes fuzz.json + fuzz.md: per mutation kind, the cases, the
share refused correctly (exit 2, ``file:line``, the field, no traceback) or accepted correctly, and
every failure.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import random
import tempfile
import time
import traceback
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# what `add_parser` needs stays light (cli.py builds its parser on every call); the fuzzers load on use


@dataclass(frozen=True, kw_only=True)
class FuzzConfig:
    """How much ``bench fuzz`` throws: mutated missions, and the MAVLink and HTTP bursts."""

    missions: int = 1000
    seed: int = 0
    inputs: bool = True  # also the MAVLink and HTTP bursts
    rounds: int = 3  # bursts of each MAVLink/HTTP kind

    def __post_init__(self) -> None:
        from rephoto.errors import check_fields

        check_fields(self, {"missions": self.missions >= 0, "rounds": self.rounds >= 0})


def _validate(path: Path) -> tuple[int, str, str]:
    from rephoto import cli

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            status = cli.main(["mission", "validate", str(path)])
        except BaseException:  # a crash is what we count
            err.write(traceback.format_exc())
            status = -1
    return status, out.getvalue(), err.getvalue()


def fuzz_missions(config: FuzzConfig, work: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    from rephoto.bench import fuzz_mission as fm

    rnd = random.Random(config.seed)
    names = sorted(fm.bases())
    total: Counter[str] = Counter()
    good: Counter[str] = Counter()
    failures = []
    for i in range(config.missions):
        kind = fm.KINDS[i % len(fm.KINDS)]
        case = fm.mutate(rnd.choice(names), kind, rnd)
        path = work / f"case{i}.yaml"
        path.write_bytes(case.data)
        problems = fm.check(case, str(path), *_validate(path))
        if (o := fm.oracle(case)) is not None:
            problems.append(f"oracle: {o}")
        total[kind] += 1
        good[kind] += not problems
        if problems:
            failures.append({"case": i, "kind": kind, "base": case.base, "problems": problems[:3]})
    rows = [{"kind": k, "expect": "valid" if k in fm.VALID_KINDS else "refused", "cases": total[k],
             "correct_pct": 100.0 * good[k] / total[k]} for k in fm.KINDS if total[k]]
    return rows, failures


def fuzz_vehicle(config: FuzzConfig) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    from rephoto.bench import fuzz_inputs as fi
    from rephoto.drone import link
    from rephoto.sim.autopilot import Autopilot, AutopilotConfig, SimClock, running
    from rephoto.sim.vehicle import Fence, Vehicle, VehicleConfig

    server = link.UdpServerLink("udpin:127.0.0.1:0")
    vehicle = Vehicle(VehicleConfig(), fence=Fence((-10.0, -10.0, -6.0), (10.0, 10.0, 0.0)), seed=1)
    rows: dict[str, dict[str, Any]] = {}
    failures = []
    with running(Autopilot(vehicle, server, SimClock(4.0, False), None, AutopilotConfig())):
        u = link.parse_udp_url(server.url)
        addr = (u.host, u.port)
        for r in range(config.rounds):
            for kind, grams in fi.mavlink_bursts(random.Random(config.seed * 1000 + r)):
                fi.send_burst(addr, grams)
                ok = fi.vehicle_answers(addr)
                row = rows.setdefault(kind, {"target": "vehicle", "kind": kind, "bursts": 0, "datagrams": 0,
                                             "answered_pct": 0.0})
                row["bursts"] += 1
                row["datagrams"] += len(grams)
                row["answered_pct"] += 100.0 * ok
                if not ok:
                    failures.append({"target": "vehicle", "kind": kind, "round": r})
    for row in rows.values():
        row["answered_pct"] /= row["bursts"]
    return list(rows.values()), failures


def fuzz_camera(config: FuzzConfig) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    import numpy as np

    from rephoto.bench import fuzz_inputs as fi
    from rephoto.sim.camera_service import CameraConfig, CameraService

    cfg = CameraConfig(site="synthetic", lighting="none", ev100=15.0, width=96, height=72, fps=20.0, seed=1)
    render = lambda pose, K, i: np.full((72, 96, 3), i % 250, np.uint8)  # noqa: E731
    rows: dict[str, dict[str, Any]] = {}
    failures = []
    with CameraService(cfg, lambda: None, render_fn=render) as svc:
        port = int(svc.url.rsplit(":", 1)[1])
        for r in range(config.rounds):
            bursts = list(fi.http_bursts(random.Random(config.seed * 1000 + r))) + [("slowloris", [])]
            for kind, requests in bursts:
                if kind == "slowloris":
                    with fi.slowloris(cfg.host, port, n=30), fi.stalled_streams(cfg.host, port, n=5):
                        t0 = time.monotonic()
                        ok = fi.camera_serves(svc.url, timeout_s=3.0) and time.monotonic() - t0 < 1.0
                else:
                    answers = [fi.send_raw(cfg.host, port, q) for q in requests]
                    ok = all(a.startswith(b"HTTP/1.") for q, a in zip(requests, answers, strict=True) if q.strip())
                    ok = fi.camera_serves(svc.url) and ok
                row = rows.setdefault(kind, {"target": "camera", "kind": kind, "bursts": 0, "datagrams": 0,
                                             "answered_pct": 0.0})
                row["bursts"] += 1
                row["datagrams"] += len(requests) or 35
                row["answered_pct"] += 100.0 * ok
                if not ok:
                    failures.append({"target": "camera", "kind": kind, "round": r})
    for row in rows.values():
        row["answered_pct"] /= row["bursts"]
    return list(rows.values()), failures


def main(config: FuzzConfig, out_dir: Path) -> Path:
    """Run the fuzzing; write ``out_dir``/fuzz.json and fuzz.md; return the JSON path."""
    from rephoto.bench.common import markdown_table, write_results

    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="rephoto-fuzz-") as work:
        rows, failures = fuzz_missions(config, Path(work))
    mission_s = time.monotonic() - t0
    input_rows: list[dict[str, Any]] = []
    if config.inputs:
        for fn in (fuzz_vehicle, fuzz_camera):
            r, f = fn(config)
            input_rows += r
            failures += f
    n = sum(r["cases"] for r in rows)
    invalid = [r for r in rows if r["expect"] == "refused"]
    valid = [r for r in rows if r["expect"] == "valid"]
    summary = {
        "missions": n,
        "refused_correctly_pct": _weighted(invalid),
        "valid_accepted_pct": _weighted(valid),
        "missions_per_s": n / mission_s if mission_s else 0.0,
        "failures": failures,
        "inputs": input_rows,
        "config": config.__dict__,
    }
    command = f"rephoto bench fuzz --missions {config.missions} --seed {config.seed}"
    json_path, md_path = write_results("fuzz", command, rows, out_dir, extra=summary)
    md = md_path.read_text() + (
        f"\n{n} missions: {summary['refused_correctly_pct']:.1f} % of invalid ones refused correctly, "
        f"{summary['valid_accepted_pct']:.1f} % of valid ones accepted ({summary['missions_per_s']:.0f}/s).\n"
    )
    if input_rows:
        md += "\n#### MAVLink and HTTP bursts\n\n" + markdown_table(input_rows)
    md += "\n#### Failures\n\n" + ("".join(f"- {f}\n" for f in failures[:50]) or "none\n")
    md_path.write_text(md)
    return json_path


def _weighted(rows: list[dict[str, Any]]) -> float:
    n = sum(r["cases"] for r in rows)
    return sum(r["correct_pct"] * r["cases"] for r in rows) / n if n else float("nan")


def add_parser(bench_subparsers: Any, add: Any) -> argparse.ArgumentParser:
    """``rephoto bench fuzz``; ``add(parent, name, fn, help)`` is cli.py's helper."""
    p = add(bench_subparsers, "fuzz", cmd, "fuzzed missions, MAVLink and HTTP input: refused cleanly, never a crash")
    _arguments(p)
    return p


def _arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--missions", type=int, default=1000, help="fuzzed missions (default 1000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-inputs", action="store_true", help="missions only: no MAVLink/HTTP bursts")
    p.add_argument("--rounds", type=int, default=3, help="bursts of each MAVLink/HTTP kind")
    p.add_argument("--out", default="reports/bench/fuzz")


def cmd(args: argparse.Namespace) -> int:
    config = FuzzConfig(missions=args.missions, seed=args.seed, inputs=not args.no_inputs, rounds=args.rounds)
    path = main(config, Path(args.out))
    print(path.with_suffix(".md").read_text())
    return 1 if fuzz_failures(path) else 0


def fuzz_failures(json_path: Path) -> int:
    import json

    return len(json.loads(json_path.read_text())["failures"])
