"""``rephoto bench rephoto``'s scoring and tables: the true E_kpa of a photo from ground truth, the
reference method's reading of it, and Tables I and II over the trials."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from rephoto.bench.common import mean, median
from rephoto.bench.rephoto_setup import Target
from rephoto.errors import RephotoError
from rephoto.geometry import Intrinsics, Pose

TABLE_COLUMNS = ("autopilot", "conditions", "site", "mode", "trials", "mean_e_kpa_true", "median_e_kpa_true",
                 "success_true_pct", "mean_e_kpa", "median_e_kpa", "mean_e_kpa_ref", "success_pct", "median_pos_cm",
                 "median_rot_deg", "median_iterations", "median_frames", "median_to_capture_s", "median_flight_s",
                 "compute_s_per_iter", "method", "controller", "note")
LIGHTING_COLUMNS = ("lighting", *(c for c in TABLE_COLUMNS if c != "site"))  # the lightings table


def reference_e_kpa(align: Any, target_rgb: np.ndarray, final_rgb: np.ndarray | None) -> float:
    """The final photo's E_kpa by the reference method; NaN without a photo or key flow."""
    if final_rgb is None:
        return math.nan
    try:
        res = align(target_rgb, final_rgb)
    except RephotoError:
        return math.nan
    return float(res.e_kpa) if len(res.keyflow) else math.nan


class TrueScore:
    """The true E_kpa (``groundtruth.keypoint_alignment_error``) of photos against one site's targets: their
    SIFT keypoints (the detector the key flow uses), the true poses, the site's geometry. The loop's own
    reading plays no part in it."""

    def __init__(self, site: Any) -> None:
        from rephoto.sim.lighting import get_lighting
        from rephoto.sim.render import Renderer

        self._renderer = Renderer(site, get_lighting("noon"))  # depth only: the lighting does not matter
        self._keypoints: dict[int, np.ndarray] = {}

    def __call__(self, target: Target, K_target: Intrinsics, pose: Pose, K: Intrinsics) -> float:
        from rephoto.sim.groundtruth import keypoint_alignment_error
        from rephoto.stage2.keypoints import detect_keypoints

        if target.trial not in self._keypoints:
            self._keypoints[target.trial] = detect_keypoints(target.rgb)
        e, _n = keypoint_alignment_error(self._renderer, target.true_pose, K_target, pose, K,
                                         self._keypoints[target.trial])
        return e

    def close(self) -> None:
        self._renderer.close()


def last_finite(values: Sequence[float]) -> float:
    """The last finite value (NaN when there is none)."""
    for v in reversed(values):
        if math.isfinite(v):
            return float(v)
    return math.nan


def summarize(trials: Sequence[dict[str, Any]], site: str | None, mode: str,
              lighting: str | None = None) -> dict[str, Any]:
    """One table row over the trials of ``site`` (None: all sites) and ``mode``, under the patrol lighting
    ``lighting`` (None: all)."""
    rows = [t for t in trials if t["mode"] == mode and (site is None or t["site"] == site)
            and (lighting is None or t.get("lighting_current") == lighting)]
    flown = [t for t in rows if not t.get("skipped")]
    out: dict[str, Any] = {"autopilot": _flown_by(rows), "conditions": rows[0].get("conditions", "") if rows else "",
                           "site": site or "all", "mode": mode, "trials": len(flown), "lighting": lighting or "all"}
    if not flown:
        out["note"] = rows[0]["reason"] if rows else "not run"
        return out
    out.update(
        mean_e_kpa_true=mean([t.get("e_kpa_true", math.nan) for t in flown]),
        median_e_kpa_true=median([t.get("e_kpa_true", math.nan) for t in flown]),
        success_true_pct=100.0 * sum(bool(t.get("success_true")) for t in flown) / len(flown),
        mean_e_kpa=mean([t["e_kpa_final"] for t in flown]),
        median_e_kpa=median([t["e_kpa_final"] for t in flown]),
        mean_e_kpa_ref=mean([t.get("e_kpa_ref", math.nan) for t in flown]),
        success_pct=100.0 * sum(bool(t["success"]) for t in flown) / len(flown),
        median_pos_cm=100.0 * median([t["pos_err_m"] for t in flown]),
        median_rot_deg=median([t["rot_err_deg"] for t in flown]),
        median_iterations=median([t["iterations"] for t in flown]),
        median_frames=median([t.get("frames_evaluated", math.nan) for t in flown]),
        median_to_capture_s=median([t.get("time_to_capture_s", math.nan) for t in flown]),
        median_flight_s=median([t["flight_s"] for t in flown]),
        compute_s_per_iter=median([t["compute_s_per_iter"] for t in flown]),
        method=",".join(sorted({str(t["method"]) for t in flown})),
        controller=",".join(sorted({str(t["controller"]) for t in flown})),
        note="at the Stage 1 handover of the same flight" if mode == "stage1" else "",
    )
    return out


def _flown_by(rows: Sequence[dict[str, Any]]) -> str:
    """Who flew the rows: "rephoto", or the firmware's name and version."""
    names = sorted({f"ArduCopter {r.get('firmware') or 'SITL'}" if r.get("autopilot") == "ardupilot"
                    else "rephoto" for r in rows if not r.get("skipped")})
    return ", ".join(names)


def tables(trials: Sequence[dict[str, Any]], sites: Sequence[str], modes: Sequence[str]) -> dict[str, list[dict]]:
    """Table I (stage1 vs full per site), Table II (every mode per site and over all sites), and, when the
    trials flew under more than one patrol lighting, the lightings table (every mode per lighting, all sites)."""
    table1 = [summarize(trials, s, m) for s in sites for m in ("stage1", "full") if m in modes]
    table2 = [summarize(trials, s, m) for m in modes for s in (*sites, None) if m != "stage1"]
    lightings = list(dict.fromkeys(t["lighting_current"] for t in trials if t.get("lighting_current")))
    by_lighting = ([summarize(trials, None, m, light) for m in modes if m != "stage1" for light in lightings]
                   if len(lightings) > 1 else [])
    return {"table1": table1, "table2": table2, "lightings": by_lighting}


TARGETS = {
    "calm": "targets (calm): the default controller ≤ 1.0 px indoor, ≤ 1.5 px outdoor",
    "paper": "targets (paper): full ≤ the paper's 4.72 / 9.43 / 9.62 px; the default controller ≤ 2 px indoor, "
             "≤ 3 px outdoor, ≥ 95% success, median ≤ 3 cm and ≤ 0.3°, median ≤ 30 s from the handover to capture",
    "windy": "targets (windy): ≥ 90% success and ≤ 4 px, or a clean abort with the reason",
    "gnss": "targets (gnss): none of its own; compare with calm and paper",
}


__all__ = ["LIGHTING_COLUMNS", "TABLE_COLUMNS", "TARGETS", "TrueScore", "last_finite", "reference_e_kpa", "summarize",
           "tables"]
