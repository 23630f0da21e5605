"""Flight logs as MCAP with Foxglove's well-known schemas, so Foxglove opens them as they are.

Topics:
- ``/camera/image``  foxglove.CompressedImage: every frame Stage 2 evaluated (≤ 640 px wide JPEG)
- ``/stage2/look``  JSON: each evaluated frame's iteration, E_kpa, key-flow count, stage and decision
- ``/localization/image``, ``/localization``  each localization's frame and result (Stage 1, rotate steps)
- ``/pose/estimated``  foxglove.PoseInFrame: the camera's map pose from each localization (``map``)
- ``/pose/true``  foxglove.PoseInFrame (simulator only: ground truth, for scoring)
- ``/vehicle/pose``, ``/vehicle/state``  the telemetry at its own rate (``FlightLog.recording``)
- ``/vehicle/fix``  foxglove.LocationFix from GLOBAL_POSITION_INT
- ``/tf``  foxglove.FrameTransform: ``map`` → ``camera`` (localized), ``world`` → ``base_link`` (telemetry)
- ``/mavlink/tx``, ``/mavlink/rx``  JSON: setpoints, commands, ACKs, parameter echoes, gimbal commands
- ``/log``  foxglove.Log: STATUSTEXT, mode changes, failsafes, aborts, the outcome
- ``/command``  JSON: each step Stage 2 decided on; ``/e_kpa`` JSON: E_kpa per look, plottable
- ``/rephoto/outcome``  JSON: how the target went

Each JSON channel carries its own draft 2020-12 JSON Schema.
"""

from rephoto.flightlog.schema import JsonKind
from rephoto.flightlog.summary import format_summary, summarize
from rephoto.flightlog.writer import FlightLog, LoggedLocalizer

__all__ = ["FlightLog", "JsonKind", "LoggedLocalizer", "format_summary", "summarize"]
