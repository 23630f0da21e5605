"""``rephoto bench compare``: two runs of ``bench rephoto`` (or ``bench basin``) paired trial by trial.

Each run is the JSON its ``--json`` wrote. A trial's seed (``trial_seed``) draws its noise and its start
from the site, lighting, preset, trial, viewpoint and mode, so two runs that differ only in the method or
the autopilot fly the same trials under the same seeds. Trials are paired by seed and mode. Per mode and
group (``--by site|lighting|level``) and over all, each run gets its mean and median true E_kpa, its
success by the truth, its median cm, degrees, time to capture and compute per look, and the candidate gets
its ratios to the baseline: of the means, the median of the paired per-trial ratios, and of the compute.
Writes ``compare.json`` and ``compare.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from rephoto.bench.common import median, write_results
from rephoto.errors import ConfigError

GROUPS = {"site": "site", "lighting": "lighting_current", "level": "level_px"}  # --by -> trial field
# what each run reports per group: (column suffix, trial field, scale); the median unless noted
MEASURES = (("median_e_kpa_true", "e_kpa_true", 1.0), ("median_cm", "pos_err_m", 100.0),
            ("median_deg", "rot_err_deg", 1.0), ("median_to_capture_s", "time_to_capture_s", 1.0),
            ("compute_s_per_look", "compute_s_per_iter", 1.0))


def load_trials(path: str | Path) -> list[dict[str, Any]]:
    """The flown trials of a bench JSON (``{"trials": [...]}``) that carry a seed (a ``stage1`` row read at the
    handover of a ``capture`` flight has none of its own); ConfigError naming the file when none does."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"bench compare: cannot read {path}: {type(e).__name__}") from None
    trials = data.get("trials") if isinstance(data, dict) else None
    seeded = [t for t in trials if isinstance(t, dict) and "trial_seed" in t] if isinstance(trials, list) else []
    if not seeded:
        raise ConfigError(f"bench compare: {path} holds no trials with seeds (write it with bench rephoto --json)")
    return [t for t in seeded if not t.get("skipped")]


def labels(base: Sequence[dict[str, Any]], cand: Sequence[dict[str, Any]]) -> tuple[str, str]:
    """Names for the two runs: the first of method, autopilot, conditions, video and commit that tells them
    apart (``baseline`` / ``candidate`` when none does)."""
    for key in ("method", "autopilot", "conditions", "video", "commit"):
        a, b = {str(t.get(key)) for t in base}, {str(t.get(key)) for t in cand}
        if len(a) == 1 and len(b) == 1 and a != b:
            return a.pop(), b.pop()
    return "baseline", "candidate"


def pair(base: Sequence[dict[str, Any]], cand: Sequence[dict[str, Any]]) -> list[tuple[dict, dict]]:
    """The trials of both runs with the same seed and mode, in the baseline's order."""
    by_key = {(t["trial_seed"], t["mode"]): t for t in cand}
    return [(t, by_key[(t["trial_seed"], t["mode"])]) for t in base if (t["trial_seed"], t["mode"]) in by_key]


def _success(t: dict[str, Any]) -> bool:
    return bool(t.get("success_true", t.get("success")))  # bench rephoto's by the truth; bench basin's is


def _value(t: dict[str, Any], field: str, scale: float) -> float:
    if field == "time_to_capture_s" and t.get(field) is None:
        field = "time_s"  # bench basin's
    v = t.get(field)
    return scale * float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


def _ratio(a: float, b: float) -> float:
    return b / a if a > 0 and math.isfinite(a) and math.isfinite(b) else math.nan


