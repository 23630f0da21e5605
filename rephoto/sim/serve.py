"""The simulated vehicle process: autopilot (MAVLink over UDP) + camera service + ground-truth channel.

``rephoto sim serve --site indoor --lighting dusk --mavlink udpin:127.0.0.1:14550`` (or
``python -m rephoto.sim.serve ...``) prints one line when everything listens::

    READY mavlink=udpin:127.0.0.1:14550 connect=udpout:127.0.0.1:14550 camera=http://127.0.0.1:8554 \
stream=http://127.0.0.1:8554/stream.mjpg truth=http://127.0.0.1:8555

(``none`` for a part that is off) and runs until SIGTERM/SIGINT. ``--signing-key-file PATH`` (or
``REPHOTO_MAVLINK_KEY`` / ``REPHOTO_MAVLINK_KEY_FILE``) turns MAVLink 2 signing on: unsigned packets are
refused. ``connect`` is the URL a ground station passes to ``Drone.connect``. :func:`serve_in_subprocess`
starts one for tests and benchmarks.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np

from rephoto.drone import link, signing
from rephoto.errors import ConfigError, LinkError, LinkTimeout, RephotoError, check_fields
from rephoto.sim.autopilot import Autopilot, AutopilotConfig, SimClock
from rephoto.sim.radio import radio_link
from rephoto.sim.vehicle import Fence, Vehicle, VehicleConfig, WindConfig

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class ServeConfig:
    """Everything the vehicle process needs. ``fence=None`` takes the site's bounds box."""

    site: str = "indoor"
    lighting: str = "noon"
    changes: tuple[str, ...] = ()
    wind: WindConfig = field(default_factory=WindConfig)
    mavlink: str = "udpin:127.0.0.1:14550"  # port 0: any free port (see the READY line)
    camera: bool = True
    camera_port: int = 0
    camera_width: int = 640
    camera_height: int = 480
    camera_fps: float = 10.0
    truth: bool = True
    truth_port: int = 0
    speedup: float = 1.0
    lockstep: bool = False
    seed: int = 0
    start_ned: tuple[float, float, float] | None = None  # None: the site's home
    start_yaw: float = 0.0
    fence: Fence | None = None
    # Std of the position-estimate wander (m). None: by site, 0.05 indoors (optical flow / beacons),
    # 0.3 outdoors (GNSS without RTK). Overrides vehicle.nav_drift_m.
    nav_drift_m: float | None = None
    camera_hfov_deg: float = 70.0
    # H.264 video as real drones send it (rephoto.sim.rtp_video): "udp://HOST:PORT" pushes RTP there (and RTCP
    # to PORT + 1), announced first in VIDEO_STREAM_INFORMATION; ``camera_rtsp`` also serves RTSP. Off: MJPEG only
    camera_rtp: str = ""
    camera_rtsp: bool = False
    camera_stamps: bool = True  # MJPEG parts carry their capture time (off: the pipeline estimates the latency)
    # A flight-conditions preset (sim.conditions: calm | gnss | windy | paper): the position estimate,
    # wind and camera effects. None: the site defaults above and an ideal camera. An explicit
    # ``wind`` or ``nav_drift_m`` still overrides the preset's.
    conditions: str | None = None
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    # Who flies: "rephoto" (our vehicle emulation) or "ardupilot" (the real firmware, ArduCopter SITL at
    # ``sitl``: None is $REPHOTO_ARDUPILOT_SITL, else ../shared/tools/ardupilot/arducopter; its -I ``instance``)
    flight_stack: str = "rephoto"
    sitl: str | None = None
    instance: int | None = 0  # None: the first free one
    # MAVLink 2 signing: the key's file (never the key itself: this config travels as JSON on a command line).
    # None: REPHOTO_MAVLINK_KEY / REPHOTO_MAVLINK_KEY_FILE from the environment, else no signing.
    signing_key_file: str | None = None

    def __post_init__(self) -> None:
        check_fields(
            self,
            {
                "camera_port": 0 <= self.camera_port <= 65535,
                "truth_port": 0 <= self.truth_port <= 65535,
                "speedup": math.isfinite(self.speedup) and self.speedup >= 0,
                "nav_drift_m": self.nav_drift_m is None or (math.isfinite(self.nav_drift_m) and self.nav_drift_m >= 0),
                "flight_stack": self.flight_stack in ("rephoto", "ardupilot"),
                "instance": self.instance is None or self.instance >= 0,
            },
        )

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> ServeConfig:
        try:
            d = json.loads(text)
            d["changes"] = tuple(d.get("changes", ()))
            d["wind"] = WindConfig(**d.get("wind", {}))
            if d.get("start_ned") is not None:
                d["start_ned"] = tuple(d["start_ned"])
            if d.get("fence") is not None:
                f = d["fence"]
                d["fence"] = Fence(**{**f, "min_ned": tuple(f["min_ned"]), "max_ned": tuple(f["max_ned"])})
            d["vehicle"] = VehicleConfig(**d.get("vehicle", {}))
            ap = dict(d.get("autopilot", {}))
            if "default_streams" in ap:
                ap["default_streams"] = tuple((str(n), float(h)) for n, h in ap["default_streams"])
            d["autopilot"] = AutopilotConfig(**ap)
            return cls(**d)
        except (ValueError, TypeError, KeyError) as e:
            raise ConfigError(f"--config-json: not a ServeConfig: {e}") from e


