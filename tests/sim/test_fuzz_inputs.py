"""Malformed MAVLink never stops the simulated vehicle, malformed HTTP never stops its camera: after
each burst (``rephoto.bench.fuzz_inputs``) the vehicle still answers a heartbeat and a command, and
the camera still serves a frame."""

import logging
import random
import time

import numpy as np
import pytest

from rephoto.bench import fuzz_inputs as fi
from rephoto.drone import link
from rephoto.sim.autopilot import Autopilot, AutopilotConfig, SimClock, running
from rephoto.sim.camera_service import CameraConfig, CameraService
from rephoto.sim.vehicle import Fence, Vehicle, VehicleConfig

W, H = 96, 72


@pytest.fixture(scope="module")
def vehicle():
    server = link.UdpServerLink("udpin:127.0.0.1:0")
    v = Vehicle(VehicleConfig(), fence=Fence((-10.0, -10.0, -6.0), (10.0, 10.0, 0.0)), seed=1)
    ap = Autopilot(v, server, SimClock(4.0, False), None, AutopilotConfig())
    with running(ap):
        u = link.parse_udp_url(server.url)
        yield ap, (u.host, u.port)


@pytest.mark.parametrize("kind", fi.MAVLINK_KINDS)
def test_vehicle_answers_after_a_malformed_mavlink_burst(vehicle, kind, caplog):
    caplog.set_level(logging.WARNING, logger="rephoto.sim.autopilot")
    ap, addr = vehicle
    bursts = dict(fi.mavlink_bursts(random.Random(kind)))
    assert fi.vehicle_answers(addr), "the vehicle did not answer before the burst"
    before = ap.server.bad_packets
    fi.send_burst(addr, bursts[kind])
    assert fi.vehicle_answers(addr), f"no heartbeat and command ack after {kind}"
    if kind in ("random_bytes", "truncated", "corrupted"):
        assert ap.server.bad_packets > before, "the burst never reached the parser"
    swallowed = [r.getMessage() for r in caplog.records if "error handling" in r.getMessage()]
    assert swallowed == [], "a handler raised (caught at the autopilot's boundary)"


def _render(pose, K, frame_index):
    return np.full((H, W, 3), 40 + frame_index % 200, np.uint8)


@pytest.fixture(scope="module")
def camera():
    cfg = CameraConfig(site="synthetic", lighting="none", width=W, height=H, fps=20.0, seed=1)
    with CameraService(cfg, lambda: None, render_fn=_render) as svc:
        yield svc


@pytest.mark.parametrize("kind", fi.HTTP_KINDS)
def test_camera_serves_a_frame_after_malformed_http(camera, kind, caplog):
    caplog.set_level(logging.WARNING, logger="rephoto.sim.camera_service")
    host, port = camera.config.host, int(camera.url.rsplit(":", 1)[1])
    requests = dict(fi.http_bursts(random.Random(kind)))[kind]
    answers = [fi.send_raw(host, port, r, timeout_s=3.0) for r in requests]
    # every request but an empty line gets a status line (not a dropped connection, not a bare HTTP/0.9 body)
    assert [a[:7] for r, a in zip(requests, answers, strict=True) if r.strip()] == [b"HTTP/1."] * sum(
        1 for r in requests if r.strip()), "a request answered without an HTTP status line"
    assert not any(a.startswith(b"HTTP/1.0 200") or a.startswith(b"HTTP/1.1 200") for a in answers
                   if kind in ("unknown_path", "bad_method")), "a bad request was served"
    assert fi.camera_serves(camera.url), f"no frame after {kind}"
    assert [r.getMessage() for r in caplog.records if "failed" in r.getMessage()] == [], "a request raised"


def test_half_sent_requests_do_not_block_the_camera(camera):
    host, port = camera.config.host, int(camera.url.rsplit(":", 1)[1])
    t0 = time.monotonic()
    with fi.slowloris(host, port, n=30), fi.stalled_streams(host, port, n=5):
        opened = time.monotonic() - t0
        time.sleep(0.5)  # the stalled streams fill their buffers
        t1 = time.monotonic()
        assert fi.camera_serves(camera.url, timeout_s=3.0), "half-sent requests or stalled readers blocked the camera"
        served = time.monotonic() - t1
    assert opened < 0.5, f"35 connections took {opened:.1f} s to be accepted (listen backlog too short?)"
    assert served < 1.0, f"a frame took {served:.1f} s beside them"
    assert fi.camera_serves(camera.url)
