"""``rephoto bench video``: how well the ground station knows when a video frame was exposed, over RTP.

Per conditions preset (its camera: latency, exposure, rolling shutter) and network jitter (and each
preset once over RTSP, RTP interleaved on TCP), on loopback:
the simulated autopilot (in-process, real UDP MAVLink, the drone client's telemetry) and the simulated
camera sending H.264 over RTP/UDP with RTCP sender reports, through a proxy that delays every camera
packet (RTP and RTCP) by U(0, jitter) when jitter > 0. The reader (``rephoto.drone.video``, on the
vehicle clock the client knows from telemetry, ``vehicle_clock``) reads frames for ``seconds`` after a
``warmup_s``; each frame is scored against ground truth from the camera (``truth_for_rtp``: the vehicle
time it was exposed at) and the vehicle (its clock when the frame was read):

- ``capture_err_ms``: estimated − true capture time (median and p95 of the magnitude);
- ``latency_err_ms``: estimated latency (clock estimate now − estimated capture) − true latency (true
  vehicle time now − true capture): the capture-time error plus the client's vehicle-clock error;
- ``latest_sr_p95_ms``: the capture-time error of the offset from the latest sender report alone (no
  minimum over reports), for comparison; ``receipt_err_ms``: taking the receipt for the exposure
  (what a stream without timestamps allows), which is the whole latency.

The render is synthetic (a textured frame, no scene): pixels do not change the timing. Writes
``video.json`` and ``video.md``.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import socket
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rephoto.bench.common import write_results
from rephoto.drone.video import ClockSync
from rephoto.errors import ConfigError, check_fields

logger = logging.getLogger(__name__)

COLUMNS = ["conditions", "transport", "latency_ms", "jitter_ms", "frames", "true_latency_ms", "capture_err_median_ms",
           "capture_err_p95_ms", "latency_err_median_ms", "latency_err_p95_ms", "latest_sr_p95_ms",
           "receipt_err_median_ms", "sender_reports", "frames_lost"]


@dataclass(frozen=True, kw_only=True)
class VideoBenchConfig:
    """What ``rephoto bench video`` runs: every preset × every jitter."""

    conditions: tuple[str, ...] = ("calm", "gnss", "windy", "paper")
    jitter_ms: tuple[float, ...] = (0.0, 20.0)  # RTP/UDP through the jitter proxies
    rtsp: bool = True  # also each preset over RTSP (TCP interleaved, no jitter proxy)
    seconds: float = 8.0  # frames read per run, after the warm-up
    warmup_s: float = 2.0  # the reader listens this long first (a patrol's watch opens minutes into a flight)
    width: int = 320
    height: int = 240
    fps: float = 10.0
    report_interval_s: float = 0.5  # the camera's RTCP sender reports (RtpConfig's default)
    seed: int = 0

    def __post_init__(self) -> None:
        from rephoto.sim.conditions import conditions

        for name in self.conditions:
            conditions(name, "--conditions")
        checks = {
            "conditions": len(self.conditions) > 0,
            "jitter_ms": len(self.jitter_ms) > 0 and all(0 <= j <= 500 for j in self.jitter_ms),
            "seconds": 0.5 <= self.seconds <= 600, "warmup_s": 0 <= self.warmup_s <= 600,
            "width": self.width >= 16 and self.width % 2 == 0, "height": self.height >= 16 and self.height % 2 == 0,
            "fps": 1 <= self.fps <= 60, "report_interval_s": 0.05 <= self.report_interval_s <= 10,
        }
        check_fields(self, checks)


def port_pair(host: str = "127.0.0.1") -> int:
    """A UDP port P with P + 1 free too (RTP and RTCP)."""
    for _ in range(100):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as a:
            a.bind((host, 0))
            p = a.getsockname()[1]
            if p >= 65534:
                continue
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as b:
                try:
                    b.bind((host, p + 1))
                except OSError:
                    continue
            return p
    raise ConfigError("bench video: no free UDP port pair on loopback")


@contextlib.contextmanager
def _jitter(to_port: int, jitter_s: float, seed: int) -> Iterator[int]:
    """Where the camera sends: ``to_port`` itself, or two proxies (P, P + 1) delaying each camera packet
    by U(0, jitter_s) on its way to ``to_port`` / ``to_port + 1``."""
    if jitter_s <= 0:
        yield to_port
        return
    from rephoto.netem.udp_proxy import Impairment, UdpProxy

    impair = Impairment(jitter_s=jitter_s, directions=("up",))
    for _ in range(100):
        rtp = UdpProxy(("127.0.0.1", to_port), impair, seed=seed)
        try:
            rtcp = UdpProxy(("127.0.0.1", to_port + 1), impair, seed=seed + 1, listen=("127.0.0.1", rtp.port + 1))
        except OSError:
            rtp.stop()
            continue
        with rtp, rtcp:
            yield rtp.port
        return
    raise ConfigError("bench video: no free UDP port pair for the jitter proxies")


class _WithLatest(ClockSync):
    """The reader's ClockSync (minimum over reports) and, beside it, one that keeps only the latest report."""

    def __init__(self) -> None:
        super().__init__()
        self.latest = ClockSync(window_s=0.0)

    def add_report(self, ssrc: int, ntp_s: float, rtp_ts: int, local_s: float) -> None:
        super().add_report(ssrc, ntp_s, rtp_ts, local_s)
        self.latest.add_report(ssrc, ntp_s, rtp_ts, local_s)


