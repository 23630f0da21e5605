"""A real-site patrol, end to end, against a drone that rephoto did not start: ``rephoto bench realsite``.

The simulator only stands in for a drone on the network. Every step is the command a user would run,
in its own process, and the patrol runs where importing ``rephoto.sim`` raises:

1. a vehicle (``rephoto.sim.serve`` in a separate process) at the map's lighting, reached only through
   MAVLink and its camera URL;
2. the target photos as files: simulator snapshots at the targets' viewpoints, one of them from another
   camera (``other_camera``: another resolution and focal length), as old photos from another drone;
3. ``rephoto map capture`` flies a waypoint file and saves the stills: with ``capture: site`` the survey
   planner's shots around the targets and a fan where the drone takes off; with ``capture: targets``
   what a user photographs (a few positions and headings per target at its own height, nothing of the
   take-off spot, a dock away from the targets), so the calibration must be planned from the map;
4. ``rephoto map build --images`` without ``--intrinsics`` (the map self-calibrates);
5. a new vehicle at the patrol's lighting with the scene changes, and ``rephoto patrol`` on a
   ``kind: real`` mission: registration, the calibration (at the spot planned from the map when the
   photos carry their positions), every target.

With ``baseline`` it also patrols a ``kind: sim`` mission of the same targets under the same lighting
and changes (the simulator's own map), and reports the ratio of the mean final E_kpa.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from rephoto.errors import RephotoError, check_fields

# the patrol runs with the simulator unimportable, as on a machine that only has the real drone
BLOCK_SIM = "import sys; sys.modules['rephoto.sim'] = None; from rephoto.cli import main; sys.exit(main())"


CAPTURES = ("site", "targets")


@dataclass(frozen=True, kw_only=True)
class RealSiteConfig:
    """``bench realsite``: the site and targets, the other camera, the map photos' plan, the clocks."""

    site: str = "indoor"
    targets: tuple[str, ...] = ("valve_1", "gauge_1", "poster_1")
    other_camera: str = "valve_1"  # this target's photo comes from another camera
    other_size: tuple[int, int] = (800, 600)
    other_hfov_deg: float = 58.0
    map_lighting: str = "noon"
    lighting: str = "dusk"
    changes: tuple[str, ...] = ("damage:wall_east_lower_1:graffiti",)
    geofence: tuple[tuple[float, float, float], tuple[float, float, float]] = ((-7.0, -3.0, -4.0), (7.0, 3.0, 0.5))
    shots_preset: str = "tiny"
    home_yaws_deg: tuple[float, ...] = (-20.0, 0.0, 20.0, 45.0, 70.0, 90.0)
    capture: str = "site"  # site | targets (see the module doc)
    dock_ned: tuple[float, float, float] | None = None  # the take-off spot; None: the site's home
    # capture: targets, per target: stand-offs back and lateral offsets (m), heights above and below its own
    user_offsets_m: tuple[tuple[float, float], ...] = ((0.0, 0.0), (0.0, -0.6), (0.0, 0.6), (0.7, -0.4), (0.7, 0.4))
    user_heights_m: tuple[float, ...] = (-0.15, 0.25)
    user_extra_yaws_deg: tuple[float, ...] = (-20.0, 20.0)
    speedup: float = 4.0  # the capture flight's simulator clock
    # the calibration's and the patrols' simulator clock: 1 flies them in real time, as a real drone does
    # (the flight code keeps to vehicle time, so a faster one only shortens the wait; tests use it)
    flight_speedup: float = 1.0
    baseline: bool = False
    timeout_s: float = 1500.0
    seed: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_fields(self, {"targets": bool(self.targets), "other_size": min(self.other_size) >= 1,
                            "other_hfov_deg": 0.0 < self.other_hfov_deg < 180.0, "capture": self.capture in CAPTURES,
                            "speedup": self.speedup > 0.0, "flight_speedup": self.flight_speedup > 0.0,
                            "timeout_s": self.timeout_s > 0.0})


