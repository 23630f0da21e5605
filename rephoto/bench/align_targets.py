"""``rephoto bench align``'s targets: the issue's key-flow and speed targets per method, and issue 18's
for the shipped aligner against DIS on the real photos, judged from the benchmark's rows."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from rephoto.bench.align_methods import KADFP_METHODS, REFERENCE_METHODS
from rephoto.bench.lighting import LIGHTINGS

# Targets from the issue.
TARGET_KF_MEDIAN_PX = 0.5
TARGET_KF_COUNT = 200
TARGET_SECONDS = 0.5
DARK_RATIO = 0.8  # at dusk and night the shipped aligner must be this much better than DIS
GOOD_KF_PX = 1.0  # kf_good: key flows per pair within this of the ground truth


def check_targets(rows: Sequence[dict[str, Any]], sim_size: tuple[int, int]) -> list[dict[str, Any]]:
    """The issue's targets, per KADFP method (and, for reference, DIS and SIFT), from the rows.

    ``met`` is None for a target whose condition was not measured; no key flow at all is a miss.
    Beating DIS and SIFT: a lower key-flow median error than each, and at least as many key flows
    per pair within ``GOOD_KF_PX`` of the truth (``kf_good``); open when the absolute part is met but
    a baseline was not measured. ``sim_size`` (width, height) of the simulator pairs names what the
    seconds were timed on.
    """

    def get(suite: str, cond: str, method: str, key: str) -> float:
        for r in rows:
            if (r["suite"], r["condition"], r["method"], r["config"]) == (suite, cond, method, ""):
                return float(r[key])
        return math.nan

    def verdict(ok: bool, *inputs: float) -> bool | None:
        return None if any(math.isnan(x) for x in inputs) else bool(ok)

    out = []
    measured = {r["method"] for r in rows if r["suite"] == "sim" and not r["note"]}
    for m in sorted(measured - set(REFERENCE_METHODS)) + (["gt"] if "gt" in measured else []):
        for cond in ("dusk", "night"):
            med, n = get("sim", cond, m, "kf_median_px"), get("sim", cond, m, "kf_count")
            good = get("sim", cond, m, "kf_good")
            ok = med <= TARGET_KF_MEDIAN_PX and n >= TARGET_KF_COUNT
            inputs = [n]
            if m in KADFP_METHODS and ok:  # then a baseline that was not measured leaves it open
                base = [(get("sim", cond, b, "kf_median_px"), get("sim", cond, b, "kf_good")) for b in ("dis", "sift")]
                ok = all(med < b_med and good >= b_good for b_med, b_good in base)
                inputs += [v for pair in base for v in pair]
            what = {"gt": " (the key-flow rule's floor)"}.get(m, ", beating DIS and SIFT" if m in KADFP_METHODS else "")
            out.append({"target": f"sim {cond}: key-flow median <= {TARGET_KF_MEDIAN_PX} px and >= "
                        f"{TARGET_KF_COUNT} per pair" + what,
                        "method": m, "value": f"{med:.3g} px, {n:.0f} ({good:.0f} within {GOOD_KF_PX:g} px)",
                        "met": verdict(ok, *inputs)})
        if m == "gt":
            continue
        secs = [r["seconds"] for r in rows if (r["suite"], r["method"], r["config"]) == ("sim", m, "")]
        s = float(np.median(secs)) if secs else math.nan
        out.append({"target": f"<= {TARGET_SECONDS} s per {sim_size[0]}×{sim_size[1]} sim pair", "method": m,
                    "value": f"{s:.3g} s", "met": verdict(s <= TARGET_SECONDS, s)})
    if any(r["method"] == "kadfp" and r["suite"] in ("sim", "real_synth") and not r["note"] for r in rows):
        out += real_photo_targets(get)
    return out + warp_targets(rows, get)


def real_photo_targets(get: Callable[[str, str, str, str], float]) -> list[dict[str, Any]]:
    """Issue 18's targets for the shipped aligner against DIS on the real photos, per lighting: median
    dense error and key-flow error at most DIS's (at most ``DARK_RATIO`` of it at dusk and night), and
    at least as many key flows per pair."""
    out = []
    for cond in LIGHTINGS:
        ratio = DARK_RATIO if cond in ("dusk", "night") else 1.0
        for key, what in (("epe_median_px", "median dense error"), ("kf_median_px", "key-flow error")):
            k, d = get("real_synth", cond, "kadfp", key), get("real_synth", cond, "dis", key)
            out.append({"target": f"real photos, {cond}: {what} <= {ratio:g}× DIS's", "method": "kadfp",
                        "value": f"{k:.3g} vs {d:.3g} px ({k / d:.2f}×)" if d else f"{k:.3g} vs {d:.3g} px",
                        "met": verdict_le(k, ratio * d)})
        k, d = get("real_synth", cond, "kadfp", "kf_count"), get("real_synth", cond, "dis", "kf_count")
        out.append({"target": f"real photos, {cond}: key flows per pair >= DIS's", "method": "kadfp",
                    "value": f"{k:.0f} vs {d:.0f}", "met": verdict_le(d, k)})
        w = get("real_synth", cond, "kadfp", "worse_pairs")
        out.append({"target": f"real photos, {cond}: no pair worse than its best candidate (DIS, network)",
                    "method": "kadfp", "value": f"{w:.0f} worse", "met": verdict_le(w, 0.0)})
    return out


def warp_targets(rows: Sequence[dict[str, Any]], get: Callable[[str, str, str, str], float]) -> list[dict[str, Any]]:
    """Issue 27's targets on the ``real_warps`` suite, per warp class (``rotation/*``) and per lighting
    (``*/night``) measured: median dense error at most DIS's (``DARK_RATIO`` of it at dusk and night), and
    no pair worse than the better of the fusion's two candidates."""
    groups = [r["condition"] for r in rows if r["suite"] == "real_warps" and r["method"] == "kadfp"
              and "*" in r["condition"]]
    out = []
    for cond in dict.fromkeys(groups):
        ratio = DARK_RATIO if cond in ("*/dusk", "*/night") else 1.0
        k, d = get("real_warps", cond, "kadfp", "epe_median_px"), get("real_warps", cond, "dis", "epe_median_px")
        out.append({"target": f"real warps, {cond}: median dense error <= {ratio:g}× DIS's", "method": "kadfp",
                    "value": f"{k:.3g} vs {d:.3g} px ({k / d:.2f}×)" if d else f"{k:.3g} vs {d:.3g} px",
                    "met": verdict_le(k, ratio * d)})
        w = get("real_warps", cond, "kadfp", "worse_pairs")
        out.append({"target": f"real warps, {cond}: no pair worse than its best candidate (DIS, network)",
                    "method": "kadfp", "value": f"{w:.0f} worse", "met": verdict_le(w, 0.0)})
    return out


def verdict_le(a: float, b: float) -> bool | None:
    """a <= b, or None when either was not measured."""
    return None if math.isnan(a) or math.isnan(b) else bool(a <= b)


__all__ = ["DARK_RATIO", "GOOD_KF_PX", "TARGET_KF_COUNT", "TARGET_KF_MEDIAN_PX", "TARGET_SECONDS", "check_targets",
           "real_photo_targets", "verdict_le", "warp_targets"]
