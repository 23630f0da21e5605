"""Ground-truth channel of the simulator: for scoring and benchmark code only, never the pipeline.

A tiny HTTP JSON server on its own loopback port (``--truth-port``):

- ``GET /state``: the true vehicle state (position, velocity, attitude, gimbal, mode, battery, ...),
  the flight controller's estimate beside it, and the true camera pose;
- ``GET /camera_pose``: ``{"R": 3×3, "t": 3}`` world-to-camera (OpenCV axes, NED world);
- ``GET /still/<index>``: pose and intrinsics a camera still was rendered with (when a camera runs);
- ``POST /teleport`` ``{"position_ned": [n, e, d], "yaw": rad, "gimbal_pitch": rad}``: simulator
  control for benchmarks (start a trial at a given pose). The vehicle is put there at rest and
  holds; teleport an armed, flying vehicle (a disarmed one in the air falls, as it would).
- ``POST /reseed`` ``{"seed": int}``: simulator control for benchmarks (each trial its own noise: the
  vehicle's noise streams and its estimate's wander drawn anew from ``seed``).

:class:`TruthClient` reads it.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import urllib.error
import urllib.request
from collections.abc import Callable
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler
from typing import Any

import numpy as np

from rephoto.errors import ConfigError, LinkError, RephotoError
from rephoto.geometry import Intrinsics, Pose
from rephoto.sim.http_server import SimHttpServer
from rephoto.sim.vehicle import VehicleState

logger = logging.getLogger(__name__)


class TruthHttpServer(SimHttpServer):
    what = "truth server"


_STILL_RE = re.compile(r"^/still/(\d+)$")


def state_to_json(s: VehicleState) -> dict[str, Any]:
    """A JSON-ready dict of a vehicle state plus its camera pose."""
    pose = s.camera_pose()
    return {
        "time_s": float(s.time_s),
        "position_ned": s.position_ned.tolist(),
        "velocity_ned": s.velocity_ned.tolist(),
        "est_position_ned": s.est_position_ned.tolist(),
        "roll": float(s.roll),
        "pitch": float(s.pitch),
        "yaw": float(s.yaw),
        "est_yaw": float(s.est_yaw),
        "gimbal_pitch": float(s.gimbal_pitch),
        "armed": bool(s.armed),
        "mode": str(s.mode),
        "landed": bool(s.landed),
        "battery_remaining_pct": float(s.battery_remaining_pct),
        "failsafe": str(s.failsafe),
        "camera_pose": pose_to_json(pose),
    }


def pose_to_json(pose: Pose) -> dict[str, list[Any]]:
    return {"R": pose.R.tolist(), "t": pose.t.tolist()}


def pose_from_json(d: dict[str, Any]) -> Pose:
    return Pose(np.asarray(d["R"], dtype=float), np.asarray(d["t"], dtype=float))


class TruthServer:
    """Serves ``state_fn()`` (thread-safe, cheap) over HTTP on ``host:port`` (0: a free port)."""

    def __init__(
        self,
        state_fn: Callable[[], VehicleState],
        host: str = "127.0.0.1",
        port: int = 0,
        teleport_fn: Callable[[np.ndarray, float | None, float | None], None] | None = None,
        still_fn: Callable[[int], tuple[Pose, Intrinsics]] | None = None,
        reseed_fn: Callable[[int], None] | None = None,
    ) -> None:
        self._state_fn = state_fn
        self._reseed_fn = reseed_fn
        self._teleport_fn = teleport_fn
        self._still_fn = still_fn
        self._host, self._port = host, port
        self._server: SimHttpServer | None = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        if self._server is None:
            raise LinkError("truth server: not started")
        host, port = self._server.server_address[:2]
        return f"http://{host}:{port}"

    def start(self) -> None:
        try:
            self._server = TruthHttpServer((self._host, self._port), _make_handler(self))
        except OSError as e:
            raise LinkError(f"truth server: cannot listen on {self._host}:{self._port}: {e}") from e
        self._thread = threading.Thread(
            target=self._server.serve_forever, kwargs={"poll_interval": 0.1}, name="truth-http", daemon=True
        )
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
        if self._thread is not None:
            self._thread.join(timeout_s)
        self._server = None
        self._thread = None

    def _get(self, path: str) -> dict[str, Any]:
        if path == "/state":
            return state_to_json(self._state_fn())
        if path == "/camera_pose":
            return pose_to_json(self._state_fn().camera_pose())
        m = _STILL_RE.match(path)
        if m and self._still_fn is not None:
            pose, K = self._still_fn(int(m.group(1)))
            return {"index": int(m.group(1)), "pose": pose_to_json(pose),
                    "intrinsics": [K.fx, K.fy, K.cx, K.cy, K.width, K.height]}
        raise KeyError(path)

    def _post(self, path: str, body: dict[str, Any]) -> dict[str, Any]:
        if path == "/teleport" and self._teleport_fn is not None:
            p = np.asarray(body["position_ned"], dtype=float).reshape(3)
            yaw = body.get("yaw")
            pitch = body.get("gimbal_pitch")
            self._teleport_fn(p, None if yaw is None else float(yaw), None if pitch is None else float(pitch))
            return state_to_json(self._state_fn())
        if path == "/reseed" and self._reseed_fn is not None:
            seed = body["seed"]
            if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
                raise ValueError(f"reseed: seed must be an integer ≥ 0, got {seed!r}")
            self._reseed_fn(seed)
            return {"seed": seed}
        raise KeyError(path)


def _make_handler(server: TruthServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, format: str, *args: object) -> None:
            logger.debug("truth http: " + format, *args)

        def _reply(self, status: HTTPStatus, obj: dict[str, Any]) -> None:
            body = json.dumps(obj).encode()
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:
            try:
                self._reply(HTTPStatus.OK, server._get(self.path))
            except KeyError:
                self._reply(HTTPStatus.NOT_FOUND, {"error": f"no {self.path}"})
            except RephotoError as e:
                self._reply(HTTPStatus.BAD_REQUEST, {"error": str(e)})
            except Exception as e:  # a bug here must not kill the vehicle process: answer 500
                logger.exception("truth GET %s failed", self.path)
                self._reply(HTTPStatus.INTERNAL_SERVER_ERROR, {"error": repr(e)})

        def do_POST(self) -> None:
            try:
                n = min(int(self.headers.get("Content-Length", "0")), 1 << 16)
                body = json.loads(self.rfile.read(n) or b"{}")
                self._reply(HTTPStatus.OK, server._post(self.path, body))
            except KeyError as e:
                self._reply(HTTPStatus.NOT_FOUND, {"error": f"no {self.path} or missing {e}"})
            except (ValueError, TypeError, RephotoError) as e:
                self._reply(HTTPStatus.BAD_REQUEST, {"error": str(e)})

    return Handler


class TruthClient:
    """Reads the ground-truth channel at ``url`` (e.g. ``http://127.0.0.1:8555``)."""

    def __init__(self, url: str, timeout_s: float = 3.0) -> None:
        if not url.startswith("http://"):
            raise ConfigError(f"truth URL must be http://HOST:PORT, got {url!r}")
        self.url = url.rstrip("/")
        self.timeout_s = timeout_s

    def _call(self, path: str, body: dict[str, Any] | None = None) -> dict[str, Any]:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path, data=data, headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as r:
                return json.loads(r.read())
        except urllib.error.HTTPError as e:
            raise LinkError(f"truth channel {self.url}{path}: HTTP {e.code} {e.read()[:200]!r}") from e
        except (urllib.error.URLError, OSError, ValueError) as e:
            raise LinkError(f"truth channel {self.url}{path} did not answer: {e}") from e

    def state(self) -> dict[str, Any]:
        """The true state as a dict (see ``state_to_json``); arrays as lists."""
        return self._call("/state")

    def camera_pose(self) -> Pose:
        """True world-to-camera pose now."""
        return pose_from_json(self._call("/camera_pose"))

    def still_truth(self, index: int) -> tuple[Pose, Intrinsics]:
        """Pose and intrinsics that camera still ``index`` was rendered with."""
        d = self._call(f"/still/{int(index)}")
        fx, fy, cx, cy, w, h = d["intrinsics"]
        return pose_from_json(d["pose"]), Intrinsics(fx, fy, cx, cy, int(w), int(h))

    def teleport(self, position_ned: np.ndarray, yaw: float | None = None,
                 gimbal_pitch: float | None = None) -> dict[str, Any]:
        """Put the vehicle at ``position_ned`` (shape (3,)) at rest; returns the new state."""
        body: dict[str, Any] = {"position_ned": np.asarray(position_ned, dtype=float).reshape(3).tolist()}
        if yaw is not None:
            body["yaw"] = float(yaw)
        if gimbal_pitch is not None:
            body["gimbal_pitch"] = float(gimbal_pitch)
        return self._call("/teleport", body)

    def reseed(self, seed: int) -> None:
        """A fresh noise stream for the next trial (``POST /reseed``); LinkError where the vehicle has none."""
        self._call("/reseed", {"seed": int(seed)})