QUICK = RealSiteConfig(targets=("valve_1", "gauge_1"))
# what a user does: photos only around the targets, the dock in the hall's north-west corner (3.6 m from
# the nearest target, clear straight legs to all three)
USER = RealSiteConfig(capture="targets", dock_ned=(-6.5, 2.5, 0.0))


def _run(cmd: list[str], env: dict[str, str], timeout_s: float, what: str, ok: tuple[int, ...] = (0,)) -> str:
    """Run one step's command; RephotoError with its last lines unless it exits with one of ``ok``."""
    t0 = time.monotonic()
    try:
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise RephotoError(f"{what}: still running after {timeout_s:g} s; stopped") from None
    if r.returncode not in ok:
        tail = (r.stderr or r.stdout).strip().splitlines()[-5:]
        raise RephotoError(f"{what} exited {r.returncode}: {' | '.join(tail)}")
    print(f"[realsite] {what}: {time.monotonic() - t0:.0f} s", file=sys.stderr)
    return r.stdout


def _rephoto(*args: str) -> list[str]:
    return [sys.executable, "-m", "rephoto.cli", *args]


def _viewpoint_pose(site: Any, name: str) -> str:
    vp = site.viewpoints[name]
    p = vp.position_ned
    return f"{p[0]},{p[1]},{p[2]},{math.degrees(vp.yaw)},{math.degrees(vp.gimbal_pitch)}"


def waypoints(config: RealSiteConfig) -> list[dict[str, float]]:
    """The capture flight's waypoints, by ``config.capture`` (see the module doc)."""
    if config.capture not in CAPTURES:
        raise RephotoError(f"realsite: capture must be one of {', '.join(CAPTURES)}, got {config.capture!r}")
    return _site_waypoints(config) if config.capture == "site" else _user_waypoints(config)


def _wp(p: Any, yaw: float, pitch: float) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2]), "yaw_deg": math.degrees(yaw),
            "pitch_deg": math.degrees(pitch)}


def _site_waypoints(config: RealSiteConfig) -> list[dict[str, float]]:
    """Shots around the targets (the survey planner's, as a pilot plans a flight from a site plan) and a
    fan of headings where the drone takes off and will hover for its calibration."""
    from dataclasses import replace

    from rephoto.sim.sites import get_site
    from rephoto.stage1.survey import SURVEY_PRESETS, plan_waypoints

    site = get_site(config.site)
    cfg = replace(SURVEY_PRESETS[config.shots_preset], viewpoints=config.targets, max_viewpoints=None)
    home = [float(x) for x in (config.dock_ned or site.home_ned)]
    out = [{"x": home[0] + dx, "y": home[1] + dy, "z": -1.5 + dz, "yaw_deg": yaw, "pitch_deg": 0.0}
           for yaw in config.home_yaws_deg for dx, dy, dz in ((0, 0, 0), (0, 0.8, -0.8))]
    out += [_wp(w.position_ned, w.yaw, w.gimbal_pitch) for w in plan_waypoints(site, cfg, None)]
    return out


def _user_waypoints(config: RealSiteConfig) -> list[dict[str, float]]:
    """Per target, from a few positions around its viewpoint at its own height (and a little above and
    below), each aimed at the target, plus two more headings from the viewpoint itself."""
    from rephoto import geometry
    from rephoto.sim.sites import get_site
    from rephoto.stage1.survey import aim

    site = get_site(config.site)
    out = []
    for name in config.targets:
        vp = site.viewpoints[name]
        c = np.asarray(vp.position_ned, float)
        subject = c + geometry.frd_to_ned(np.array([2.0, 0.0, 0.0]), vp.yaw)  # toward what the photo shows
        for back, side in config.user_offsets_m:
            for dz in config.user_heights_m:
                p = c + geometry.frd_to_ned(np.array([-back, side, -dz]), vp.yaw)
                out.append(_wp(p, *aim(p, subject)))
        out += [_wp(c, vp.yaw + math.radians(d), vp.gimbal_pitch) for d in config.user_extra_yaws_deg]
    return out


