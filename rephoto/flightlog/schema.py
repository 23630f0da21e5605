"""The flight log's schemas and message helpers: the JSON channels' kinds (``JsonKind``, their draft
2020-12 schemas), JSON cleaning, and the Foxglove protobuf messages (timestamps, poses, frame transforms)
with the JPEG of a camera frame. The writer and the recorders (``vehicle``, ``mavlink``) share them."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

IMAGE_MAX_WIDTH = 640
IMAGE_QUALITY = 80


# ---- JSON channels ----------------------------------------------------------------------------------

NUMBER = {"type": ["number", "null"]}  # null: NaN or unknown
INTEGER = {"type": "integer"}
STRING = {"type": "string"}
VEC3 = {"type": ["array", "null"], "items": {"type": ["number", "null"]}, "minItems": 3, "maxItems": 3}


def json_object(title: str, properties: dict[str, Any], required: list[str] | None = None, *,
                description: str = "", extra: bool = False) -> dict[str, Any]:
    """A draft 2020-12 JSON Schema of one object (``required``: all properties unless given)."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "description": description,
        "type": "object", "properties": properties,
        "required": list(properties) if required is None else required, "additionalProperties": extra,
    }


@dataclass(frozen=True)
class JsonKind:
    """One kind of JSON message: its MCAP schema name and JSON Schema."""

    name: str
    schema: dict[str, Any]


def clean_json(x: Any) -> Any:
    """``x`` as plain JSON: numpy to Python, NaN and ±inf to null, tuples to lists, bytes to int lists."""
    if isinstance(x, dict):
        return {str(k): clean_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple | np.ndarray):
        return [clean_json(v) for v in (x.tolist() if isinstance(x, np.ndarray) else x)]
    if isinstance(x, bytes | bytearray):
        return list(x)
    if isinstance(x, bool | np.bool_):
        return bool(x)
    if isinstance(x, int | np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    return x


def encode_json(payload: dict[str, Any]) -> bytes:
    return json.dumps(clean_json(payload), allow_nan=False, separators=(",", ":")).encode()


COMMAND = JsonKind("rephoto.Command", json_object("Command", {
    "kind": STRING,
    "v_body": VEC3, "position_ned": VEC3, "yaw": NUMBER, "yaw_rate": NUMBER, "hold_s": NUMBER, "e_kpa": NUMBER,
}, ["kind"], description="A setpoint or step Stage 2 decided on (what the link sent is on /mavlink/tx)",
    extra=True))
EKPA = JsonKind("rephoto.Ekpa", json_object("E_kpa", {
    "e_kpa": {"type": "number"}, "iteration": INTEGER, "stage": STRING,
}, description="E_kpa (px) of a look, a capture frame or the final photo"))
LOOK = JsonKind("rephoto.Stage2Look", json_object("Stage 2 look", {
    "iteration": INTEGER, "frame": INTEGER,
    "stage": {"enum": ["stage2", "capture", "still"]},
    "e_kpa": NUMBER, "key_flows": {"type": "integer", "minimum": 0},
    "decision": {"type": ["string", "null"]},
}, description="One evaluated frame (its image is on /camera/image at the same time): E_kpa (px), key "
               "flows, and what the loop decided"))
LOCALIZATION = JsonKind("rephoto.Localization", json_object("Localization", {
    "stage": STRING, "success": {"type": "boolean"},
    "inliers": {"type": ["integer", "null"]}, "confidence": NUMBER, "position_map": VEC3,
    "error": {"type": ["string", "null"]}, "localize_s": NUMBER,
}, description="One localization against the map (its pose is on /pose/estimated)"))
OUTCOME = JsonKind("rephoto.Outcome", json_object("Outcome", {
    "target_id": STRING, "success": {"type": "boolean"}, "reason": STRING, "iterations": INTEGER,
    "frames_evaluated": INTEGER, "e_kpa_stage1": NUMBER, "e_kpa_final": NUMBER, "controller": STRING,
    "safety_clamps": {"type": "object", "additionalProperties": {"type": "integer"}},
}, description="How the target went"))


# ---- protobuf helpers -------------------------------------------------------------------------------


def timestamp(t_ns: int) -> Any:
    from google.protobuf.timestamp_pb2 import Timestamp

    ts = Timestamp()
    ts.FromNanoseconds(int(t_ns))
    return ts


def set_pose(msg_pose: Any, position: np.ndarray, q_xyzw: np.ndarray) -> None:
    """Fill a foxglove.Pose (position, orientation) in place."""
    msg_pose.position.x, msg_pose.position.y, msg_pose.position.z = (float(v) for v in position)
    o = msg_pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in q_xyzw)


def pose_in_frame(position: np.ndarray, q_xyzw: np.ndarray, frame_id: str, t_ns: int) -> Any:
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

    msg = PoseInFrame(timestamp=timestamp(t_ns), frame_id=frame_id)
    set_pose(msg.pose, position, q_xyzw)
    return msg


def frame_transform(position: np.ndarray, q_xyzw: np.ndarray, parent: str, child: str, t_ns: int) -> Any:
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    tf = FrameTransform(timestamp=timestamp(t_ns), parent_frame_id=parent, child_frame_id=child)
    tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in position)
    tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = (float(v) for v in q_xyzw)
    return tf


def small_jpeg(rgb: np.ndarray, max_width: int = IMAGE_MAX_WIDTH, quality: int = IMAGE_QUALITY) -> bytes:
    """uint8 RGB H×W×3 as a JPEG at most ``max_width`` wide."""
    import cv2

    h, w = rgb.shape[:2]
    if w > max_width:
        rgb = cv2.resize(rgb, (max_width, max(1, round(h * max_width / w))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok, "cv2.imencode failed on a uint8 RGB image"
    return buf.tobytes()
