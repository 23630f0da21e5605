"""KADFP's cost per look against DIS's, as Stage 2 pays it (issue 27): ``align_images`` with the target's
features cached (the target is the same for a whole Stage 2) and the model loaded once.

Usage: python scripts/kadfp_per_look.py [--pairs N] [--rounds R] [--looks L] [--before] [--out FILE.json]

The pairs are ``rephoto bench batch``'s (640×480, held-out Strecha photos, or seeded synthetic ones
without ../shared). Methods are interleaved pair by pair, so they see the same machine load. ``--before``
adds KADFP as configured before issue 27 (torch, 4 GRU iterations, one thread) in the same run.
``--looks L`` aligns each target against L looks, as Stage 2 does: the current view shifted by 0..L-1 px.
KADFP then reuses the target's encodings after its first look; ``kadfp_nocache`` (added when L > 1)
encodes the target on every look, so the two rows give the cache's gain.
Prints one row per method: median seconds per look, its ratio to DIS, the median CPU seconds per look (every
thread of the process: on a machine whose cores are all busy through a look, the wall time follows this), its
ratio to DIS, and the median key flows.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rephoto.bench.batch import REAL_DIR, BatchBenchConfig, make_pairs
from rephoto.stage2.align import TargetFeatureCache, align_images
from rephoto.stage2.imageio import read_rgb
from rephoto.stage2.kadfp.runtime import EncodingCache
from rephoto.stage2.methods import KADFPInferenceConfig, make_method


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=12)
    ap.add_argument("--rounds", type=int, default=2, help="times each pair is aligned per method")
    ap.add_argument("--looks", type=int, default=1, help="looks per target (shifted current views)")
    ap.add_argument("--before", action="store_true", help="also KADFP as configured before issue 27")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    methods = {"dis": make_method("dis"), "kadfp": make_method("kadfp")}
    if args.looks > 1:
        methods["kadfp_nocache"] = make_method("kadfp")
        methods["kadfp_nocache"].net.encodings = EncodingCache(0)
    if args.before:
        methods["kadfp_before"] = make_method("kadfp", kadfp=KADFPInferenceConfig(iters=4, runtime="torch", threads=1))
    with tempfile.TemporaryDirectory() as tmp:
        _, source = make_pairs(Path(tmp), BatchBenchConfig(pairs=args.pairs), REAL_DIR if REAL_DIR.is_dir() else None)
        pairs = [(read_rgb(Path(tmp) / f"pair_{i:02d}_target.png"), read_rgb(Path(tmp) / f"pair_{i:02d}_current.png"))
                 for i in range(args.pairs)]
    caches = {n: TargetFeatureCache(m.keyflow) for n, m in methods.items()}
    for n, m in methods.items():  # warm-up: exports, sessions, first-call costs
        align_images(*pairs[0], m, target_features=caches[n](pairs[0][0]))
    secs: dict[str, list[float]] = {n: [] for n in methods}
    cpu: dict[str, list[float]] = {n: [] for n in methods}
    kfs: dict[str, list[int]] = {n: [] for n in methods}
    for _ in range(args.rounds):
        for target, current in pairs:
            for look in _looks(current, args.looks):
                for n, m in methods.items():
                    ft = caches[n](target)  # cached, as in Stage 2: computed once per target
                    t0, c0 = time.perf_counter(), time.process_time()
                    res = align_images(target, look, m, target_features=ft)
                    secs[n].append(time.perf_counter() - t0)
                    cpu[n].append(time.process_time() - c0)
                    kfs[n].append(res.n_keyflow)
    dis, dis_cpu = statistics.median(secs["dis"]), statistics.median(cpu["dis"])
    rows = [{"method": n, "looks": len(s), "median_look_s": round(statistics.median(s), 4),
             "ratio_to_dis": round(statistics.median(s) / dis, 2),
             "median_cpu_s": round(statistics.median(cpu[n]), 4),
             "cpu_ratio_to_dis": round(statistics.median(cpu[n]) / dis_cpu, 2),
             "median_keyflow": statistics.median(kfs[n])}
            for n, s in secs.items()]
    print(f"{args.pairs} pairs × {args.rounds} rounds × {args.looks} looks, 640×480 ({source})")
    print("| " + " | ".join(rows[0]) + " |\n" + "|---" * len(rows[0]) + "|")
    for r in rows:
        print("| " + " | ".join(str(v) for v in r.values()) + " |")
    if args.out:
        Path(args.out).write_text(json.dumps({"source": source, "looks": args.looks, "rows": rows}, indent=1) + "\n")
    return 0


def _looks(current: np.ndarray, n: int) -> list[np.ndarray]:
    """``n`` looks at one target: the current view shifted right by 0..n-1 px (edge column repeated)."""
    return [np.concatenate([current[:, :1].repeat(k, axis=1), current[:, : current.shape[1] - k]], axis=1)
            for k in range(n)]


if __name__ == "__main__":
    sys.exit(main())
