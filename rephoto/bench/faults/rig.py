"""The test rig of every fault run: the mission, its map, a vehicle process, the proxies, a monitor and
``rephoto patrol`` as a separate process, exactly as a user runs them (see ``bench/realsite.py``).

The vehicle is the one ``rephoto patrol`` would start for the trial's mission (``SimWorld.serve_config``):
``sim.autopilot: ardupilot`` makes it the real firmware (ArduCopter SITL with our world around it), whose
telemetry port is TCP; the proxy then impairs whole frames (``tcp_proxy``) and the monitor watches on a
port of its own (SERIAL2). The map, a fixture of the bench and not under test, is always surveyed by our
vehicle, so both autopilots patrol one map.

A trial lives in its own folder (``<work>/<fault>/trial-<i>/``) with its own data root (the map is
copied in from ``<work>/base``, built once by ``rephoto map update``), the patrol's output files and
``result.json``; a trial with a ``result.json`` is finished and is not run again.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import yaml

from rephoto.bench.faults.camera_proxy import CameraFault, CameraProxy
from rephoto.bench.faults.config import QUICK, FaultsConfig
from rephoto.bench.faults.mavlink_rewrite import MavRewriter
from rephoto.bench.faults.monitor import VehicleMonitor, airborne
from rephoto.errors import RephotoError
from rephoto.netem.tcp_proxy import TcpProxy
from rephoto.netem.udp_proxy import Impairment, Relay, UdpProxy

logger = logging.getLogger(__name__)


def mission_dict(config: FaultsConfig, name: str = "faults", *, flown: bool = True) -> dict[str, Any]:
    """The trials' mission; ``flown=False``: the map's (no autopilot or speed-up: our vehicle surveys it)."""
    sim: dict[str, Any] = {"target_lighting": config.target_lighting, "lighting": config.lighting,
                           "changes": list(config.changes)}
    if flown:
        sim.update(autopilot=config.autopilot, speedup=config.speedup)
    return {"schema_version": 1, "name": name, "site": {"kind": "sim", "name": config.site},
            "link": {"mavlink": "udpout:127.0.0.1:9", "timeout_s": 30.0},
            "targets": [{"id": t, "name": t, "viewpoint": t} for t in config.targets],
            "sim": sim,
            "safety": {"max_speed_m_s": 1.0, "max_altitude_m": 4.5, "link_loss_action": config.link_loss_action,
                       "battery_floor_pct": 25}}


def rephoto_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "rephoto.cli", *args]


def base_env(data: Path) -> dict[str, str]:
    return {**os.environ, "REPHOTO_DATA": str(data), "PYTHONUNBUFFERED": "1"}


def ensure_base(config: FaultsConfig, work: Path) -> Path:
    """``<work>/base-<targets>``: the mission and its map (``rephoto map update``, skipped when fresh)."""
    base = work / f"base-{'-'.join(config.targets)}"
    if base in _READY:
        return base
    base.mkdir(parents=True, exist_ok=True)
    mission = base / "mission.yaml"
    mission.write_text(yaml.safe_dump(mission_dict(config, flown=False), sort_keys=False))
    t0 = time.monotonic()
    r = subprocess.run(rephoto_cmd("map", "update", "--mission", str(mission), "--data", str(base / "data")),
                       env=base_env(base / "data"), capture_output=True, text=True, timeout=1800)
    if r.returncode != 0:
        raise RephotoError(f"bench faults: map update failed: {(r.stderr or r.stdout).strip().splitlines()[-1:]}")
    logger.info("bench faults: map ready in %.0f s", time.monotonic() - t0)
    _READY.add(base)
    return base


_READY: set[Path] = set()  # bases whose map this process made current


# ---- one trial -------------------------------------------------------------------------------------


@dataclass
class PatrolRun:
    """One ``rephoto patrol`` process: exit code (-9: killed), wall time and what it printed."""

    rc: int | None
    wall_s: float
    stdout: str
    stderr: str
    killed_at_s: float | None = None
    pid: int = 0

    def summary(self) -> dict[str, Any]:
        return {"rc": self.rc, "wall_s": round(self.wall_s, 2), "killed_at_s": self.killed_at_s,
                "patrol_id": patrol_id(self.stdout) or resumed_id(self.stderr), "status": patrol_status(self.stdout),
                "rows": patrol_rows(self.stdout),
                # a traceback with no summary printed: the patrol died of an exception it did not handle
                # (exit 1, no summary: a handled error exits 2 with one line, a finished patrol prints its summary)
                "traceback": self.rc == 1 and "Traceback" in self.stderr and not patrol_id(self.stdout),
                "logged_tracebacks": self.stderr.count("Traceback"), "error": error_line(self.stderr),
                "vehicle_says": vehicle_texts(self.stderr)[-12:], "target_lines": target_lines(self.stderr)}


_ROW = re.compile(r"^\s+(\S+): (\S+) E_kpa stage1 (\S+) final (\S+)")
_TARGET = re.compile(r"rephoto\.patrol: patrol \S+: (\S+) (ok|failed|skipped) \((.*)\)$")


def patrol_rows(stdout: str) -> dict[str, dict[str, Any]]:
    rows = {}
    for line in stdout.splitlines():
        m = _ROW.match(line)
        if m:
            final = None if m.group(4) == "None" else float(m.group(4))
            rows[m.group(1)] = {"status": m.group(2), "e_kpa_final": final}
    return rows


def patrol_id(stdout: str) -> str | None:
    m = re.search(r"^patrol (\S+): \w+;", stdout, re.M)
    return m.group(1) if m else None


def resumed_id(stderr: str) -> str | None:
    """The patrol a run flew (from its log), also when it stopped before its summary."""
    m = re.search(r"rephoto\.patrol: patrol (\S+): \d+ targets to fly", stderr)
    return m.group(1) if m else None


def wait_landed(mon: Any, timeout_s: float = 120.0) -> float | None:
    """Seconds until the vehicle is disarmed (landed by a failsafe), or None when it is not within the timeout."""
    t0 = time.monotonic()
    return None if mon.wait_for(lambda s: not s.armed, timeout_s) is None else round(time.monotonic() - t0, 1)


def patrol_status(stdout: str) -> str | None:
    m = re.search(r"^patrol (\S+): (\w+);", stdout, re.M)
    return m.group(2) if m else None


def target_lines(stderr: str) -> list[dict[str, str]]:
    return [{"target": m.group(1), "status": m.group(2), "message": m.group(3)[:200]}
            for m in map(_TARGET.search, stderr.splitlines()) if m]


def vehicle_texts(stderr: str) -> list[str]:
    return [line.split("vehicle says: ", 1)[1] for line in stderr.splitlines() if "vehicle says: " in line]


def error_line(stderr: str) -> str | None:
    said = [ln for ln in stderr.splitlines() if ln.startswith("rephoto: error")]
    tb = [ln for ln in stderr.splitlines() if re.match(r"^\w+(\.\w+)*(Error|Exception)\b", ln)]
    pick = said or tb
    return pick[-1][:300] if pick else None


@dataclass(frozen=True, kw_only=True)
class Opening:
    """An opened trial (``Trial.open``): the vehicle process and its ReadyInfo, the monitor, the proxy the
    patrol connects through, the camera proxy (None without a camera fault) and the MAVLink rewriter."""

    vehicle: Any
    info: Any
    monitor: VehicleMonitor
    proxy: Relay
    camera: CameraProxy | None
    rewriter: MavRewriter


@dataclass
class Trial:
    """A trial's folder and the processes it started (all stopped by ``close``)."""

    config: FaultsConfig
    base: Path
    dir: Path
    seed: int
    cleanups: list[Callable[[], None]] = field(default_factory=list)
    firmware: str = ""  # the flight code's version (AUTOPILOT_VERSION, read by the monitor); "" on ours

    @property
    def data(self) -> Path:
        return self.dir / "data"

    @property
    def archive(self) -> Path:
        return self.data / "archive"

    @property
    def mission(self) -> Path:
        return self.dir / "mission.yaml"

    def prepare(self, mission: dict[str, Any] | None = None) -> None:
        if self.archive.is_mount():  # a tmpfs left by an interrupted disk-full trial
            subprocess.run(["umount", "-l", str(self.archive)], capture_output=True, timeout=20, check=False)
        if self.dir.exists():
            shutil.rmtree(self.dir)  # an unfinished trial starts again
        self.data.mkdir(parents=True)
        shutil.copytree(self.base / "data" / "sites", self.data / "sites")
        self.mission.write_text(yaml.safe_dump(mission or mission_dict(self.config), sort_keys=False))

    def until_airborne(self, mon: VehicleMonitor, done: threading.Event) -> bool:
        """Wait until the watched vehicle is airborne: False if the patrol ended (``done``) or the
        patrol's timeout passed first."""
        return mon.wait_for(airborne, self.config.patrol_timeout_s, done) is not None

    def close(self) -> None:
        for fn in reversed(self.cleanups):
            with contextlib.suppress(Exception):
                fn()
        self.cleanups.clear()

    # the vehicle
    def serve_config(self, seed_offset: int = 0) -> Any:
        """The vehicle ``rephoto patrol`` would start for the trial's mission (its ServeConfig), without truth."""
        from rephoto.mission import load_mission
        from rephoto.world import VehicleRequest, world_for

        world: Any = world_for(load_mission(self.mission))
        request = VehicleRequest("patrol", gcs_failsafe_s=self.config.gcs_failsafe_s,
                                 seed=self.seed + 5 + seed_offset)
        return replace(world.serve_config(request), sitl=self.config.sitl)

    def vehicle(self, seed_offset: int = 0) -> tuple[Any, Any]:
        """A fresh vehicle process (``rephoto.sim.serve``) under the patrol's conditions; (process, ReadyInfo)."""
        from rephoto.sim.serve import serve_in_subprocess

        proc, info = serve_in_subprocess(self.serve_config(seed_offset), timeout_s=180.0)
        self.cleanups.append(proc.stop)
        return proc, info

    def kill_vehicle(self, proc: Any, settle_s: float = 5.0) -> dict[str, Any]:
        """SIGKILL the vehicle process and everything it started (the firmware's ``arducopter``: a power
        loss takes the flight controller and its companion together); which pids were killed, and which
        of them still run ``settle_s`` later (orphans)."""
        pids = [proc.proc.pid, *descendants(proc.proc.pid)]
        names = {p: os.path.basename(cmdline(p).split(" ", 1)[0]) or "?" for p in pids}
        for pid in pids:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGKILL)
        t = time.monotonic()
        deadline = t + settle_s
        while any(alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.05)
        return {"killed_at": t, "killed_pids": names,
                "orphans_alive": [p for p in pids if alive(p)], "firmware_pids_left": firmware_pids(pids)}

    def proxies(self, info: Any, impair: Impairment | None = None, camera: CameraFault | None = None,
                clock: Callable[[float], float] | None = None) -> tuple[Relay, CameraProxy | None, MavRewriter]:
        """A proxy in front of the vehicle, UDP or TCP as its telemetry port (and a camera proxy, its URLs
        rewritten to it)."""
        cam = None
        urls: dict[str, str] = {}
        if camera is not None and info.camera:
            cam = CameraProxy(info.camera, camera, seed=self.seed).start()
            self.cleanups.append(cam.stop)
            urls = {info.camera: cam.url}
        rewriter = MavRewriter(urls, clock)
        kind = TcpProxy if info.connect.startswith("tcp:") else UdpProxy
        proxy = kind(vehicle_addr(info), impair, seed=self.seed, rewrite=rewriter).start()
        self.cleanups.append(proxy.stop)
        return proxy, cam, rewriter

    def monitor(self, info: Any) -> VehicleMonitor:
        """The unproxied watcher: on the firmware a TCP port of its own, and the firmware's version read there."""
        host, port = vehicle_addr(info)
        tcp = info.connect.startswith("tcp:")
        mon = VehicleMonitor((host, port + SERIAL2_AFTER_GCS) if tcp else (host, port), tcp=tcp).start()
        self.cleanups.append(mon.stop)
        if tcp:
            from rephoto.bench.flight import firmware_version

            self.firmware = firmware_version(mon)
        return mon

    def open(self, impair: Impairment | None = None, *, camera: CameraFault | None = None,
             clock: Callable[[float], float] | None = None, prepare: bool = True) -> Opening:
        """Every fault run's opening: the trial's folder (``prepare``; False: the caller prepared it), a fresh
        vehicle, the unproxied monitor and the proxies in front of the vehicle (``proxies``' arguments)."""
        if prepare:
            self.prepare()
        vehicle, info = self.vehicle()
        mon = self.monitor(info)
        proxy, cam, rewriter = self.proxies(info, impair, camera=camera, clock=clock)
        return Opening(vehicle=vehicle, info=info, monitor=mon, proxy=proxy, camera=cam, rewriter=rewriter)

    # the patrol
    def patrol(self, url: str, *, resume: bool = False, name: str = "patrol", timeout_s: float | None = None,
               kill_at_s: float | None = None,
               on_start: Callable[[subprocess.Popen, threading.Event], None] | None = None,
               prefix: list[str] | None = None, preexec: Callable[[], None] | None = None) -> PatrolRun:
        """Run ``rephoto patrol`` to the end (or SIGKILL it ``kill_at_s`` after start); bounded by the timeout."""
        args = ["patrol", "--mission", str(self.mission), "--vehicle", url, "--data", str(self.data),
                "--reports", str(self.dir / "reports")] + (["--resume", "latest"] if resume else [])
        cmd = prefix + args if prefix is not None else [*(self.config.rephoto_cmd or rephoto_cmd()), *args]
        out, err = self.dir / f"{name}.out", self.dir / f"{name}.err"
        timeout_s = timeout_s or self.config.patrol_timeout_s
        t0 = time.monotonic()
        with open(out, "w") as fo, open(err, "w") as fe:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=fo, stderr=fe, env=base_env(self.data),
                                    start_new_session=True, preexec_fn=preexec)
            self.cleanups.append(lambda: _killpg(proc))
            done = threading.Event()
            if on_start is not None:
                threading.Thread(target=on_start, args=(proc, done), daemon=True).start()
            killed, timed_out = None, False
            try:
                limit = timeout_s if kill_at_s is None else min(kill_at_s, timeout_s)
                proc.wait(limit)
            except subprocess.TimeoutExpired:
                if kill_at_s is not None and kill_at_s < timeout_s:
                    proc.send_signal(signal.SIGKILL)  # the patrol only, as `kill -9 PID`: its children live on
                    killed = round(time.monotonic() - t0, 2)
                else:
                    logger.warning("patrol %s still running after %g s: killing it", name, timeout_s)
                    timed_out = True
                    _killpg(proc)
                proc.wait(10)
            finally:
                done.set()
            if proc.returncode == -signal.SIGKILL and killed is None and not timed_out:  # the fault's own kill
                killed = round(time.monotonic() - t0, 2)
        return PatrolRun(proc.returncode, time.monotonic() - t0, out.read_text(), err.read_text(), killed, proc.pid)


