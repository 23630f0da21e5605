"""Edit MAVLink packets in flight (a ``UdpProxy`` rewrite hook): camera URLs and the vehicle's clock.

``MavRewriter(urls={"http://127.0.0.1:8554": "http://127.0.0.1:9000"})`` points the camera URLs the
vehicle announces (CAMERA_IMAGE_CAPTURED.file_url, VIDEO_STREAM_INFORMATION.uri,
CAMERA_INFORMATION.cam_definition_uri) at a camera proxy. ``clock_offset_s(t)`` (seconds since the
rewriter started -> seconds) shifts every ``time_boot_ms`` and ``time_unix_usec`` the vehicle sends:
its clock, as the ground station sees it, jumps forward or back. Only edited messages are packed
again (same sequence number, system and component); everything else passes byte for byte.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from rephoto.drone import link

logger = logging.getLogger(__name__)

URL_FIELDS = {"CAMERA_IMAGE_CAPTURED": "file_url", "VIDEO_STREAM_INFORMATION": "uri",
              "CAMERA_INFORMATION": "cam_definition_uri"}


def _set_text(msg: Any, name: str, value: str) -> None:
    """Set a char[] field of a decoded message so that ``pack`` sends the new text."""
    setattr(msg, name, value)
    if hasattr(msg, f"_{name}_raw"):
        setattr(msg, f"_{name}_raw", value.encode())


class MavRewriter:
    """Callable ``(direction, datagram) -> datagram``; edits only the "down" (vehicle -> GCS) direction."""

    def __init__(self, urls: dict[str, str] | None = None,
                 clock_offset_s: Callable[[float], float] | None = None) -> None:
        self.urls = dict(urls or {})
        self.clock_offset_s = clock_offset_s
        self._d = link.mavlink_dialect()
        self._parser = self._d.MAVLink(None, srcSystem=0, srcComponent=0)
        self._parser.robust_parsing = True
        self._t0 = time.monotonic()
        self.edited = 0
        self.offsets_seen: set[float] = set()

    def __call__(self, direction: str, data: bytes) -> bytes:
        if direction != "down":
            return data
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception as e:  # pymavlink raises many kinds on garbage: pass the bytes on untouched
            logger.debug("rewrite: unparsable packet (%s)", e)
            return data
        if len(msgs) != 1 or msgs[0].get_type() in ("BAD_DATA",) or msgs[0].get_type().startswith("UNKNOWN"):
            return data
        msg = msgs[0]
        if not self._edit(msg):
            return data
        enc = self._d.MAVLink(None, srcSystem=msg.get_srcSystem(), srcComponent=msg.get_srcComponent())
        enc.seq = msg.get_seq()
        self.edited += 1
        return bytes(msg.pack(enc))

    def _edit(self, msg: Any) -> bool:
        changed = False
        name = URL_FIELDS.get(msg.get_type())
        if name is not None and self.urls:
            text = link.text_field(getattr(msg, name))
            for old, new in self.urls.items():
                if text.startswith(old):
                    _set_text(msg, name, new + text[len(old):])
                    changed = True
                    break
        if self.clock_offset_s is not None:
            off = float(self.clock_offset_s(time.monotonic() - self._t0))
            if off:
                self.offsets_seen.add(off)
                if hasattr(msg, "time_boot_ms"):
                    msg.time_boot_ms = max(0, int(msg.time_boot_ms + off * 1000)) & 0xFFFFFFFF
                    changed = True
                if hasattr(msg, "time_unix_usec") and msg.time_unix_usec:
                    msg.time_unix_usec = max(0, int(msg.time_unix_usec + off * 1e6))
                    changed = True
        return changed


__all__ = ["URL_FIELDS", "MavRewriter"]