def _textured(width: int, height: int, seed: int) -> Callable[..., np.ndarray]:
    base = np.random.default_rng(seed).integers(40, 200, size=(height, width, 3)).astype(np.uint8)

    def render(pose: Any, K: Any, index: int) -> np.ndarray:
        img = base.copy()
        x = (index * 7) % max(1, width - 8)
        img[:, x:x + 8] = 250  # something moves: P-frames carry data
        return img

    return render


def run_one(name: str, jitter_ms: float, config: VideoBenchConfig, transport: str = "udp") -> dict[str, Any]:
    """One preset at one jitter over ``transport`` ("udp": RTP/UDP; "rtsp": RTSP, jitter 0): a row."""
    from rephoto.drone import link
    from rephoto.drone.client import Drone
    from rephoto.drone.video import open_stream, vehicle_clock
    from rephoto.sim.autopilot import Autopilot, AutopilotConfig, SimClock, running
    from rephoto.sim.camera_effects import camera_motion
    from rephoto.sim.camera_service import CameraConfig, CameraService
    from rephoto.sim.conditions import conditions
    from rephoto.sim.rtp_video import RtpConfig
    from rephoto.sim.vehicle import Fence, Vehicle, VehicleConfig

    effects = conditions(name).camera
    server = link.UdpServerLink("udpin:127.0.0.1:0")
    vehicle = Vehicle(VehicleConfig(), fence=Fence((-20.0, -20.0, -10.0), (20.0, 20.0, 0.0)), seed=config.seed,
                      start_ned=(0.0, 0.0, 0.0))  # fmt: skip
    ap = Autopilot(vehicle, server, SimClock(1.0, False), None, AutopilotConfig())
    port = port_pair()
    rows: list[tuple[float, float, float, float, float]] = []
    sync = _WithLatest()
    rtsp = transport == "rtsp"
    with _jitter(port, 0.0 if rtsp else jitter_ms / 1000.0, config.seed + 7) as cam_port:
        cfg = CameraConfig(site="synthetic", lighting="none", ev100=15.0, width=config.width, height=config.height,
                           fps=config.fps, seed=config.seed,
                           rtp=RtpConfig(destination="" if rtsp else f"udp://127.0.0.1:{cam_port}", rtsp=rtsp,
                                         report_interval_s=config.report_interval_s))
        cam = CameraService(cfg, lambda: ap.snapshot().camera_pose(), effects=effects,
                            render_fn=_textured(config.width, config.height, config.seed),
                            motion_fn=lambda: camera_motion(ap.snapshot()))
        with cam, running(ap):
            ap.camera = cam
            with Drone.connect(link.peer_url(server.url), timeout_s=10) as drone:
                clock = vehicle_clock(drone)
                uri = cam.rtsp_url if rtsp else f"udp://127.0.0.1:{port}"
                with open_stream(uri, timeout_s=10.0, clock=clock, sync=sync) as stream:
                    time.sleep(config.warmup_s)
                    end = time.monotonic() + config.seconds
                    while time.monotonic() < end:
                        f = stream.read_stamped(timeout_s=5.0, newer_than=time.monotonic())
                        now_est, now_true = clock(), ap.snapshot().time_s
                        truth = cam.truth_for_rtp(f.rtp_timestamp)
                        latest = sync.latest.capture_time(stream._ssrc or 0, f.rtp_timestamp)
                        rows.append((f.capture_time_s, truth, now_est, now_true, latest))
                    stats = stream.stats()
                clock.close()
    a = np.array(rows, dtype=np.float64)
    cap_err = (a[:, 0] - a[:, 1]) * 1000
    lat_true = (a[:, 3] - a[:, 1]) * 1000
    lat_err = ((a[:, 2] - a[:, 0]) - (a[:, 3] - a[:, 1])) * 1000
    latest_err = (a[:, 4] - a[:, 1]) * 1000

    def p(x: np.ndarray, q: float) -> float:
        x = np.abs(x[np.isfinite(x)])
        return float(np.percentile(x, q)) if len(x) else math.nan

    return {
        "conditions": name, "transport": "RTSP/TCP" if rtsp else "RTP/UDP", "latency_ms": 1000 * effects.latency_s,
        "jitter_ms": 0.0 if rtsp else jitter_ms, "frames": len(a),
        "true_latency_ms": float(np.median(lat_true)), "capture_err_median_ms": p(cap_err, 50),
        "capture_err_p95_ms": p(cap_err, 95), "latency_err_median_ms": p(lat_err, 50),
        "latency_err_p95_ms": p(lat_err, 95), "latest_sr_p95_ms": p(latest_err, 95),
        "receipt_err_median_ms": float(np.median(lat_true)), "sender_reports": stats["sender_reports"],
        "frames_lost": stats["frames_lost"],
        "capture_err_signed_median_ms": float(np.median(cap_err)),
        "latency_err_signed_median_ms": float(np.median(lat_err)),
    }


