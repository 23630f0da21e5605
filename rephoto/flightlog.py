"""Flight logs as MCAP with Foxglove's well-known schemas, so Foxglove opens them as they are.

Topics:
- ``/camera/image``  foxglove.CompressedImage (JPEG frames, frame ``camera``)
- ``/pose/estimated``  foxglove.PoseInFrame (camera pose from localization, frame ``world`` ENU)
- ``/pose/true``  foxglove.PoseInFrame (simulator only: ground truth, for scoring)
- ``/tf``  foxglove.FrameTransform (``world`` → ``camera``, estimated)
- ``/log``  foxglove.Log
- ``/command``  JSON: each setpoint or command sent to the vehicle
- ``/e_kpa``  JSON: ``{"e_kpa": px, "iteration": n, "stage": ...}``, plottable in Foxglove
"""

from __future__ import annotations

import json
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from rephoto import geometry
from rephoto.errors import InputFileError

_LOG_LEVEL = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}


def _ts(t_ns: int):
    from google.protobuf.timestamp_pb2 import Timestamp

    ts = Timestamp()
    ts.FromNanoseconds(int(t_ns))
    return ts


def _pose_msg(pose: geometry.Pose, t_ns: int):
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

    pos, q = geometry.enu_pose_of_camera(pose)
    msg = PoseInFrame(timestamp=_ts(t_ns), frame_id="world")
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in pos)
    msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z, msg.pose.orientation.w = (
        float(v) for v in q
    )
    return msg


class FlightLog:
    """Write one MCAP file; a context manager. Timestamps are nanoseconds (default: now)."""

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
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._closed = False

    # -- channels --

    def _proto_channel(self, topic: str, msg_type: type) -> int:
        if topic not in self._channels:
            from mcap_protobuf.schema import register_schema

            name = msg_type.DESCRIPTOR.full_name
            if name not in self._schemas:
                self._schemas[name] = register_schema(self._writer, msg_type)
            self._channels[topic] = self._writer.register_channel(topic, "protobuf", self._schemas[name])
        return self._channels[topic]

    def _json_channel(self, topic: str, schema_name: str) -> int:
        if topic not in self._channels:
            sid = self._writer.register_schema(schema_name, "jsonschema", b'{"type": "object"}')
            self._channels[topic] = self._writer.register_channel(topic, "json", sid)
        return self._channels[topic]

    def _add(self, channel: int, data: bytes, t_ns: int | None) -> None:
        t = time.time_ns() if t_ns is None else int(t_ns)
        self._writer.add_message(channel, log_time=t, data=data, publish_time=t)

    # -- messages --

    def image(self, jpeg: bytes, t_ns: int | None = None) -> None:
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

        t = time.time_ns() if t_ns is None else t_ns
        msg = CompressedImage(timestamp=_ts(t), frame_id="camera", data=jpeg, format="jpeg")
        self._add(self._proto_channel("/camera/image", CompressedImage), msg.SerializeToString(), t)

    def image_rgb(self, rgb: np.ndarray, t_ns: int | None = None, quality: int = 85) -> None:
        import cv2

        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        assert ok
        self.image(buf.tobytes(), t_ns)

    def pose(self, pose: geometry.Pose, *, truth: bool = False, t_ns: int | None = None) -> None:
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
        from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

        t = time.time_ns() if t_ns is None else t_ns
        msg = _pose_msg(pose, t)
        topic = "/pose/true" if truth else "/pose/estimated"
        self._add(self._proto_channel(topic, PoseInFrame), msg.SerializeToString(), t)
        if not truth:
            tf = FrameTransform(timestamp=_ts(t), parent_frame_id="world", child_frame_id="camera")
            tf.translation.CopyFrom(msg.pose.position)
            tf.rotation.CopyFrom(msg.pose.orientation)
            self._add(self._proto_channel("/tf", FrameTransform), tf.SerializeToString(), t)

    def log(self, message: str, level: str = "info", name: str = "rephoto", t_ns: int | None = None) -> None:
        from foxglove_schemas_protobuf.Log_pb2 import Log

        t = time.time_ns() if t_ns is None else t_ns
        msg = Log(timestamp=_ts(t), level=_LOG_LEVEL.get(level, 2), message=message, name=name)
        self._add(self._proto_channel("/log", Log), msg.SerializeToString(), t)

    def command(self, kind: str, t_ns: int | None = None, **fields: Any) -> None:
        data = json.dumps({"kind": kind, **fields}, default=float).encode()
        self._add(self._json_channel("/command", "rephoto.Command"), data, t_ns)

    def e_kpa(self, value: float, iteration: int, stage: str, t_ns: int | None = None) -> None:
        data = json.dumps({"e_kpa": float(value), "iteration": int(iteration), "stage": stage}).encode()
        self._add(self._json_channel("/e_kpa", "rephoto.Ekpa"), data, t_ns)

    def close(self) -> None:
        """Finish the file and move it into place (a crash leaves only the ``.part`` file)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()
        self._tmp.replace(self.path)

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def summarize(path: str | Path) -> dict[str, Any]:
    """Topics, schemas, message counts and time span of an MCAP file.

    A file cut short (the ``.part`` a crashed flight leaves) is read up to where it ends, and
    ``truncated`` says so.
    """
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    path = Path(path)
    counts: Counter[str] = Counter()
    schemas: dict[str, str] = {}
    times: list[int] = []

    def read_stream(p: Path) -> None:
        """Record by record, for a file without its summary and footer."""
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        schema_names: dict[int, str] = {}
        topics: dict[int, str] = {}
        with open(p, "rb") as f:
            for r in StreamReader(f).records:
                if isinstance(r, Schema):
                    schema_names[r.id] = r.name
                elif isinstance(r, Channel):
                    topics[r.id] = r.topic
                    schemas[r.topic] = schema_names.get(r.schema_id, "")
                elif isinstance(r, Message) and r.channel_id in topics:
                    counts[topics[r.channel_id]] += 1
                    times.append(r.log_time)

    truncated = False
    try:
        with open(path, "rb") as f:
            for schema, channel, message in make_reader(f).iter_messages():
                counts[channel.topic] += 1
                schemas[channel.topic] = schema.name if schema else ""
                times.append(message.log_time)
    except (OSError, McapError, ValueError, EOFError) as e:
        if isinstance(e, FileNotFoundError | IsADirectoryError | PermissionError):
            raise InputFileError(f"cannot read MCAP {path}: {e}") from None
        counts.clear()
        schemas.clear()
        times.clear()
        try:
            read_stream(path)
        except (OSError, McapError, ValueError, EOFError) as e2:
            if not counts:
                raise InputFileError(f"cannot read MCAP {path}: {e2 or e}") from None
        truncated = True
    return {
        "file": str(path),
        "topics": {t: {"schema": schemas[t], "messages": n} for t, n in sorted(counts.items())},
        "duration_s": (max(times) - min(times)) / 1e9 if times else 0.0,
        "truncated": truncated,
    }