def _mission(config: RealSiteConfig, name: str, site: dict[str, Any], targets: list[dict[str, Any]],
             link: dict[str, Any] | None = None, sim: dict[str, Any] | None = None) -> dict[str, Any]:
    lo, hi = config.geofence
    m: dict[str, Any] = {"schema_version": 1, "name": name, "site": site, "targets": targets,
                         "safety": {"geofence": {"min_ned": list(lo), "max_ned": list(hi)}, "max_speed_m_s": 1.0,
                                    "max_altitude_m": 4.5, "link_loss_action": "LAND"}}
    if link is not None:
        m["link"] = link
    if sim is not None:
        m["sim"] = sim
    return m


def _write(path: Path, obj: Any) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(obj, sort_keys=False))
    return path


def _serve(config: RealSiteConfig, lighting: str, changes: tuple[str, ...], speedup: float = 1.0) -> Any:
    from rephoto.sim.serve import ServeConfig, vehicle_process

    return vehicle_process(ServeConfig(site=config.site, lighting=lighting, changes=changes, truth=False,
                                       mavlink="udpin:127.0.0.1:0", speedup=speedup, seed=config.seed + 5,
                                       start_ned=config.dock_ned), timeout_s=120.0)


def _link(info: Any) -> dict[str, Any]:
    return {"mavlink": info.connect, "camera": info.camera, "timeout_s": 30.0}


def _target_photos(config: RealSiteConfig, work: Path, env: dict[str, str]) -> dict[str, Path]:
    from rephoto.sim.sites import get_site

    site = get_site(config.site)
    photos = {}
    for name in config.targets:
        out = work / "targets" / f"{name}.png"
        size = ["--width", str(config.other_size[0]), "--height", str(config.other_size[1]), "--hfov-deg",
                str(config.other_hfov_deg)] if name == config.other_camera else []
        pose = f"--pose={_viewpoint_pose(site, name)}"  # '=': a pose may start with a minus sign
        _run(_rephoto("sim", "snapshot", "--site", config.site, "--lighting", config.map_lighting, pose, "--out",
                      str(out), "--seed", str(config.seed + 11), *size), env, 120, f"target photo {name}")
        photos[name] = out
    return photos


def _patrol_rows(stdout: str) -> dict[str, dict[str, Any]]:
    """target -> {status, e_kpa_stage1, e_kpa_final} from ``rephoto patrol``'s summary lines."""
    rows = {}
    for line in stdout.splitlines():
        parts = line.split()
        if len(parts) >= 7 and parts[0].endswith(":") and parts[2:4] == ["E_kpa", "stage1"] and "final" in parts:
            s1, final = parts[4], parts[parts.index("final") + 1]
            rows[parts[0][:-1]] = {"status": parts[1], "e_kpa_stage1": None if s1 == "None" else float(s1),
                                   "e_kpa_final": None if final == "None" else float(final)}
    return rows


def _step(work: Path, name: str, timings: dict[str, float], fn: Any) -> None:
    """Run a step once: a finished one is kept (its time read back from ``work/steps.json``)."""
    path = work / "steps.json"
    done = json.loads(path.read_text()) if path.is_file() else {}
    if name not in done:
        t0 = time.monotonic()
        fn()
        done[name] = time.monotonic() - t0
        path.write_text(json.dumps(done, indent=2))
    timings[f"{name}_s"] = done[name]


