"""A simulator vehicle flown by the real flight firmware: ``rephoto sim serve --autopilot ardupilot``.

The firmware (ArduCopter SITL, ``rephoto.sim.firmware``) flies its own airframe (``--model +``), and our
world stays around it: the site, lighting, changes, camera, conditions preset and ground truth are the
simulator's, reached through the companion computer (``rephoto.sim.companion``) on the firmware's SERIAL0.
A ground station connects to SERIAL1 (``tcp:127.0.0.1:5762+10·I``), as to a real drone's telemetry port.

**Why the firmware's own physics** (``--model +``) rather than its JSON interface fed by our dynamics: the
airframe model, motor and battery dynamics and sensor noise are the ones ArduPilot's controller gains
(``copter.parm``) are tuned and tested against, so its EKF, position controller and failsafes behave as
on ArduPilot's own test flights; a point-mass model of ours, driven by motor outputs, would have to be
retuned to the same gains and could only be less real. The preset's wind is mapped onto ``SIM_WIND_*``;
its camera effects stay the camera's; indoors its position wander drives the companion's visual
odometry, outdoors the offset of the firmware's simulated GNSS (``SIM_GPS1_GLTCH_*``, set by the
companion; its own ``SIM_GPS1_NOISE`` is 0): both vehicles' estimates wander alike.

**Warm-up.** Pre-arm checks pass after about 37 s of simulated time. The firmware starts at
``WARM_SPEEDUP`` (indoors ``WARM_SPEEDUP_VISION``), and once its EKF is healthy ``SIM_SPEEDUP`` is set to the
configured speed, at most ``MAX_SPEEDUP``; only then is the READY line printed.

**Why a speed cap.** The firmware's clock runs on its own; the companion is a Python process sharing two
cores with the pipeline. ArduPilot calls visual odometry unhealthy after about 0.3 s of simulated time
without a VISION_POSITION_ESTIMATE, and its gimbal after a gap in GIMBAL_DEVICE_ATTITUDE_STATUS: at a
speedup of 8 a 40 ms stall of the companion is such a gap (measured: a survey at 8× failed its pre-arm
checks with "VisOdom: not healthy" and "Mount: not healthy"; at 10× during the warm-up, before anything
else runs, it holds). Above ``MAX_SPEEDUP`` a run would measure our scheduler, not the flight code.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from rephoto.errors import ConfigError
from rephoto.sim.companion import Companion, CompanionConfig
from rephoto.sim.firmware import Firmware, FirmwareConfig, free_instance
from rephoto.sim.local_origin import LocalOrigin
from rephoto.sim.radio import radio_link

logger = logging.getLogger(__name__)

GCS_PORT_OFFSET = 2  # SERIAL1: TCP 5762 (+10·I)
WARM_SPEEDUP = 10.0  # measured stable on this 2-core machine (nothing else runs during the warm-up)
WARM_SPEEDUP_VISION = 5.0  # indoors the EKF also needs the companion's visual odometry on time
MAX_SPEEDUP = 2.0
WARM_TIMEOUT_S = 60.0  # wall seconds for the EKF to become healthy at WARM_SPEEDUP


def site_params(indoor: bool, wind: Any, gcs_failsafe: bool, gcs_timeout_s: float) -> dict[str, float]:
    """The firmware parameters of a site: the gimbal driver, the link-loss failsafe, wind and (indoors)
    external navigation instead of GNSS."""
    params: dict[str, float] = {
        "MNT1_TYPE": 6,  # a MAVLink gimbal v2 device (the companion's component 154)
        "MNT1_PITCH_MIN": -90, "MNT1_PITCH_MAX": 30,
        "MNT1_DEFLT_MODE": 1, "MNT1_NEUTRAL_X": 0, "MNT1_NEUTRAL_Y": 0, "MNT1_NEUTRAL_Z": 0,  # level at start
        "FS_GCS_ENABLE": 1 if gcs_failsafe else 0, "FS_GCS_TIMEOUT": gcs_timeout_s,
        "SIM_WIND_SPD": wind.speed_mps, "SIM_WIND_DIR": wind.from_deg, "SIM_WIND_TURB": wind.gust_mps,
        "SIM_WIND_T": 0 if wind.gust_mps == 0 else 1,
    }
    if indoor:
        params.update({"GPS1_TYPE": 0, "VISO_TYPE": 1, "EK3_SRC1_POSXY": 6, "EK3_SRC1_VELXY": 0,
                       "EK3_SRC1_POSZ": 1, "EK3_SRC1_VELZ": 0, "EK3_SRC1_YAW": 1})
    return params


@dataclass(frozen=True)
class WorldParts:
    """What ``rephoto.sim.serve`` has worked out of a ServeConfig for the firmware's vehicle: the start
    position (site NED), the vehicle config (position wander), wind, camera effects, the camera's config
    and the READY line's class."""

    start_ned: tuple[float, float, float]
    vehicle: Any
    wind: Any
    effects: Any
    camera: Any
    ready_info: type
    link: tuple[float, float] = (0.0, 0.0)  # the radio's one-way delay and jitter (rephoto.sim.radio)