@dataclass(frozen=True)
class ReadyInfo:
    """What a running vehicle process listens on (``""`` where a part is off)."""

    mavlink: str
    connect: str
    camera: str
    stream: str
    truth: str

    def line(self) -> str:
        return "READY " + " ".join(f"{k}={v or 'none'}" for k, v in asdict(self).items())

    @classmethod
    def parse(cls, line: str) -> ReadyInfo:
        parts = dict(p.split("=", 1) for p in line.split()[1:] if "=" in p)
        names = [f.name for f in fields(cls)]
        return cls(**{n: "" if parts.get(n, "none") == "none" else parts[n] for n in names})


def _at_site_origin(config: ServeConfig) -> ServeConfig:
    """``config`` with its autopilot's home at the site's geographic origin (``Site.geo_origin``)."""
    from rephoto.sim.sites import get_site

    lat, lon, alt = get_site(config.site).geo_origin
    return replace(config, autopilot=replace(config.autopilot, home_lat_deg=lat, home_lon_deg=lon, home_alt_m=alt))


def _site_defaults(config: ServeConfig) -> tuple[Fence, tuple[float, float, float], float]:
    """Fence, start position and nav drift: from the config, else from the site (bounds, home, indoor)."""
    start, fence, drift = config.start_ned, config.fence, config.nav_drift_m
    if fence is None or start is None or drift is None:
        from rephoto.sim.sites import get_site

        site = get_site(config.site)
        if fence is None:
            fence = Fence(tuple(site.bounds_min), tuple(site.bounds_max))
        if start is None:
            start = tuple(site.home_ned)
        if drift is None:
            drift = 0.05 if site.indoor else 0.3
    return fence, (float(start[0]), float(start[1]), float(start[2])), float(drift)


def _with_conditions(config: ServeConfig) -> tuple[VehicleConfig, WindConfig, Any]:
    """The vehicle config, wind and camera effects under ``config.conditions`` (None: as configured)."""
    _, _, drift = _site_defaults(config)
    vehicle = replace(config.vehicle, initial_yaw=config.start_yaw, nav_drift_m=drift)
    if config.conditions is None:
        return vehicle, config.wind, None
    from rephoto.sim.conditions import conditions
    from rephoto.sim.sites import get_site

    cond = conditions(config.conditions)
    indoor = get_site(config.site).indoor
    pos, cam = cond.position(indoor), cond.camera
    vehicle = replace(
        vehicle, nav_drift_m=pos.horizontal_m if config.nav_drift_m is None else config.nav_drift_m,
        nav_drift_vertical_m=pos.vertical_m if config.nav_drift_m is None else None, nav_drift_tau_s=pos.tau_s,
        nav_drift_per_m=pos.drift_per_m, nav_drift_order=2 if pos.smooth else 1, nav_fast_m=pos.fast_m,
        nav_fast_vertical_m=pos.fast_vertical_m, nav_fast_tau_s=pos.fast_tau_s, camera_jitter_deg=cam.jitter_deg,
        camera_jitter_hz=cam.jitter_hz,
        gimbal_lag_s=cam.gimbal_lag_s,
    )
    wind = config.wind if config.wind != WindConfig() else cond.wind_at(indoor)
    return vehicle, wind, cam


def vehicle_of(config: ServeConfig) -> tuple[Vehicle, Any]:
    """The vehicle ``serve`` flies for ``config`` (at the site's origin, under its preset, seeded) and the
    camera effects of that preset."""
    config = _at_site_origin(config)
    fence, start, _ = _site_defaults(config)
    vehicle_config, wind, effects = _with_conditions(config)
    return Vehicle(vehicle_config, fence=fence, wind=wind, seed=config.seed, start_ned=start), effects