def _killpg(proc: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(5)


SERIAL2_AFTER_GCS = 1  # SITL: the ground station on SERIAL1 (TCP 5762+10·I), the monitor on SERIAL2 (5763+10·I)


def vehicle_addr(info: Any) -> tuple[str, int]:
    """(host, port) of a ReadyInfo's ``udpout:`` or ``tcp:`` URL."""
    _, host, port = info.connect.split(":")
    return host, int(port)


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (children first, then theirs)."""
    out, todo = [], children(pid)
    while todo:
        out += todo
        todo = [g for c in todo for g in children(c)]
    return out


def firmware_pids(among: list[int]) -> list[int]:
    """Which of ``among`` ``pgrep -f arducopter`` still lists (other runs' firmware is not ours to judge)."""
    try:
        r = subprocess.run(["pgrep", "-f", "arducopter"], capture_output=True, text=True, timeout=10, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return []
    listed = {int(x) for x in r.stdout.split() if x.isdigit()}
    return sorted(p for p in among if p in listed and alive(p))


def children(pid: int) -> list[int]:
    """Direct child pids of ``pid`` (from /proc)."""
    out = []
    with contextlib.suppress(OSError):
        for task in os.listdir(f"/proc/{pid}/task"):
            with contextlib.suppress(OSError), open(f"/proc/{pid}/task/{task}/children") as f:
                out += [int(x) for x in f.read().split()]
    return out


def cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def localizer_workers(patrol_pid: int) -> list[int]:
    """The patrol's spawned localizer worker(s): children running multiprocessing's ``spawn_main``."""
    return [c for c in children(patrol_pid) if "spawn_main" in cmdline(c)]


@contextlib.contextmanager
def trial_folder(config: FaultsConfig, base: Path, work: Path, fault: str, i: int) -> Iterator[Trial | None]:
    """The trial's folder: None when it already has a result (resumable runs skip it)."""
    d = work / fault / f"trial-{i}"
    if (d / "result.json").is_file():
        yield None
        return
    trial = Trial(config, base, d, config.seed + 1000 * i + sum(map(ord, fault)))
    try:
        yield trial
    finally:
        trial.close()


def save_result(trial: Trial, result: dict[str, Any]) -> dict[str, Any]:
    (trial.dir / "result.json").write_text(json.dumps(result, indent=2, default=str))
    return result


def load_result(work: Path, fault: str, i: int) -> dict[str, Any]:
    return json.loads((work / fault / f"trial-{i}" / "result.json").read_text())


__all__ = ["QUICK", "FaultsConfig", "Opening", "PatrolRun", "Trial", "ensure_base", "localizer_workers", "mission_dict",
           "trial_folder"]