def _capture_and_build(config: RealSiteConfig, work: Path, env: dict[str, str], site: dict[str, Any],
                       targets: list[dict[str, Any]], timings: dict[str, float]) -> None:
    """Steps 3–4, and the calibration flown once at the map's lighting (``rephoto map calibrate``)."""
    _write(work / "waypoints.yaml", {"waypoints": waypoints(config)})

    def capture() -> None:
        with _serve(config, config.map_lighting, (), config.speedup) as (_p, info):
            m = _write(work / "capture.yaml", _mission(config, "capture", site, targets, _link(info)))
            _run(_rephoto("map", "capture", "--mission", str(m), "--waypoints", str(work / "waypoints.yaml"),
                          "--out", str(work / "photos")), env, config.timeout_s, "map capture")

    def calibrate() -> None:
        with _serve(config, config.map_lighting, (), config.flight_speedup) as (_p, info):
            m = _write(work / "calibrate.yaml", _mission(config, "real-patrol", site, targets, _link(info)))
            _run([sys.executable, "-c", BLOCK_SIM, "map", "calibrate", "--mission", str(m)], env, config.timeout_s,
                 "map calibrate (rephoto.sim unimportable)")

    _step(work, "capture", timings, capture)
    _step(work, "map_build", timings, lambda: _run(
        _rephoto("map", "build", "--images", str(work / "photos" / "images"), "--out", str(work / "map")), env,
        config.timeout_s, "map build (no intrinsics)"))
    _step(work, "calibrate", timings, calibrate)


def run_real_site(config: RealSiteConfig, work: Path, lightings: tuple[str, ...] | None = None,
                  runs: int = 1) -> dict[str, Any]:
    """Steps 1–5 of the module doc, then ``runs`` patrols under each of ``lightings`` (default: the
    config's) on the same map and calibration; returns each patrol's rows and the timings."""
    env = {**os.environ, "REPHOTO_DATA": str(work / "data"), "REPHOTO_REPORTS": str(work / "reports")}
    timings: dict[str, float] = {}
    work.mkdir(parents=True, exist_ok=True)
    photos = _target_photos(config, work, env)
    targets = [{"id": n, "photo": str(p)} for n, p in photos.items()]
    site = {"kind": "real", "name": f"{config.site}-real", "map_dir": str(work / "map")}
    _capture_and_build(config, work, env, site, targets, timings)
    patrols = []
    for lighting in lightings or (config.lighting,):
        for run in range(runs):
            t0 = time.monotonic()
            with _serve(config, lighting, config.changes, config.flight_speedup) as (_p, info):
                m = _write(work / "patrol.yaml", _mission(config, "real-patrol", site, targets, _link(info)))
                out = _run([sys.executable, "-c", BLOCK_SIM, "patrol", "--mission", str(m)], env, config.timeout_s,
                           f"patrol at {lighting}, run {run + 1} (rephoto.sim unimportable)", ok=(0, 1))
            patrols.append({"lighting": lighting, "run": run + 1, "rows": _patrol_rows(out), "stdout": out,
                            "patrol_s": time.monotonic() - t0})
    sitemap = json.loads(next((work / "map" / "versions").glob("v*/sitemap.json")).read_text())
    return {"rows": patrols[0]["rows"], "patrols": patrols, "timings_s": timings, "stdout": patrols[0]["stdout"],
            "calibration": sitemap.get("anchor"), "photos": len(list((work / "photos" / "images").glob("*.jpg"))),
            "report": str(next((work / "reports").rglob("report.html"), ""))}


def run_sim_site(config: RealSiteConfig, work: Path) -> dict[str, Any]:
    """The same targets patrolled as a ``kind: sim`` mission (the simulator's own map and transit)."""
    env = {**os.environ, "REPHOTO_DATA": str(work / "sim-data"), "REPHOTO_REPORTS": str(work / "sim-reports")}
    sim = {"target_lighting": config.map_lighting, "lighting": config.lighting, "changes": list(config.changes)}
    targets = [{"id": n, "viewpoint": n} for n in config.targets]
    m = _write(work / "sim-patrol.yaml", _mission(config, "sim-patrol", {"kind": "sim", "name": config.site},
                                                  targets, sim=sim))
    t0 = time.monotonic()
    out = _run(_rephoto("patrol", "--mission", str(m)), env, config.timeout_s, "simulator-site patrol", ok=(0, 1))
    return {"rows": _patrol_rows(out), "timings_s": {"total_s": time.monotonic() - t0}, "stdout": out}