def row(pairs: Sequence[tuple[dict, dict]], names: tuple[str, str], **key: Any) -> dict[str, Any]:
    """One table row over ``pairs`` (baseline, candidate)."""
    out: dict[str, Any] = {**key, "pairs": len(pairs)}
    for i, name in enumerate(names):
        ts = [p[i] for p in pairs]
        e = [_value(t, "e_kpa_true", 1.0) for t in ts]
        finite = [v for v in e if math.isfinite(v)]
        out[f"{name}_mean_e_kpa_true"] = sum(finite) / len(finite) if finite else math.nan
        out[f"{name}_success"] = f"{sum(map(_success, ts))} / {len(ts)}"
        for suffix, field, scale in MEASURES:
            out[f"{name}_{suffix}"] = median([_value(t, field, scale) for t in ts])
    a, b = names
    out["mean_ratio"] = _ratio(out[f"{a}_mean_e_kpa_true"], out[f"{b}_mean_e_kpa_true"])
    out["paired_median_ratio"] = median([_ratio(_value(p, "e_kpa_true", 1.0), _value(q, "e_kpa_true", 1.0))
                                         for p, q in pairs])
    out["compute_ratio"] = _ratio(out[f"{a}_compute_s_per_look"], out[f"{b}_compute_s_per_look"])
    return out


def compare(base: Sequence[dict[str, Any]], cand: Sequence[dict[str, Any]], by: str = "site") -> list[dict[str, Any]]:
    """Rows per mode and ``by`` group, then per mode over all groups; ConfigError when no trial pairs."""
    return compare_pairs(pair(base, cand), labels(base, cand), by)


def compare_pairs(pairs: Sequence[tuple[dict, dict]], names: tuple[str, str], by: str = "site") -> list[dict[str, Any]]:
    """``compare`` on trials already paired (``pair``)."""
    if by not in GROUPS:
        raise ConfigError(f"bench compare: --by must be one of {', '.join(GROUPS)}, got {by!r}")
    field = GROUPS[by]
    if not pairs:
        raise ConfigError("bench compare: the two runs share no trial (same seed and mode): fly them with the same "
                          "sites, lightings, preset, trials and seed")
    rows = []
    for mode in dict.fromkeys(p[0]["mode"] for p in pairs):
        ps = [p for p in pairs if p[0]["mode"] == mode]
        groups = list(dict.fromkeys(p[0].get(field) for p in ps))
        rows += [row([p for p in ps if p[0].get(field) == g], names, mode=mode, **{by: g}) for g in groups]
        if len(groups) > 1:
            rows.append(row(ps, names, mode=mode, **{by: "all"}))
    return rows


def columns(names: tuple[str, str], by: str) -> list[str]:
    per_run = ["mean_e_kpa_true", *(m[0] for m in MEASURES[:1]), "success", *(m[0] for m in MEASURES[1:])]
    return ["mode", by, "pairs", *(f"{n}_{c}" for c in per_run for n in names), "mean_ratio", "paired_median_ratio",
            "compute_ratio"]


def cmd_bench_compare(args: argparse.Namespace) -> int:
    base, cand = load_trials(args.baseline), load_trials(args.candidate)
    pairs, names = pair(base, cand), labels(base, cand)
    rows = compare_pairs(pairs, names, args.by)
    unpaired = len(base) + len(cand) - 2 * len(pairs)
    write_results("compare", "rephoto " + " ".join(sys.argv[1:]), rows, Path(args.out), columns=columns(names, args.by),
                  extra={"baseline": str(args.baseline), "candidate": str(args.candidate), "names": list(names),
                         "unpaired_trials": unpaired})
    md = Path(args.out) / "compare.md"
    md.write_text(md.read_text() + f"\nRatios are {names[1]} / {names[0]}, true E_kpa; {unpaired} trials unpaired.\n")
    print(md.read_text())
    return 0


def add_parser(bench_subparsers: Any, add: Callable[..., Any]) -> Any:
    p = add(bench_subparsers, "compare", cmd_bench_compare,
            "two bench rephoto or basin runs paired trial by trial: true E_kpa, success, cm, compute, as ratios")
    p.add_argument("baseline", help="the baseline run's JSON (bench rephoto --json)")
    p.add_argument("candidate", help="the candidate run's JSON")
    p.add_argument("--by", default="site", choices=tuple(GROUPS), help="one row per site (default), lighting or level")
    p.add_argument("--out", default="reports/bench/compare")
    return p


__all__ = ["GROUPS", "add_parser", "compare", "compare_pairs", "labels", "load_trials", "pair"]