def link_delay(config: ServeConfig) -> tuple[float, float]:
    """(one-way delay, jitter) of the radio under ``config.conditions``: (0, 0) without a preset."""
    if config.conditions is None:
        return 0.0, 0.0
    from rephoto.sim.conditions import conditions

    cond = conditions(config.conditions)
    return cond.link_delay_s, cond.link_jitter_s


def camera_config(config: ServeConfig) -> Any:
    """The camera service's config of a vehicle: the site's world, its size, and its video streams."""
    from rephoto.sim.camera_service import CameraConfig

    rtp = None
    if config.camera_rtp or config.camera_rtsp:
        from rephoto.sim.rtp_video import RtpConfig

        rtp = RtpConfig(destination=config.camera_rtp, rtsp=config.camera_rtsp)
    return CameraConfig(site=config.site, lighting=config.lighting, changes=config.changes, width=config.camera_width,
                        height=config.camera_height, hfov_deg=config.camera_hfov_deg, fps=config.camera_fps,
                        port=config.camera_port, seed=config.seed, rtp=rtp, capture_stamps=config.camera_stamps)


def serve(
    config: ServeConfig,
    stop_event: threading.Event | None = None,
    on_ready: Callable[[ReadyInfo], None] | None = None,
) -> ReadyInfo:
    """Run the vehicle until ``stop_event`` is set; ``on_ready`` is called once all listens.

    Returns the ReadyInfo after a clean shutdown.
    """
    stop_event = stop_event or threading.Event()
    config = _at_site_origin(config)
    if config.flight_stack == "ardupilot":
        from rephoto.sim.firmware_vehicle import WorldParts, serve_firmware

        vehicle, wind, effects = _with_conditions(config)
        parts = WorldParts(_site_defaults(config)[1], vehicle, wind, effects, camera_config(config), ReadyInfo,
                           link_delay(config))
        return serve_firmware(config, parts, stop_event, on_ready)
    vehicle, effects = vehicle_of(config)
    clock = SimClock(config.speedup, config.lockstep)
    key = signing.load_key(config.signing_key_file)
    server = link.UdpServerLink(config.mavlink, config.autopilot.system_id, config.autopilot.component_id,
                                signing_key=key)
    if key is not None:
        logger.info("MAVLink 2 signing on: unsigned packets are refused")
    camera = None
    truth = None
    radio = contextlib.ExitStack()
    try:
        autopilot = Autopilot(vehicle, server, clock, None, config.autopilot)
        if config.camera:
            from rephoto.sim.camera_service import CameraService

            cam_cfg = camera_config(config)
            from rephoto.sim.camera_effects import camera_motion

            camera = CameraService(cam_cfg, lambda: autopilot.snapshot().camera_pose(), effects=effects,
                                   motion_fn=lambda: camera_motion(autopilot.snapshot()))
            camera.start()
            autopilot.camera = camera
        if config.truth:
            from rephoto.sim.truth import TruthServer

            def teleport(p: np.ndarray, yaw: float | None, pitch: float | None) -> None:
                autopilot.call_in_loop(lambda: vehicle.teleport(p, yaw, pitch))

            def still(index: int) -> Any:
                assert camera is not None
                t = camera.truth_for_still(index)
                return t.pose, t.intrinsics

            truth = TruthServer(autopilot.snapshot, port=config.truth_port, teleport_fn=teleport,
                                still_fn=still if camera is not None else None,
                                reseed_fn=lambda seed: autopilot.call_in_loop(lambda: vehicle.reseed(seed)))
            truth.start()
        info = ReadyInfo(
            mavlink=server.url,
            connect=radio.enter_context(radio_link(link.peer_url(server.url), *link_delay(config), seed=config.seed)),
            camera=camera.url if camera is not None else "",
            stream=camera.stream_url if camera is not None else "",
            truth=truth.url if truth is not None else "",
        )
        logger.info("vehicle ready: %s", info.line())
        if on_ready is not None:
            on_ready(info)
        autopilot.run(stop_event)
        return info
    finally:
        radio.close()
        if truth is not None:
            truth.stop()
        if camera is not None:
            camera.stop()
        server.close()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rephoto sim serve", description="Run the simulated vehicle until stopped.")
    p.add_argument("--site", default=ServeConfig.site)
    p.add_argument("--lighting", default=ServeConfig.lighting)
    p.add_argument("--changes", nargs="*", default=[], help="scene-change specs")
    p.add_argument("--wind", default="", help="SPEED[@FROM_DEG][~GUST], m/s and degrees, e.g. 3@270~1")
    p.add_argument("--conditions", default=None,
                   help="flight conditions preset: calm | gnss | windy | paper (default: site defaults, ideal camera)")
    p.add_argument("--mavlink", default=ServeConfig.mavlink, help="udpin:HOST:PORT (port 0: any free port)")
    p.add_argument("--camera-port", type=int, default=0)
    p.add_argument("--truth-port", type=int, default=0)
    p.add_argument("--no-camera", action="store_true")
    p.add_argument("--no-truth", action="store_true")
    p.add_argument("--speedup", type=float, default=1.0, help="sim time per wall second (SITL's --speedup)")
    p.add_argument("--lockstep", action="store_true", help="fixed-step physics as fast as allowed (speedup = cap)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--nav-drift", type=float, default=None,
                   help="std (m) of the position-estimate wander (default: 0.05 indoors, 0.3 outdoors)")
    p.add_argument("--no-gcs-failsafe", action="store_true", help="FS_GCS_ENABLE=0")
    p.add_argument("--gcs-failsafe-timeout", type=float, default=VehicleConfig.gcs_failsafe_timeout_s)
    p.add_argument("--signing-key-file", default=None, metavar="PATH",
                   help="MAVLink 2 signing key (64 hex digits or 32 bytes); default: $REPHOTO_MAVLINK_KEY(_FILE)")
    p.add_argument("--camera-rtp", default="", metavar="udp://HOST:PORT",
                   help="also send H.264 over RTP/UDP there (QGroundControl listens on 5600), announced first")
    p.add_argument("--camera-rtsp", action="store_true", help="also serve H.264 over RTSP")
    p.add_argument("--no-capture-stamps", action="store_true",
                   help="MJPEG parts without their capture time, as most cameras send them")
    p.add_argument("--autopilot", default="rephoto", choices=["rephoto", "ardupilot"],
                   help="who flies: our vehicle emulation, or the real flight firmware (ArduCopter SITL)")
    p.add_argument("--sitl", default=None, metavar="PATH",
                   help="the ArduCopter SITL binary (default $REPHOTO_ARDUPILOT_SITL, else ../shared/tools/ardupilot)")
    p.add_argument("-I", "--instance", type=int, default=0, help="firmware instance: its ports + 10·N")
    p.add_argument("--sysid", type=int, default=1, help="the vehicle's MAVLink system id")
    p.add_argument("--config-json", default=None, help=argparse.SUPPRESS)
    return p


