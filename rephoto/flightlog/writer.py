"""FlightLog: one MCAP file per target, in Foxglove's well-known protobuf schemas plus JSON channels.

Every write goes through one lock (the MCAP writer is not thread-safe: the telemetry recorder and the
MAVLink listener write from their own threads). Timestamps are wall-clock nanoseconds (default: now).

Frames: ``map`` is the SfM map of the localizations (shown in ENU axes), ``world`` the vehicle's local
ENU (its local NED origin), ``base_link`` the vehicle body (FLU), ``camera`` the camera (optical axes).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.flightlog.schema import (
    COMMAND,
    EKPA,
    IMAGE_QUALITY,
    LOCALIZATION,
    LOOK,
    OUTCOME,
    JsonKind,
    encode_json,
    frame_transform,
    pose_in_frame,
    small_jpeg,
    timestamp,
)

logger = logging.getLogger(__name__)

LOG_LEVEL = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}


# ---- the writer -------------------------------------------------------------------------------------


class FlightLog:
    """Write one MCAP file; a context manager. Thread-safe; writes after ``close`` are dropped."""

    def __init__(self, path: str | Path, *, chunk_size: int = 256 * 1024) -> None:
        """``chunk_size``: bytes per compressed chunk; a crash loses at most the chunk being filled."""
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_suffix(self.path.suffix + ".part")
        self._file = open(self._tmp, "wb")  # noqa: SIM115 - closed in close()
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            self._writer.start(profile="", library="rephoto")
        except BaseException:
            self._file.close()
            raise
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._closed = False
        self._failed = False  # a write failed (disk full): the log stopped there

    # -- channels and the one write path --

    def _write(self, topic: str, register: Callable[[], int], data: bytes, t_ns: int | None) -> int:
        t = time.time_ns() if t_ns is None else int(t_ns)
        with self._lock:
            if self._closed:
                return t
            try:
                cid = self._channels.get(topic)
                if cid is None:
                    cid = self._channels[topic] = register()
                self._writer.add_message(cid, log_time=t, data=data, publish_time=t)
            except OSError as e:  # a full disk ends the log, never the flight
                self._give_up(e)
        return t

    def _give_up(self, e: OSError) -> None:
        """Stop logging after a write failed (the ``.part`` file keeps what was written before)."""
        logger.warning("flight log %s: %s; logging stops, the flight goes on", self.path, e)
        self._closed = True
        self._failed = True
        with contextlib.suppress(OSError):
            self._file.close()

    def _schema_id(self, name: str, register: Callable[[], int]) -> int:
        if name not in self._schemas:
            self._schemas[name] = register()
        return self._schemas[name]

    def proto(self, topic: str, msg: Any, t_ns: int | None = None) -> int:
        """Write a protobuf message (a foxglove schema) on ``topic``; returns its time (ns)."""
        from mcap_protobuf.schema import register_schema

        def channel() -> int:
            sid = self._schema_id(msg.DESCRIPTOR.full_name, lambda: register_schema(self._writer, type(msg)))
            return self._writer.register_channel(topic, "protobuf", sid)

        return self._write(topic, channel, msg.SerializeToString(), t_ns)

    def json(self, topic: str, kind: JsonKind, payload: dict[str, Any], t_ns: int | None = None) -> int:
        """Write ``payload`` (one ``kind``) on ``topic``; returns its time (ns)."""

        def channel() -> int:
            sid = self._schema_id(kind.name, lambda: self._writer.register_schema(
                kind.name, "jsonschema", json.dumps(kind.schema).encode()))
            return self._writer.register_channel(topic, "json", sid)

        return self._write(topic, channel, encode_json(payload), t_ns)

    # -- camera and localization --

    def image(self, jpeg: bytes, t_ns: int | None = None, topic: str = "/camera/image") -> int:
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

        t = time.time_ns() if t_ns is None else int(t_ns)
        msg = CompressedImage(timestamp=timestamp(t), frame_id="camera", data=jpeg, format="jpeg")
        return self.proto(topic, msg, t)

    def image_rgb(self, rgb: np.ndarray, t_ns: int | None = None, quality: int = IMAGE_QUALITY,
                  topic: str = "/camera/image") -> int:
        """A frame, downscaled to at most 640 px wide; returns its time (ns)."""
        return self.image(small_jpeg(rgb, quality=quality), t_ns, topic)

    def pose(self, pose: geometry.Pose, *, truth: bool = False, t_ns: int | None = None) -> int:
        """A camera's map pose (world→camera) on /pose/estimated (and /tf map→camera), or /pose/true."""
        t = time.time_ns() if t_ns is None else int(t_ns)
        pos, q = geometry.enu_pose_of_camera(pose)
        self.proto("/pose/true" if truth else "/pose/estimated", pose_in_frame(pos, q, "map", t), t)
        if not truth:
            self.proto("/tf", frame_transform(pos, q, "map", "camera", t), t)
        return t

    def localization(self, stage: str, result: Any | None, *, error: str | None = None, localize_s: float = math.nan,
                     t_ns: int | None = None) -> int:
        """One localization: its pose (when it succeeded) and a /localization record."""
        t = time.time_ns() if t_ns is None else int(t_ns)
        pose = getattr(result, "pose", None)
        if pose is not None:
            self.pose(pose, t_ns=t)
        inliers = getattr(result, "num_inliers", None)
        self.json("/localization", LOCALIZATION, {
            "stage": stage, "success": pose is not None, "inliers": None if inliers is None else int(inliers),
            "confidence": float(getattr(result, "confidence", math.nan)),
            "position_map": None if pose is None else pose.center, "error": error, "localize_s": localize_s,
        }, t)
        return t

    def logged_localizer(self, localizer: Any, stage: str) -> LoggedLocalizer:
        """``localizer`` with every ``localize`` call (frame, pose or failure) written here."""
        return LoggedLocalizer(localizer, self, stage)

    # -- Stage 2 --

    def look(self, *, iteration: int, stage: str, e_kpa: float, key_flows: int, decision: str | None,
             frame: int | None = None, t_ns: int | None = None) -> int:
        """One evaluated frame on /stage2/look (log its image at the same ``t_ns``)."""
        payload = {"iteration": int(iteration), "frame": -1 if frame is None else int(frame), "stage": stage,
                   "e_kpa": float(e_kpa), "key_flows": int(key_flows), "decision": decision}
        return self.json("/stage2/look", LOOK, payload, t_ns)

    def command(self, kind: str, t_ns: int | None = None, **fields: Any) -> int:
        return self.json("/command", COMMAND, {"kind": kind, **fields}, t_ns)

    def e_kpa(self, value: float, iteration: int, stage: str, t_ns: int | None = None) -> int:
        return self.json("/e_kpa", EKPA, {"e_kpa": float(value), "iteration": int(iteration), "stage": stage}, t_ns)

    # -- messages for people --

    def log(self, message: str, level: str = "info", name: str = "rephoto", t_ns: int | None = None) -> int:
        """A foxglove.Log on /log (``level``: debug | info | warning | error | fatal)."""
        from foxglove_schemas_protobuf.Log_pb2 import Log

        t = time.time_ns() if t_ns is None else int(t_ns)
        return self.proto("/log", Log(timestamp=timestamp(t), level=LOG_LEVEL.get(level, 2), message=message,
                                      name=name), t)

    def outcome(self, payload: dict[str, Any], level: str, t_ns: int | None = None) -> int:
        """How the target went: a Log at ``level`` and a /rephoto/outcome record (schema ``OUTCOME``)."""
        t = time.time_ns() if t_ns is None else int(t_ns)
        verdict = "success" if payload["success"] else "failed"
        self.log(f"{payload['target_id']}: {verdict}: {payload['reason']}", level=level, name="rephotograph", t_ns=t)
        return self.json("/rephoto/outcome", OUTCOME, payload, t)

    # -- the vehicle --

    def mavlink(self, direction: str, msg: Any) -> None:
        """A MAVLink message the link sent (``"tx"``) or received (``"rx"``); the kinds worth replaying only
        (setpoints, commands, ACKs, parameters, gimbal commands; STATUSTEXT as a Log). Never raises."""
        from rephoto.flightlog.mavlink import record_mavlink

        record_mavlink(self, direction, msg)

    @contextmanager
    def recording(self, drone: Any, hz: float = 5.0, **kw: Any) -> Iterator[Any]:
        """Sample ``drone.telemetry()`` at ``hz`` in a background thread and record its MAVLink traffic
        while the block runs; stops and joins on exit. Never raises into the flight."""
        from rephoto.flightlog.vehicle import RecorderConfig, TelemetryRecorder

        rec = TelemetryRecorder(self, drone, RecorderConfig(hz=hz, **kw))
        rec.start()
        try:
            yield rec
        finally:
            rec.stop()

    # -- the file --

    def close(self) -> None:
        """Finish the file and move it into place (a crash leaves only the ``.part`` file)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
                self._file.close()
                self._tmp.replace(self.path)
            except OSError as e:
                self._give_up(e)

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class LoggedLocalizer:
    """A localizer whose ``localize`` calls are logged (frame on /localization/image, pose, record); the
    rest of it passes through. Results and errors are those of the wrapped localizer."""

    def __init__(self, localizer: Any, log: FlightLog, stage: str) -> None:
        self._localizer, self._log, self._stage = localizer, log, stage

    def __getattr__(self, name: str) -> Any:
        return getattr(self._localizer, name)

    def localize(self, rgb: np.ndarray, K: Any) -> Any:
        from rephoto.errors import RephotoError

        t = self._log.image_rgb(rgb, topic="/localization/image")
        t0 = time.perf_counter()
        try:
            result = self._localizer.localize(rgb, K)
        except RephotoError as e:  # LocalizationFailed, and anything else it raises, recorded then re-raised
            self._log.localization(self._stage, None, error=f"{type(e).__name__}: {e}",
                                   localize_s=time.perf_counter() - t0, t_ns=t)
            raise
        self._log.localization(self._stage, result, localize_s=time.perf_counter() - t0, t_ns=t)
        return result
