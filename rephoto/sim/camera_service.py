"""The simulated drone camera as a network service: MJPEG over HTTP, H.264 over RTP, and stills.

The vehicle process runs one ``CameraService``. A single render thread owns the renderer (an EGL
context is bound to the thread that made it), renders at ``fps`` at the pose ``pose_fn`` reports (the
vehicle's true camera pose), passes each frame through the sensor model (``camera_model``) and
publishes it as JPEG. Stills are requested from any thread and rendered by that same thread.

HTTP endpoints (``camera_http``): ``/stream.mjpg`` (MJPEG), ``/snapshot.jpg``, ``/stills/<i>.jpg``, ``/info``.

With ``CameraConfig.rtp`` the same frames also go out as H.264 over RTP/UDP with RTCP sender reports
(``rephoto.sim.rtp_video``), what a companion camera on a real drone sends, and/or from an RTSP server
(``rephoto.sim.rtsp_server``, ``RtpConfig.rtsp``): each frame's RTP timestamp is its capture time on
the camera's clock, and it is sent once the frame's latency has passed, like the MJPEG part.
``video_streams()`` lists what VIDEO_STREAM_INFORMATION announces (RTP/UDP, then RTSP, then MJPEG).
``truth_for_rtp(ts)`` (ground truth, scoring only) gives the vehicle time a frame with RTP timestamp
``ts`` was captured at.

Ground truth for scoring goes through Python only: ``truth_for_still(i)`` gives the pose, intrinsics
(and depth, with the real renderer) a still was rendered with. Pipeline code must not call it.

Given a ``motion_fn`` (the camera's motion and the vehicle clock), frames are rendered at the motion
sampled at their trigger and carry its vehicle time. Camera effects
(``rephoto.sim.conditions.CameraEffects``) then blur each frame over the exposure and skew it by the
rolling shutter (``camera_effects``) before the sensor model's noise, and publish it, like a still's
completion, only once the vehicle clock has passed its capture time plus the latency. Stills may be
exposed with a lagging auto-exposure. Ideal effects give the same bytes as none.

With ``render_idle`` off (the default) video frames are rendered only while someone watches the
stream or waits for a snapshot; a software renderer would otherwise hold a CPU core. ``stats()``
reports frames rendered and the mean time of each step.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from http.server import ThreadingHTTPServer

import numpy as np

from rephoto.errors import CameraError, ConfigError, RenderError, RephotoError
from rephoto.geometry import Intrinsics, Pose
from rephoto.sim.camera_config import CameraConfig
from rephoto.sim.camera_delivery import Delivery
from rephoto.sim.camera_effects import CameraMotion, apply_motion_effects
from rephoto.sim.camera_frames import FrameStats, StillTruth, VideoFrame
from rephoto.sim.camera_http import BOUNDARY, CameraHttpServer, make_handler
from rephoto.sim.camera_model import CameraModel, encode_jpeg
from rephoto.sim.camera_sources import RendererSource, RenderFn, Source
from rephoto.sim.conditions import CameraEffects
from rephoto.sim.rtp_video import EncodedFrame, RtpVideoSender
from rephoto.sim.rtsp_server import RtspServer

__all__ = ["BOUNDARY", "ZOOM_RANGE", "CameraConfig", "CameraService", "RenderFn", "StillTruth", "VideoFrame"]

logger = logging.getLogger(__name__)

ZOOM_RANGE = (1.0, 4.0)
_STILL_EXPOSURE_ROUNDS = 4  # renders allowed to settle a still's exposure
_RTP_TRUTH_KEEP = 4096  # RTP timestamps remembered for truth_for_rtp


@dataclass
class _StillRequest:
    done: threading.Event = field(default_factory=threading.Event)
    index: int = -1
    error: BaseException | None = None


class CameraService:
    """Renders at the vehicle's pose and serves the frames over loopback HTTP.

    ``pose_fn()`` must be thread-safe and cheap: it is called from the render thread once a frame.
    ``render_fn(pose, K, frame_index) -> uint8 H×W×3 RGB`` replaces the real renderer (tests); it is
    also called only from the render thread. ``frame_index`` counts video frames from 0; still ``i``
    is rendered with ``frame_index = -1 - i``.

    ``motion_fn() -> CameraMotion`` (thread-safe and cheap: it is also polled as the vehicle clock)
    replaces ``pose_fn`` for rendering and stamps frames and stills with its vehicle time.
    ``effects`` (None or ideal: none) add motion blur, rolling shutter and latency, which need
    ``motion_fn``, and the stills' auto-exposure lag, which does not.
    """

    def __init__(
        self,
        config: CameraConfig,
        pose_fn: Callable[[], Pose],
        *,
        render_fn: RenderFn | None = None,
        effects: CameraEffects | None = None,
        motion_fn: Callable[[], CameraMotion] | None = None,
    ) -> None:
        self.config = config
        self._pose_fn = pose_fn
        self._render_fn_arg = render_fn
        self._effects = effects if effects is not None and not effects.ideal else None
        self._motion_fn = motion_fn
        self._ev100 = _scene_ev(config) if self._effects is not None and self._effects.f_number > 0 else math.nan
        self._delivery: Delivery | None = None
        self._still_delivery: Delivery | None = None  # stills, after their download (``still_link_mbps``)
        self._rtp: RtpVideoSender | None = None
        self._rtsp: RtspServer | None = None
        self._rtp_truth: dict[int, float] = {}  # RTP timestamp -> capture time (vehicle seconds)
        self._model = CameraModel(config.model)
        self._base_K = config.base_intrinsics
        self._zoom = 1.0
        self._lock = threading.Lock()
        self._frame_cond = threading.Condition(self._lock)
        self._latest: VideoFrame | None = None
        self._stills: dict[int, bytes] = {}
        self._truth: dict[int, StillTruth] = {}
        self._next_still = 0
        self._watchers = 0  # open stream connections and waiting snapshot requests
        self._stats = FrameStats()
        self._requests: queue.Queue[_StillRequest] = queue.Queue()
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._fatal: BaseException | None = None
        self._render_thread: threading.Thread | None = None
        self._http_thread: threading.Thread | None = None
        self._server: ThreadingHTTPServer | None = None

    # ---- public API ----------------------------------------------------------------------

    @property
    def url(self) -> str:
        if self._server is None:
            raise CameraError("camera service: not started, no URL yet")
        host, port = self._server.server_address[:2]
        return f"http://{host}:{port}"

    @property
    def stream_url(self) -> str:
        return self.url + "/stream.mjpg"

    @property
    def rtp_uri(self) -> str:
        """Where the H.264 RTP stream goes (``udp://HOST:PORT``), ``""`` when it is not pushed over UDP."""
        return self.config.rtp.destination if self.config.rtp is not None else ""

    @property
    def rtsp_url(self) -> str:
        """The RTSP server's URL (``rtsp://HOST:PORT/video``), ``""`` when there is none (or not started)."""
        return self._rtsp.url if self._rtsp is not None and self._server is not None else ""

    def video_streams(self) -> list[tuple[str, str]]:
        """(kind, URI) of each video stream, for VIDEO_STREAM_INFORMATION, first announced first:
        ``("rtpudp", udp://...)``, ``("rtsp", rtsp://...)``, then ``("mjpeg", http://.../stream.mjpg)``."""
        streams = [("rtpudp", self.rtp_uri)] if self.rtp_uri else []
        if self.rtsp_url:
            streams.append(("rtsp", self.rtsp_url))
        return [*streams, ("mjpeg", self.stream_url)]

    def camera_clock(self) -> float:
        """The camera's clock, seconds: the vehicle's with a ``motion_fn``, else ``time.monotonic()``."""
        return self._motion_fn().time_s if self._motion_fn is not None else time.monotonic()

    @property
    def intrinsics(self) -> Intrinsics:
        """Intrinsics at the current zoom."""
        with self._lock:
            return self._base_K.zoomed(self._zoom)

    @property
    def zoom(self) -> float:
        with self._lock:
            return self._zoom

    def set_zoom(self, factor: float) -> None:
        """Focal length multiplier, clamped to [1, 4]. Takes effect from the next frame."""
        if not np.isfinite(factor):
            raise ConfigError(f"zoom: must be a finite number, got {factor!r}")
        with self._lock:
            self._zoom = float(np.clip(factor, *ZOOM_RANGE))

    def start(self) -> None:
        """Bind the port, start the render thread, wait for its first frame, then serve HTTP.

        ConfigError for an unknown site, lighting or change; RenderError if the renderer fails or
        gives no frame within ``start_timeout_s``; CameraError if the port cannot be bound.
        """
        if self._render_thread is not None:
            return
        try:
            self._server = CameraHttpServer((self.config.host, self.config.port), make_handler(self))
        except OSError as e:
            raise CameraError(f"camera service: cannot listen on {self.config.host}:{self.config.port}: {e}") from e
        self._server.daemon_threads = True
        self._stop.clear()
        self._fatal = None
        if self._motion_fn is not None and self._effects is not None and self._effects.latency_s > 0:
            motion_fn = self._motion_fn
            self._delivery = Delivery(lambda: motion_fn().time_s, self._effects.latency_s,
                                      self._effects.latency_jitter_s, self.config.seed)
            self._delivery.start()
        if self._motion_fn is not None and self._effects is not None and self._effects.still_link_mbps > 0:
            motion_fn = self._motion_fn
            self._still_delivery = Delivery(lambda: motion_fn().time_s, self._effects.latency_s, 0.0, self.config.seed)
            self._still_delivery.start()
        if self.config.rtp is not None:
            self._rtp = RtpVideoSender(self.config.rtp, self.camera_clock, fps=self.config.fps, seed=self.config.seed)
            try:
                self._rtp.start()
                if self.config.rtp.rtsp:
                    self._rtsp = RtspServer(
                        self._rtp,
                        self.config.host,
                        self.config.rtp.rtsp_port,
                        fps=self.config.fps,
                        size=(self.config.width, self.config.height),
                    )
                    self._rtsp.start()
            except CameraError:
                self.stop()
                raise
        self._render_thread = threading.Thread(target=self._render_loop, name="camera-render", daemon=True)
        self._render_thread.start()
        if not self._ready.wait(self.config.start_timeout_s) or self._fatal is not None:
            fatal = self._fatal
            self.stop()
            if isinstance(fatal, RephotoError):  # e.g. ConfigError for an unknown site: keep its type
                raise fatal
            if fatal is not None:
                raise RenderError(f"camera renderer failed to start: {fatal}") from fatal
            raise RenderError(f"camera renderer gave no frame within {self.config.start_timeout_s} s")
        self._http_thread = threading.Thread(
            target=self._server.serve_forever, kwargs={"poll_interval": 0.1}, name="camera-http", daemon=True
        )
        self._http_thread.start()
        logger.info(
            "camera service at %s (%dx%d, %.1f fps)", self.url, self.config.width, self.config.height, self.config.fps
        )

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop serving and rendering; joins the threads (bounded) and frees the port."""
        self._stop.set()
        with self._frame_cond:
            self._frame_cond.notify_all()
        if self._server is not None:
            if self._http_thread is not None and self._http_thread.is_alive():
                self._server.shutdown()  # returns once serve_forever has left its loop
            self._server.server_close()
        for t in (self._http_thread, self._render_thread):
            if t is not None:
                t.join(timeout_s)
                if t.is_alive():
                    logger.warning("camera service: thread %s did not stop within %.1f s", t.name, timeout_s)
        for d in (self._delivery, self._still_delivery):  # after the render thread: completes what it queued
            if d is not None:
                d.stop(timeout_s)
        if self._rtsp is not None:
            self._rtsp.stop(timeout_s)
        if self._rtp is not None:
            self._rtp.stop(timeout_s)
        self._server = None
        self._http_thread = None
        self._render_thread = None
        self._delivery = self._still_delivery = None
        self._rtp = None
        self._rtsp = None
        self._ready.clear()
        # Fail any still requests that were never served.
        while True:
            try:
                req = self._requests.get_nowait()
            except queue.Empty:
                break
            req.error = CameraError("camera service stopped")
            req.done.set()

    def __enter__(self) -> CameraService:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def capture_still(self, timeout_s: float | None = None) -> tuple[int, str]:
        """Render a still at the current pose; returns (index, URL of the JPEG) after its latency."""
        if self._render_thread is None or not self._render_thread.is_alive():
            raise CameraError("camera service: not running, cannot capture a still")
        timeout_s = self.config.still_timeout_s if timeout_s is None else timeout_s
        req = _StillRequest()
        self._requests.put(req)
        if not req.done.wait(timeout_s):
            raise CameraError(f"camera service: still not rendered within {timeout_s} s")
        if req.error is not None:
            raise CameraError(f"camera service: still failed: {req.error}") from req.error
        return req.index, f"{self.url}/stills/{req.index}.jpg"

    @property
    def capture_stamps(self) -> bool:
        return self.config.capture_stamps

    def stats(self) -> dict[str, float]:
        """Video frames rendered, times the loop fell behind, mean ms per frame in each step (and the RTP
        sender's frames, packets and payload bytes when RTP is on)."""
        rtp = self._rtp.stats() if self._rtp is not None else {}
        with self._lock:
            return {**self._stats.summary(), **rtp}

    def truth_for_rtp(self, rtp_timestamp: int) -> float:
        """Ground-truth channel (scoring and benchmarks only): the vehicle time (mid-exposure) the frame
        sent with this RTP timestamp was captured at; the camera clock's time without a ``motion_fn``."""
        with self._lock:
            if rtp_timestamp not in self._rtp_truth:
                raise CameraError(f"camera service: no RTP frame with timestamp {rtp_timestamp}")
            return self._rtp_truth[rtp_timestamp]

    def truth_for_still(self, index: int) -> StillTruth:
        """Ground-truth channel (scoring and benchmarks only): how still ``index`` was rendered."""
        with self._lock:
            if index not in self._truth:
                raise CameraError(f"camera service: no still {index}")
            return self._truth[index]

    # ---- what the HTTP handlers read -----------------------------------------------------

    def latest_frame(self) -> VideoFrame | None:
        """The latest published video frame (None before the first)."""
        with self._lock:
            return self._latest

    @contextlib.contextmanager
    def watching(self) -> Iterator[int]:
        """Mark a consumer of video frames while inside; yields the index of a frame it may
        use (-1: any; otherwise wait for a newer one, the latest being stale when not rendering idle)."""
        with self._lock:
            self._watchers += 1
            latest = self._latest
        try:
            stale = latest is not None and not self.config.render_idle
            yield latest[0] if stale and latest is not None else -1
        finally:
            with self._lock:
                self._watchers -= 1

    def _wanted(self) -> bool:
        rtp = self._rtp is not None and self._rtp.active
        with self._lock:
            return self.config.render_idle or self._watchers > 0 or rtp

    def wait_frame(self, after_index: int, timeout_s: float) -> VideoFrame | None:
        """The first frame with index > after_index, or None on timeout or stop."""
        deadline = time.monotonic() + timeout_s
        with self._frame_cond:
            while not self._stop.is_set():
                if self._latest is not None and self._latest[0] > after_index:
                    return self._latest
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._frame_cond.wait(min(remaining, 0.25))
        return None

    def still_jpeg(self, index: int) -> bytes | None:
        with self._lock:
            return self._stills.get(index)

    def info(self) -> dict[str, float | int]:
        K = self.intrinsics
        return {
            "width": K.width,
            "height": K.height,
            "fx": K.fx,
            "fy": K.fy,
            "cx": K.cx,
            "cy": K.cy,
            "zoom": self.zoom,
            "fps": self.config.fps,
        }

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    # ---- render thread -------------------------------------------------------------------

    def _render_loop(self) -> None:
        source: Source | None = None
        try:
            fn = self._render_fn_arg
            source = Source(fn) if fn is not None else RendererSource(self.config)
            self._render_frame(source, 0, settle=True)
        except Exception as e:  # reported to start(), which raises it
            logger.debug("camera renderer failed to start", exc_info=True)
            self._fatal = e
            self._ready.set()
            self._close_source(source)
            return
        self._ready.set()
        try:
            self._frame_loop(source)
        finally:
            self._close_source(source)

    @staticmethod
    def _close_source(source: Source | None) -> None:
        if source is None:
            return
        try:
            source.close()
        except Exception:  # a failing GL release must not hide why the loop ended
            logger.exception("camera renderer did not close cleanly")

    def _frame_loop(self, source: Source) -> None:
        period = 1.0 / self.config.fps
        frame_index = 1
        next_t = time.monotonic() + period
        failures = 0
        while not self._stop.is_set():
            if not self._wanted():
                self._serve_stills(source, until=time.monotonic() + 0.05)
                next_t = time.monotonic()
                continue
            self._serve_stills(source, until=next_t)
            if self._stop.is_set():
                break
            try:
                self._render_frame(source, frame_index)
                failures = 0
            except Exception:  # keep the camera alive; a stalled stream shows up client-side
                failures += 1
                if failures == 1 or failures % 100 == 0:
                    logger.exception("camera frame %d failed (%d in a row)", frame_index, failures)
            frame_index += 1
            next_t += period
            now = time.monotonic()
            if next_t < now - period:  # fell behind: drop frames rather than burst
                with self._lock:
                    self._stats.late += 1
                next_t = now
        self._serve_stills(source, until=0.0)

    def _serve_stills(self, source: Source, until: float) -> None:
        """Handle still requests until monotonic time ``until`` (at least the ones already queued)."""
        while True:
            timeout = until - time.monotonic()
            try:
                req = self._requests.get(timeout=timeout) if timeout > 0 else self._requests.get_nowait()
            except queue.Empty:
                return
            try:
                req.index, capture_s = self._render_still(source)
            except Exception as e:  # handed back to capture_still's caller
                logger.exception("camera still failed")
                req.error = e
                req.done.set()
            else:
                self._deliver_still(req.index, capture_s, req.done.set)
            if self._stop.is_set():
                return

    # ---- one frame or still ----------------------------------------------------------------

    def _sample(self) -> tuple[Pose, CameraMotion | None]:
        """The pose to render at and, given a ``motion_fn``, the camera's motion (one sample)."""
        if self._motion_fn is None:
            return self._pose_fn(), None
        motion = self._motion_fn()
        return motion.pose, motion

    def _deliver(self, capture_s: float, action: Callable[[], None]) -> None:
        """Run ``action`` once the vehicle clock is past ``capture_s`` + latency (now without latency)."""
        if self._delivery is None or not math.isfinite(capture_s):
            action()
        else:
            self._delivery.put(capture_s, action)

    def _deliver_still(self, index: int, capture_s: float, action: Callable[[], None]) -> None:
        """Complete a still once it has downloaded: its latency plus its JPEG's bytes at the still link's rate
        (``CameraEffects.still_download_s``), on a queue of its own (the live video goes on meanwhile)."""
        if self._still_delivery is None or self._effects is None or not math.isfinite(capture_s):
            self._deliver(capture_s, action)
            return
        with self._lock:
            size = len(self._stills.get(index, b""))
        self._still_delivery.put(capture_s + self._effects.still_download_s(size), action)

    def _render_at_pose(
        self, source: Source, pose: Pose, index: int, gain: float
    ) -> tuple[np.ndarray, np.ndarray | None, float, Intrinsics]:
        K = self.intrinsics
        rgb, depth, applied = source(pose, K, index, gain)
        expected = (K.height, K.width, 3)
        if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.shape != expected:
            got = (getattr(rgb, "shape", None), getattr(rgb, "dtype", None))
            raise RenderError(f"render_fn returned {got}, expected uint8 {expected}")
        return rgb, depth, applied, K

    def _iso_gain(self, still: bool) -> float:
        """The sensor gain the scene's darkness needs beyond the longest shutter (1 without effects)."""
        return self._effects.iso_gain(self._ev100, still) if self._effects is not None else 1.0

    def _moved(
        self, rgb: np.ndarray, depth: np.ndarray | None, K: Intrinsics, motion: CameraMotion | None,
        still: bool = False,
    ) -> np.ndarray:
        """Motion blur over the auto-exposure's shutter and rolling shutter on a render (optics and
        readout, before sensor noise)."""
        fx = self._effects
        if motion is None or fx is None:
            return rgb
        exposure_s = fx.exposure_for(self._ev100, still)
        if exposure_s == 0 and fx.readout_s == 0:
            return rgb
        scene_depth = depth if depth is not None else self.config.nominal_depth_m
        return apply_motion_effects(rgb, K, motion, exposure_s, fx.readout_s, scene_depth)

    def _render_frame(self, source: Source, frame_index: int, *, settle: bool = False) -> None:
        t0 = time.perf_counter()
        pose, motion = self._sample()
        gain = self._model.gain
        rgb, depth, applied, K = self._render_at_pose(source, pose, frame_index, gain)
        t1 = time.perf_counter()
        rgb = self._moved(rgb, depth, K, motion)
        t2 = time.perf_counter()
        out = self._model.process(rgb, (self.config.seed, 0, frame_index), applied_gain=applied,
                                  iso_gain=self._iso_gain(still=False))
        if settle:  # power-on metering: start the stream near the right exposure
            self._model.gain = self._model.converged_gain(self._model.linearize(rgb), start=gain, applied_gain=applied)
        t3 = time.perf_counter()
        jpeg = encode_jpeg(out, self.config.jpeg_quality)
        t4 = time.perf_counter()
        capture_s = motion.time_s if motion is not None else math.nan
        h264 = self._encode_rtp(out, capture_s)
        with self._lock:
            self._stats.add(t1 - t0, t2 - t1, t3 - t2, t4 - t3)
            if h264 is not None:
                self._stats.h264_frames += 1
                self._stats.h264_s += time.perf_counter() - t4
        frame = VideoFrame(frame_index, 0.0, jpeg, capture_s)
        self._deliver(capture_s, lambda: self._publish(frame, h264))

    def _encode_rtp(self, rgb: np.ndarray, capture_s: float) -> EncodedFrame | None:
        """The frame as H.264 for RTP while a receiver listens (None otherwise); its truth is kept."""
        rtp = self._rtp
        if rtp is None or not rtp.active:
            return None
        encoded = rtp.encode(rgb, capture_s)
        if encoded is not None:
            with self._lock:
                self._rtp_truth[encoded.rtp_timestamp] = encoded.capture_s
                if len(self._rtp_truth) > _RTP_TRUTH_KEEP:
                    self._rtp_truth.pop(next(iter(self._rtp_truth)))
        return encoded

    def _publish(self, frame: VideoFrame, h264: EncodedFrame | None = None) -> None:
        if h264 is not None and self._rtp is not None:
            self._rtp.send(h264)
        with self._frame_cond:
            self._latest = frame._replace(stamp=time.time())
            self._frame_cond.notify_all()

    def _render_still(self, source: Source) -> tuple[int, float]:
        """Render, expose and store the next still; returns (index, capture time in vehicle seconds)."""
        with self._lock:
            index = self._next_still
            self._next_still += 1
        seed = (self.config.seed, 1, index)
        pose, motion = self._sample()
        rounds = self._effects.still_exposure_rounds if self._effects is not None else 0
        if rounds > 0:
            out, gain, depth, K = self._still_lagging(source, pose, motion, index, seed, rounds)
        elif not source.applies_gain:
            rgb, depth, _, K = self._render_at_pose(source, pose, -1 - index, 1.0)
            out, gain = self._model.still(self._moved(rgb, depth, K, motion, still=True), seed,
                                          iso_gain=self._iso_gain(still=True))
        else:
            out, gain, depth, K = self._still_metered(source, pose, motion, index, seed)
        jpeg = encode_jpeg(out, self.config.still_jpeg_quality)
        capture_s = motion.time_s if motion is not None else math.nan
        with self._lock:
            self._stills[index] = jpeg
            self._truth[index] = StillTruth(index, pose, K, gain, time.time(), depth, capture_s)
            for old in [i for i in self._stills if i <= index - self.config.max_stills]:
                self._stills.pop(old, None)
                self._truth.pop(old, None)
        logger.debug("still %d rendered at gain %.2f", index, gain)
        return index, capture_s

    def _still_metered(
        self, source: Source, pose: Pose, motion: CameraMotion | None, index: int, seed: tuple[int, ...]
    ) -> tuple[np.ndarray, float, np.ndarray | None, Intrinsics]:
        """A still from a renderer that applies the gain: (uint8 H×W×3, gain, depth, K).

        A camera meters before the shot. Re-render at the gain auto-exposure converges to on the
        still's own image, unless the rest can be applied digitally without visible loss: at most one
        stop brighter, and not darker with highlights clipped.
        """
        target = self._model.gain
        for _ in range(_STILL_EXPOSURE_ROUNDS):
            rendered = target
            rgb, depth, _, K = self._render_at_pose(source, pose, -1 - index, rendered)
            rgb = self._moved(rgb, depth, K, motion, still=True)
            linear = self._model.linearize(rgb)
            target = self._model.converged_gain(linear, start=rendered, applied_gain=rendered)
            clipped = float(np.mean(rgb[::4, ::4].max(axis=2) >= 254))
            darker = target < rendered * 2.0**-self.config.model.tolerance_stops
            if target <= 2.0 * rendered and not (darker and clipped > 0.005):
                break
        iso = self._iso_gain(still=True)
        return self._model.expose(linear, target, seed, applied_gain=rendered, iso_gain=iso), target, depth, K

    def _still_lagging(
        self, source: Source, pose: Pose, motion: CameraMotion | None, index: int, seed: tuple[int, ...], rounds: int
    ) -> tuple[np.ndarray, float, np.ndarray | None, Intrinsics]:
        """A still exposed at the running auto-exposure gain stepped at most ``rounds`` times toward
        its own image's target (a real camera's metering lags a lighting change): (rgb, gain, depth, K)."""
        gain = self._model.gain
        rgb, depth, applied, K = self._render_at_pose(source, pose, -1 - index, gain)
        linear = self._model.linearize(self._moved(rgb, depth, K, motion, still=True))
        for _ in range(rounds):
            new = self._model.next_gain(self._model.meter(linear, gain / applied), gain)
            if new == gain:
                break
            gain = new
        iso = self._iso_gain(still=True)
        return self._model.expose(linear, gain, seed, applied_gain=applied, iso_gain=iso), gain, depth, K


def _scene_ev(config: CameraConfig) -> float:
    """The exposure value (ISO 100) the camera meters on its site under its lighting."""
    if config.ev100 is not None:
        return float(config.ev100)
    from rephoto.sim.lighting import get_lighting
    from rephoto.sim.sites import get_site

    lighting = get_lighting(config.lighting)
    return lighting.ev100_indoor if get_site(config.site).indoor else lighting.ev100