def config_from_args(args: argparse.Namespace) -> ServeConfig:
    if args.config_json:
        config = ServeConfig.from_json(args.config_json)
        signing.load_key(config.signing_key_file)  # a bad key is a bad input: one line, exit 2
        return config
    signing.load_key(args.signing_key_file)
    vehicle = replace(
        VehicleConfig(), gcs_failsafe=not args.no_gcs_failsafe, gcs_failsafe_timeout_s=args.gcs_failsafe_timeout
    )
    link.parse_udp_url(args.mavlink)
    for name in ("camera_port", "truth_port"):
        if not 0 <= getattr(args, name) <= 65535:
            raise ConfigError(f"--{name.replace('_', '-')}: not a port: {getattr(args, name)}")
    if args.nav_drift is not None and not (math.isfinite(args.nav_drift) and args.nav_drift >= 0):
        raise ConfigError(f"--nav-drift: must be ≥ 0 metres, got {args.nav_drift}")
    if args.conditions is not None:
        from rephoto.sim.conditions import conditions

        conditions(args.conditions, "--conditions")
    if not math.isfinite(args.speedup) or args.speedup < 0:
        raise ConfigError(f"--speedup: must be ≥ 0, got {args.speedup}")
    if args.autopilot == "ardupilot":
        from rephoto.sim.firmware import check_binary

        check_binary(args.sitl)  # missing, not executable or not ArduPilot: one line, before anything starts
        if not 0 <= args.instance <= 50:
            raise ConfigError(f"-I/--instance: 0–50, got {args.instance}")
    if args.camera_rtp:
        from rephoto.sim.rtp_video import parse_destination

        parse_destination(args.camera_rtp)
    if not 1 <= args.sysid <= 254:
        raise ConfigError(f"--sysid: 1–254, got {args.sysid}")
    return ServeConfig(
        site=args.site, lighting=args.lighting, changes=tuple(args.changes), wind=WindConfig.parse(args.wind),
        mavlink=args.mavlink, camera=not args.no_camera, camera_port=args.camera_port, truth=not args.no_truth,
        truth_port=args.truth_port, speedup=args.speedup, lockstep=args.lockstep, seed=args.seed, vehicle=vehicle,
        nav_drift_m=args.nav_drift, conditions=args.conditions, signing_key_file=args.signing_key_file,
        flight_stack=args.autopilot, sitl=args.sitl, instance=args.instance, camera_rtp=args.camera_rtp,
        camera_rtsp=args.camera_rtsp, camera_stamps=not args.no_capture_stamps,
        autopilot=replace(AutopilotConfig(), system_id=args.sysid),
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Process entry: parse, serve until SIGTERM/SIGINT, exit 0; a bad input prints one line, exits 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--"]:
        argv = argv[1:]
    args = build_parser().parse_args(argv)
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)

    def ready(info: ReadyInfo) -> None:
        sys.stdout.write(info.line() + "\n")
        sys.stdout.flush()

    try:
        serve(config_from_args(args), stop, ready)
    except RephotoError as e:
        sys.stderr.write(f"rephoto: error: {e}\n")
        return 2
    return 0