def firmware_config(config: Any, parts: WorldParts, origin: LocalOrigin, indoor: bool) -> FirmwareConfig:
    """The FirmwareConfig of a ServeConfig: home at its start position (the NED origin is the site's)."""
    lat, lon = origin.latlon_e7(parts.start_ned)
    params = site_params(indoor, parts.wind, config.vehicle.gcs_failsafe, config.vehicle.gcs_failsafe_timeout_s)
    instance = free_instance() if config.instance is None else config.instance
    return FirmwareConfig(binary=config.sitl, instance=instance, sysid=config.autopilot.system_id,
                          home_lat_deg=lat / 1e7, home_lon_deg=lon / 1e7,
                          home_alt_m=origin.alt_m - parts.start_ned[2], home_yaw=config.start_yaw,
                          speedup=WARM_SPEEDUP_VISION if indoor else WARM_SPEEDUP, params=params, udp_port=0,
                          die_with_parent=True)  # started by serve's main thread


def serve_firmware(config: Any, parts: WorldParts, stop_event: threading.Event,
                   on_ready: Callable[[Any], None] | None = None) -> Any:
    """Run the firmware, the companion, the camera and the truth channel until ``stop_event``."""
    from rephoto.sim.sites import get_site

    if config.lockstep:
        raise ConfigError("--lockstep: the firmware keeps its own clock (use --speedup)")
    site = get_site(config.site)
    ap = config.autopilot
    origin = LocalOrigin(ap.home_lat_deg, ap.home_lon_deg, ap.home_alt_m)
    with Firmware.start(firmware_config(config, parts, origin, site.indoor)) as fw:
        companion = Companion(CompanionConfig(
            url=fw.url, system_id=ap.system_id, origin=origin, vision=site.indoor,
            wander_std_m=parts.vehicle.nav_drift_m, wander_tau_s=parts.vehicle.nav_drift_tau_s,
            wander_vertical_m=(0.3 * parts.vehicle.nav_drift_m if parts.vehicle.nav_drift_vertical_m is None
                               else parts.vehicle.nav_drift_vertical_m),
            wander_order=parts.vehicle.nav_drift_order, gnss_wander=not site.indoor, seed=config.seed,
            wander_fast=(parts.vehicle.nav_fast_m, parts.vehicle.nav_fast_vertical_m, parts.vehicle.nav_fast_tau_s),
            camera=ap))
        camera = truth = None
        radio = contextlib.ExitStack()
        try:
            companion.start()
            camera = _start_camera(config, parts, companion)
            companion.host.camera = camera
            companion.wait_ekf(WARM_TIMEOUT_S)
            if site.indoor:
                companion.set_home_here()
            speedup = min(config.speedup or 1.0, MAX_SPEEDUP)
            if speedup < (config.speedup or 1.0):
                logger.info("firmware vehicle: speedup %g capped at %g (see rephoto.sim.firmware_vehicle)",
                            config.speedup, MAX_SPEEDUP)
            companion.set_speedup(speedup)
            truth = _start_truth(config, companion, camera)
            gcs = f"tcp:127.0.0.1:{fw.config.tcp_port + GCS_PORT_OFFSET}"
            gcs = radio.enter_context(radio_link(gcs, *parts.link, seed=config.seed))
            info = parts.ready_info(mavlink=gcs, connect=gcs, camera=camera.url if camera else "",
                                    stream=camera.stream_url if camera else "", truth=truth.url if truth else "")
            logger.info("firmware vehicle ready (%s): %s", fw.version, info.line())
            if on_ready is not None:
                on_ready(info)
            while not stop_event.wait(0.5):
                if not fw.running:
                    raise ConfigError(f"the firmware exited: {fw.log_tail()}")
            return info
        finally:
            radio.close()
            for part in (truth, camera):
                if part is not None:
                    part.stop()
            companion.stop()


def _start_camera(config: Any, parts: WorldParts, companion: Companion) -> Any:
    if not config.camera:
        return None
    from rephoto.sim.camera_effects import camera_motion
    from rephoto.sim.camera_service import CameraService

    companion.wait_state(20.0)
    camera = CameraService(parts.camera, lambda: companion.snapshot().camera_pose(), effects=parts.effects,
                           motion_fn=lambda: camera_motion(companion.snapshot()))
    camera.start()
    return camera


def _start_truth(config: Any, companion: Companion, camera: Any) -> Any:
    if not config.truth:
        return None
    from rephoto.sim.truth import TruthServer

    def still(index: int) -> Any:
        t = camera.truth_for_still(index)
        return t.pose, t.intrinsics

    truth = TruthServer(companion.snapshot, port=config.truth_port, still_fn=still if camera is not None else None,
                        reseed_fn=companion.reseed)
    truth.start()
    return truth


__all__ = ["WorldParts", "firmware_config", "serve_firmware", "site_params"]