def main(config: VideoBenchConfig, out_dir: Path) -> dict[str, Any]:
    rows = []
    runs = [(name, "udp", j) for name in config.conditions for j in config.jitter_ms]
    runs += [(name, "rtsp", 0.0) for name in config.conditions] if config.rtsp else []
    for name, transport, jitter in runs:
        row = run_one(name, jitter, config, transport)
        rows.append(row)
        print(f"[video] {name} (latency {row['latency_ms']:.0f} ms) over {row['transport']}, jitter {jitter:g} ms: "
              f"capture error median {row['capture_err_median_ms']:.2f} ms, p95 {row['capture_err_p95_ms']:.2f} ms "
              f"over {row['frames']} frames", file=sys.stderr, flush=True)
    command = (f"rephoto bench video --conditions {' '.join(config.conditions)} --jitter-ms "
               f"{' '.join(f'{j:g}' for j in config.jitter_ms)}{'' if config.rtsp else ' --no-rtsp'} "
               f"--seconds {config.seconds:g} --out {out_dir}")
    json_path, md_path = write_results("video", command, rows, out_dir, columns=COLUMNS,
                                       extra={"config": asdict(config)})
    md = md_path.read_text() + (
        f"\nH.264 over RTP/UDP (and RTSP with RTP interleaved on TCP) on loopback, {config.width}x{config.height} "
        f"at {config.fps:g} fps, sender reports every {config.report_interval_s:g} s, {config.warmup_s:g} s of "
        f"listening before {config.seconds:g} s of frames; "
        "the vehicle clock from the drone client's telemetry. Errors are magnitudes in ms (median, p95): capture "
        "time = RTP timestamp -> RTCP sender report -> minimum-delay offset; latency adds the client's vehicle-clock "
        "error; latest_sr: the offset from the latest report alone; receipt: taking receipt for exposure.\n")
    md_path.write_text(md)
    return {"rows": rows, "json": str(json_path), "md": str(md_path)}


# ---- command line --------------------------------------------------------------------------------------


def cmd_bench_video(args: argparse.Namespace) -> int:
    base = VideoBenchConfig()
    config = VideoBenchConfig(
        conditions=tuple(args.conditions) if args.conditions else base.conditions,
        jitter_ms=tuple(args.jitter_ms) if args.jitter_ms else base.jitter_ms,
        rtsp=not args.no_rtsp, seconds=args.seconds, warmup_s=args.warmup, width=args.width, height=args.height,
        fps=args.fps, seed=args.seed)
    out = main(config, Path(args.out))
    print(Path(out["md"]).read_text())
    return 0


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    base = VideoBenchConfig()
    p.add_argument("--conditions", nargs="*", default=None, help="presets (default: calm gnss windy paper)")
    p.add_argument("--jitter-ms", nargs="*", type=float, default=None,
                   help="network jitter: every camera packet U(0, J) ms late (default: 0 20)")
    p.add_argument("--no-rtsp", action="store_true", help="RTP/UDP only (default: each preset over RTSP too)")
    p.add_argument("--seconds", type=float, default=base.seconds, help="frames read per run")
    p.add_argument("--warmup", type=float, default=base.warmup_s, help="listening before the frames are read")
    p.add_argument("--width", type=int, default=base.width)
    p.add_argument("--height", type=int, default=base.height)
    p.add_argument("--fps", type=float, default=base.fps)
    p.add_argument("--out", default="reports/bench/video")
    p.add_argument("--seed", type=int, default=0)
    return p


def add_parser(bench_subparsers: Any, add: Callable[..., Any]) -> Any:
    """``rephoto bench video``: in cli.py, ``video.add_parser(bench, add)`` with cli's ``add`` helper."""
    return add_arguments(add(bench_subparsers, "video", cmd_bench_video,
                             "video frame times over H.264 RTP/UDP vs the truth, per conditions preset"))


__all__ = ["COLUMNS", "VideoBenchConfig", "add_parser", "main", "run_one"]