# ---- for tests and benchmarks --------------------------------------------------------------


class VehicleProcess:
    """A ``python -m rephoto.sim.serve`` child. Output lines are kept (tail) and logged at DEBUG."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc = proc
        self.tail: collections.deque[str] = collections.deque(maxlen=50)
        self._ready_line: str | None = None
        self._ready = threading.Event()
        self._threads = [
            threading.Thread(target=self._drain, args=(proc.stdout, True), daemon=True, name="vehicle-stdout"),
            threading.Thread(target=self._drain, args=(proc.stderr, False), daemon=True, name="vehicle-stderr"),
        ]
        for t in self._threads:
            t.start()

    def _drain(self, stream: Any, is_stdout: bool) -> None:
        for line in stream:
            line = line.rstrip("\n")
            if is_stdout and line.startswith("READY ") and self._ready_line is None:
                self._ready_line = line
                self._ready.set()
            else:
                self.tail.append(line)
                logger.debug("vehicle: %s", line)
        if is_stdout:
            self._ready.set()  # EOF: the process ended

    def wait_ready(self, timeout_s: float) -> ReadyInfo:
        deadline = time.monotonic() + timeout_s
        while not self._ready.wait(0.1):
            if time.monotonic() > deadline:
                self.stop()
                raise LinkTimeout(f"vehicle process gave no READY line within {timeout_s:g} s")
        if self._ready_line is None:
            self.proc.wait(5)
            for t in self._threads:
                t.join(2)  # the last lines of stderr
            last = " | ".join(list(self.tail)[-8:])
            raise LinkError(f"vehicle process exited ({self.proc.returncode}) before READY: {last}")
        return ReadyInfo.parse(self._ready_line)

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM, then SIGKILL after ``timeout_s``; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                logger.warning("vehicle process %d ignored SIGTERM: killing it", self.proc.pid)
                self.proc.kill()
                self.proc.wait(5)
        for t in self._threads:
            t.join(2)
        return int(self.proc.returncode)


def serve_in_subprocess(config: ServeConfig, timeout_s: float = 60.0,
                        crash_restarts: int = 1) -> tuple[VehicleProcess, ReadyInfo]:
    """Start the vehicle process with ``config`` and wait for READY. The caller must ``.stop()`` it.

    One that dies by a signal before READY (the simulator itself crashed; nothing has flown, and its
    firmware died with it) is started again, at most ``crash_restarts`` times, with a warning holding
    its last lines (and, from faulthandler, every thread's stack)."""
    for attempt in range(crash_restarts + 1):
        vp = _start_vehicle_process(config)
        try:
            return vp, vp.wait_ready(timeout_s)
        except LinkError as e:
            vp.stop()
            if isinstance(e, LinkTimeout) or vp.proc.returncode >= 0 or attempt == crash_restarts:
                raise
            logger.warning("%s: starting the vehicle process again", e)
            time.sleep(1.0)
        except BaseException:
            vp.stop()
            raise
    raise AssertionError("unreachable")


def _start_vehicle_process(config: ServeConfig) -> VehicleProcess:
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    env.setdefault("PYTHONFAULTHANDLER", "1")  # a native crash prints every thread's Python stack
    proc = subprocess.Popen(
        [sys.executable, "-m", "rephoto.sim.serve", "--config-json", config.to_json()],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )
    return VehicleProcess(proc)


@contextlib.contextmanager
def vehicle_process(config: ServeConfig, timeout_s: float = 60.0) -> Iterator[tuple[VehicleProcess, ReadyInfo]]:
    """``with vehicle_process(cfg) as (proc, info):`` — always stopped on exit."""
    vp, info = serve_in_subprocess(config, timeout_s)
    try:
        yield vp, info
    finally:
        vp.stop()


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    sys.exit(main())