def _px(v: float | None) -> str:
    return "" if v is None else f"{v:.2f}"


def _mean_final(rows: dict[str, dict[str, Any]]) -> float:
    vals = [r["e_kpa_final"] for r in rows.values() if r["e_kpa_final"] is not None]
    return sum(vals) / len(vals) if vals else math.nan


THETA_PX = 5.0  # indoor θ


def _target_rows(config: RealSiteConfig, result: dict[str, Any]) -> list[dict[str, Any]]:
    """The first patrol, target by target, beside the simulator-site baseline when it ran."""
    rows = []
    for tid in config.targets:
        r = result["real"]["rows"].get(tid, {"status": "missing", "e_kpa_final": None})
        s = result.get("sim", {}).get("rows", {}).get(tid, {})
        rows.append({"target": tid, "target photo": "other camera" if tid == config.other_camera else "drone camera",
                     "real: status": r["status"], "real: Stage 1": _px(r.get("e_kpa_stage1")),
                     "real: final": _px(r["e_kpa_final"]),
                     "under θ": r["e_kpa_final"] is not None and r["e_kpa_final"] < THETA_PX,
                     "sim: Stage 1": _px(s.get("e_kpa_stage1")), "sim: final": _px(s.get("e_kpa_final"))})
    return rows


def _patrol_table(config: RealSiteConfig, patrols: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per patrol: how many targets were archived ok under θ, and the mean final E_kpa."""
    out = []
    for p in patrols:
        ok = [t for t in config.targets if p["rows"].get(t, {}).get("status") == "ok"
              and (p["rows"][t].get("e_kpa_final") or math.inf) < THETA_PX]
        out.append({"lighting": p["lighting"], "run": p["run"], "ok under θ": f"{len(ok)} / {len(config.targets)}",
                    "mean final E_kpa": _px(_mean_final(p["rows"])), "patrol (s)": f"{p['patrol_s']:.0f}"})
    return out


def main(config: RealSiteConfig, out_dir: Path, lightings: tuple[str, ...] | None = None,
         runs: int = 1) -> dict[str, Any]:
    """Run the bench; write ``realsite.json`` and ``realsite.md`` into ``out_dir``."""
    from rephoto.bench.common import markdown_table

    out_dir = Path(out_dir).resolve()  # the missions name their files by absolute path
    out_dir.mkdir(parents=True, exist_ok=True)
    real = run_real_site(config, out_dir / "work", lightings, runs)
    result: dict[str, Any] = {"config": asdict(config), "real": real}
    if config.baseline:
        result["sim"] = run_sim_site(config, out_dir / "work")
    result["mean_final_real"] = _mean_final(real["rows"])
    if "sim" in result:
        result["mean_final_sim"] = _mean_final(result["sim"]["rows"])
        result["ratio_real_to_sim"] = result["mean_final_real"] / result["mean_final_sim"]
    result["table"] = _target_rows(config, result)
    result["patrol_table"] = _patrol_table(config, real["patrols"])
    result["all_ok"] = all(r["ok under θ"].startswith(f"{len(config.targets)} ") for r in result["patrol_table"])
    (out_dir / "realsite.json").write_text(json.dumps(result, indent=2, default=str))
    (out_dir / "realsite.md").write_text(markdown_table(result["table"]) + "\n\n"
                                         + markdown_table(result["patrol_table"]) + "\n")
    return result


__all__ = ["CAPTURES", "QUICK", "USER", "RealSiteConfig", "main", "run_real_site", "run_sim_site", "waypoints"]
