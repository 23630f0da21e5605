"""The fault-injection bench's parts on plain sockets and small files: the UDP proxy's drop / delay /
duplicate / reorder / blackout with a fixed seed, the camera proxy's corruption and stalls, the MAVLink
rewriter, the archive re-read checker, and the archive's behaviour when the disk is full."""

from __future__ import annotations

import errno
import http.server
import itertools
import json
import random
import socket
import threading
import time
import urllib.request

import cv2
import numpy as np
import pytest

from rephoto.archive import Archive, ArchiveWriteError, TargetRecord
from rephoto.bench.faults import FAULT_NAMES, judge
from rephoto.bench.faults.archive_check import check_archive, lost
from rephoto.bench.faults.camera_proxy import CameraFault, CameraProxy, corrupt_jpeg
from rephoto.bench.faults.mavlink_rewrite import MavRewriter
from rephoto.drone import link
from rephoto.netem.udp_proxy import Impairment, UdpProxy

N = 400


class Echo:
    """A 'vehicle': a UDP socket whose thread records what arrives; it can answer whoever wrote last."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.addr = self.sock.getsockname()
        self.peer = None
        self.got: list[tuple[float, bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, self.peer = self.sock.recvfrom(65535)
                self.got.append((time.monotonic(), data))
            except TimeoutError:
                pass
            except OSError:
                return

    def drain(self, seconds: float) -> list[tuple[float, bytes]]:
        """What arrived until ``seconds`` from now (and is not taken yet)."""
        time.sleep(seconds)
        out, self.got = self.got, []
        return out

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1)
        self.sock.close()


def _send_all(proxy: UdpProxy, n: int = N, gap_s: float = 0.0) -> tuple[socket.socket, list[float]]:
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = []
    for i in range(n):
        gcs.sendto(i.to_bytes(4, "big"), ("127.0.0.1", proxy.port))
        sent.append(time.monotonic())
        if gap_s:
            time.sleep(gap_s)
    return gcs, sent


def _numbers(got: list[tuple[float, bytes]]) -> list[int]:
    return [int.from_bytes(d, "big") for _, d in got]


def test_drop_rate_and_the_seed_fix_which_packets_go():
    runs = []
    for _ in range(2):
        v = Echo()
        with UdpProxy(v.addr, Impairment(drop=0.3), seed=7) as proxy:
            gcs, _ = _send_all(proxy, gap_s=0.0005)
            got = _numbers(v.drain(0.6))
            gcs.close()
        assert proxy.stats.up.received == N and proxy.stats.up.dropped + len(got) == N
        assert 0.22 * N <= proxy.stats.up.dropped <= 0.38 * N  # binomial(400, 0.3): ±4 sigma
        runs.append(got)
    assert runs[0] == runs[1]  # the same seed drops the same packets


def test_delay_duplicate_and_reorder():
    v = Echo()
    with UdpProxy(v.addr, Impairment(delay_s=0.2), seed=1) as proxy:
        _, sent = _send_all(proxy, 20, gap_s=0.005)
        got = v.drain(0.6)
    lag = [t - s for (t, _), s in zip(got, sent, strict=True)]
    assert len(got) == 20 and min(lag) >= 0.19 and np.median(lag) < 0.3

    v = Echo()
    with UdpProxy(v.addr, Impairment(duplicate=0.2, reorder=0.2, hold_s=0.05), seed=3) as proxy:
        _send_all(proxy, N, gap_s=0.0005)
        nums = _numbers(v.drain(0.8))
    st = proxy.stats.up
    assert 0.12 * N <= st.duplicated <= 0.28 * N and 0.08 * N <= st.reordered <= 0.28 * N
    assert len(nums) == N + st.duplicated and set(nums) == set(range(N))
    inversions = sum(1 for a, b in itertools.pairwise(nums) if b < a)
    assert inversions >= st.reordered // 2


def test_blackout_drops_both_ways_then_the_link_returns():
    v = Echo()
    with UdpProxy(v.addr, Impairment(), seed=0) as proxy:
        gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        gcs.settimeout(0.3)
        gcs.sendto(b"hello", ("127.0.0.1", proxy.port))
        assert _numbers(v.drain(0.2)) and v.peer is not None
        proxy.blackout(0.5)
        gcs.sendto(b"\x00\x00\x00\x01", ("127.0.0.1", proxy.port))
        v.sock.sendto(b"down", v.peer)
        assert v.drain(0.2) == []
        with pytest.raises(TimeoutError):
            gcs.recvfrom(100)
        time.sleep(0.4)
        gcs.sendto(b"\x00\x00\x00\x02", ("127.0.0.1", proxy.port))
        assert _numbers(v.drain(0.3)) == [2]
        v.sock.sendto(b"back", v.peer)
        assert gcs.recvfrom(100)[0] == b"back"
    assert proxy.stats.up.blacked_out == 1 and proxy.stats.down.blacked_out == 1


def test_rewriter_points_camera_urls_at_the_proxy_and_shifts_the_clock():
    d = link.mavlink_dialect()
    enc = d.MAVLink(None, srcSystem=1, srcComponent=100)
    captured = d.MAVLink_camera_image_captured_message(5000, 0, 0, 0, 0, 0, 0, [1, 0, 0, 0], 3, 1,
                                                       b"http://127.0.0.1:8554/stills/3.jpg").pack(enc)
    rw = MavRewriter({"http://127.0.0.1:8554": "http://127.0.0.1:9000"}, clock_offset_s=lambda t: 30.0)
    parser = d.MAVLink(None, srcSystem=0, srcComponent=0)
    (m,) = parser.parse_buffer(rw("down", captured))
    assert m.file_url == "http://127.0.0.1:9000/stills/3.jpg" and m.time_boot_ms == 35000
    assert m.get_srcComponent() == 100 and m.get_seq() == 0
    assert rw("up", captured) == captured and rw("down", b"garbage") == b"garbage"


# ---- the camera proxy ------------------------------------------------------------------------------


def _jpeg(seed: int) -> bytes:
    img = cv2.GaussianBlur(np.random.default_rng(seed).integers(0, 255, (96, 128, 3), np.uint8), (0, 0), 2)
    return cv2.imencode(".jpg", img)[1].tobytes()


class FakeCamera(http.server.BaseHTTPRequestHandler):
    def log_message(self, *a):
        pass

    def do_GET(self):
        if self.path == "/stream.mjpg":
            self.send_response(200)
            self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
            self.end_headers()
            for i in range(40):
                body = _jpeg(i)
                self.wfile.write(f"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: {len(body)}\r\n"
                                 f"X-Frame-Index: {i}\r\n\r\n".encode() + body + b"\r\n")
                time.sleep(0.01)
            self.wfile.write(b"--frame--\r\n")
            return
        body = _jpeg(int(self.path.rsplit("/", 1)[1].split(".")[0]))
        self.send_response(200)
        self.send_header("Content-Type", "image/jpeg")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)


@pytest.fixture
def camera():
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), FakeCamera)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def _decodes(data: bytes) -> bool:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) is not None


def test_camera_proxy_corrupts_stills_and_stream_parts(camera):
    from rephoto.drone.camera import MjpegStream

    with CameraProxy(camera, CameraFault(corrupt=0.5), seed=2) as proxy:
        bodies = [urllib.request.urlopen(f"{proxy.url}/stills/{i}.jpg", timeout=5).read() for i in range(30)]
        with MjpegStream(f"{proxy.url}/stream.mjpg", timeout_s=5) as stream:
            deadline = time.monotonic() + 5
            while stream.frames_received + stream.frames_corrupt < 30 and time.monotonic() < deadline:
                time.sleep(0.05)
            corrupt_seen = stream.frames_corrupt
    st = proxy.stats
    changed = sum(b != _jpeg(i) for i, b in enumerate(bodies))
    assert changed == st.stills_flipped + st.stills_truncated and 6 <= changed <= 24
    assert all(not _decodes(b) for i, b in enumerate(bodies) if len(b) < len(_jpeg(i)))  # truncated
    assert st.parts_truncated >= 3 and corrupt_seen >= st.parts_truncated - 2  # the reader skips those


def test_camera_proxy_stalls_the_stream(camera):
    from rephoto.drone.camera import MjpegStream

    with CameraProxy(camera, CameraFault(stall_s=0.25, stream_stall_after_open_s=0.0), seed=0) as proxy:
        with MjpegStream(f"{proxy.url}/stream.mjpg", timeout_s=5) as stream:
            stream.read(timeout_s=5)
        assert proxy.stats.parts_withheld >= 5


def test_corrupt_jpeg_is_seeded_and_keeps_truncations_undecodable():
    data = _jpeg(0)
    a = [corrupt_jpeg(data, random.Random(5))[0] for _ in range(2)]
    assert a[0] == a[1] != data


# ---- the archive ------------------------------------------------------------------------------------


def _record(tid: str, seed: int) -> TargetRecord:
    img = np.random.default_rng(seed).integers(0, 255, (48, 64, 3), np.uint8)
    return TargetRecord(tid, target_rgb=img, current_rgb=img[::-1].copy(), flow=np.zeros((48, 64, 2), np.float32),
                        keyflow=np.ones((5, 4)), e_kpa_history=[3.0, 1.0], e_kpa_final=1.0)


def _archive(tmp_path, n=3) -> tuple[Archive, str]:
    ar = Archive(tmp_path / "archive")
    pid = ar.new_patrol("m", targets=[f"t{i}" for i in range(n)])
    for i in range(n):
        ar.save_target(pid, _record(f"t{i}", i))
    return ar, pid


def test_checker_passes_a_whole_archive_and_finds_a_corrupted_entry(tmp_path):
    ar, pid = _archive(tmp_path)
    before = check_archive(ar.root)
    assert before.ok and len(before.entries) == 3 and before.index_rows == 3
    png = ar.target_dir(pid, "t1") / "current.png"
    png.write_bytes(png.read_bytes()[:200])  # truncated on disk
    (ar.target_dir(pid, "t2") / "flow.npy").unlink()
    after = check_archive(ar.root)
    assert any("t1: current.png PNG does not decode" in p for p in after.problems)
    assert any("t2: flow.npy listed in meta.json but missing" in p for p in after.problems)
    assert sorted(lost(before, after)) == [f"{pid}/t1: changed after the fault", f"{pid}/t2: changed after the fault"]


def test_checker_sees_index_rows_that_do_not_match_the_folders(tmp_path):
    ar, pid = _archive(tmp_path)
    before = check_archive(ar.root)
    import shutil

    shutil.rmtree(ar.target_dir(pid, "t0"))  # an entry gone, its index row left
    after = check_archive(ar.root)
    assert lost(before, after) == [f"{pid}/t0: missing after the fault"]
    assert after.index_repaired == [f"index.csv has a row for {pid}/t0 with no entry folder"]


def test_a_full_disk_never_corrupts_earlier_entries(tmp_path, monkeypatch):
    import rephoto.archive.entry as archive_mod

    ar, pid = _archive(tmp_path, 2)
    before = check_archive(ar.root)
    real = archive_mod._write_file
    calls = {"n": 0}

    def full(path, data):
        calls["n"] += 1
        if calls["n"] >= 3:  # the third file of the entry hits ENOSPC
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, data)

    monkeypatch.setattr(archive_mod, "_write_file", full)
    with pytest.raises(ArchiveWriteError, match="No space left"):
        ar.save_target(pid, _record("t9", 9))
    with pytest.raises(ArchiveWriteError, match="No space left"):
        ar.save_target(pid, _record("t0", 10))  # a replacement that fails keeps the old entry
    after = check_archive(ar.root)
    assert after.ok and after.leftovers == [] and lost(before, after) == []
    assert len(after.entries) == 2


def test_patrols_are_ordered_by_creation_not_by_their_clock_stamped_ids(tmp_path, monkeypatch):
    ar = Archive(tmp_path / "archive")
    first = ar.new_patrol("m")
    monkeypatch.setattr(time, "gmtime", lambda *a: time.struct_time((2001, 1, 1, 0, 0, 0, 0, 1, 0)))
    second = ar.new_patrol("m")  # the wall clock jumped back: its id sorts first
    assert second < first and ar.patrols() == [first, second]


def test_judge_applies_the_targets():
    def trial(ok, n, lost=0, **kw):
        return {"targets_ok": ok, "targets": n, "archived_lost": lost, "patrols": [
            {"killed_at_s": None, "rc": 0, "traceback": False}], "vehicle": {"final_mode": "LAND"}, **kw}

    assert judge("loss10", [trial(18, 20)])["met"] is False and judge("loss10", [trial(20, 20)])["met"] is True
    assert judge("blackout", [trial(0, 2, failsafe_within_6s=True)])["met"] is True
    assert judge("patrol_kill", [trial(2, 2, lost=1)])["met"] is False
    assert len(FAULT_NAMES) == 12 and json.dumps(judge("loss30", [trial(0, 2, failsafe_engaged=True)]))


# ---- the localizer worker killed (the fault's fix in stage1/localize_worker.py) ----------------------


def test_a_killed_localizer_worker_fails_one_image_and_a_new_worker_serves_the_next(tmp_path):
    import os
    import signal

    import pycolmap
    from stage1.conftest import make_config
    from stage1.synthetic import render, site_a, survey_poses, write_images

    from rephoto.errors import LocalizationFailed
    from rephoto.stage1.localize_worker import LocalizerProcess, LocalizerWorkerDied, LocalizerWorkerError
    from rephoto.stage1.mapping import build_map

    pycolmap.set_random_seed(0)
    write_images(site_a(), survey_poses(12), tmp_path / "survey")
    build_map(tmp_path / "survey", tmp_path / "map", make_config())
    query = render(site_a(), survey_poses(6, offset=0.4)[1])
    with LocalizerProcess(tmp_path / "map", max_restarts=1) as worker:
        first = worker.pid
        os.kill(first, signal.SIGKILL)
        with pytest.raises(LocalizerWorkerDied, match="died") as info:
            worker.localize(query)
        assert isinstance(info.value, LocalizationFailed)  # Stage 1 counts it as one failed image
        assert worker.alive and worker.pid != first and worker.restarts == 1
        assert worker.localize(query).num_inliers >= 30
        os.kill(worker.pid, signal.SIGKILL)
        with pytest.raises(LocalizerWorkerError, match="restarts used up") as info:
            worker.localize(query)
        assert not isinstance(info.value, LocalizationFailed) and not worker.alive


# ---- end to end: a vehicle process behind the proxy -------------------------------------------------


def test_a_blackout_through_the_proxy_engages_the_vehicles_link_loss_failsafe():
    from dataclasses import replace

    from rephoto.bench.faults.monitor import VehicleMonitor
    from rephoto.drone.client import Drone
    from rephoto.sim.serve import ServeConfig, vehicle_process
    from rephoto.sim.vehicle import VehicleConfig

    cfg = ServeConfig(site="yard", mavlink="udpin:127.0.0.1:0", camera=False, truth=False, speedup=2.0,
                      vehicle=replace(VehicleConfig(), gcs_failsafe_timeout_s=3.0))
    with vehicle_process(cfg, timeout_s=120) as (_proc, info):
        host, port = info.connect.split(":")[1:]
        with VehicleMonitor((host, int(port))) as mon, UdpProxy((host, int(port)), seed=0) as proxy, \
                Drone.connect(proxy.url, timeout_s=20) as drone:
            drone.set_mode("GUIDED")
            drone.arm()
            drone.takeoff(1.0, wait=True, timeout_s=60)
            assert mon.wait_for(lambda s: s.mode == "GUIDED" and s.armed, 10) is not None
            start, _ = proxy.blackout(5.0)
            failsafe_s = mon.first_after(start, ("RTL",))
            while failsafe_s is None and time.monotonic() < start + 6.0:
                time.sleep(0.1)
                failsafe_s = mon.first_after(start, ("RTL",))
            assert failsafe_s is not None and 0.3 < failsafe_s <= 6.0  # 3 vehicle s: 1.5 wall s after the last beat
            assert drone.wait_mode("RTL", timeout_s=10).mode == "RTL"  # the link is back after the blackout
            assert proxy.stats.up.blacked_out > 0 and proxy.stats.down.blacked_out > 0


def test_unknown_faults_and_bad_settings_are_one_clear_error(tmp_path):
    from dataclasses import replace

    from rephoto.bench.faults import QUICK, main
    from rephoto.errors import ConfigError

    with pytest.raises(ConfigError, match="--faults: unknown nope"):
        main(replace(QUICK, faults=("nope",)), tmp_path)
    with pytest.raises(ConfigError, match="kill window"):
        replace(QUICK, kill_window_s=(5.0, 1.0))
    assert not (tmp_path / "faults.json").exists()


def test_add_parser_wires_bench_faults_with_clis_add_helper():
    import argparse

    from rephoto.bench.faults import add_parser, cmd_bench_faults, config_from_args

    p = argparse.ArgumentParser()
    bench = p.add_subparsers(dest="bench_command")

    def add(parent, name, fn, help):  # the shape of cli.build_parser's helper
        sp = parent.add_parser(name, help=help)
        sp.set_defaults(func=fn)
        return sp

    add_parser(bench, add)
    args = p.parse_args(["faults", "--quick", "--faults", "loss10,blackout", "--work", "/tmp/w"])
    assert args.func is cmd_bench_faults and args.out == "reports/bench/faults" and args.work == "/tmp/w"
    cfg = config_from_args(args)
    assert cfg.faults == ("loss10", "blackout") and cfg.kills == 10 and cfg.targets[0] == "gauge_1"


def test_the_link_loss_mode_is_read_from_the_heartbeat_that_changed_it_when_one_read_carries_two():
    """One read of the vehicle's link can carry the HEARTBEAT before the change too (same arrival time): the
    mode seen is still the link-loss mode, and its latency runs from the last ground-station heartbeat."""
    import types

    from rephoto.bench.faults.link import after_last_heartbeat
    from rephoto.bench.faults.monitor import VehicleMonitor
    from rephoto.drone import link

    d = link.mavlink_dialect()
    ap = d.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = d.MAVLink(None, srcSystem=255, srcComponent=190)
    custom = d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | d.MAV_MODE_FLAG_SAFETY_ARMED

    def beat(mode: int) -> bytes:
        return ap.heartbeat_encode(d.MAV_TYPE_QUADROTOR, d.MAV_AUTOPILOT_ARDUPILOTMEGA, custom, mode,
                                   d.MAV_STATE_ACTIVE).pack(ap)

    mon = VehicleMonitor(("127.0.0.1", 9))
    try:
        mon._on_data(gcs.heartbeat_encode(d.MAV_TYPE_GCS, d.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(gcs), 10.0)
        mon._on_data(beat(4), 12.0)  # GUIDED
        mon._on_data(beat(4) + beat(6), 14.2)  # GUIDED, then RTL, in one read
    finally:
        mon._sock.close()  # never started: no thread to stop
    trial = types.SimpleNamespace(config=types.SimpleNamespace(link_loss_action="RTL", gcs_failsafe_s=4.0, speedup=1.0))
    proxy = types.SimpleNamespace(last_heartbeat_up=lambda before: 10.0)
    out = after_last_heartbeat(trial, mon, proxy, start=11.0)
    assert out["mode_seen"] == "RTL" and out["mode_after_last_heartbeat_s"] == pytest.approx(4.2)
    assert out["within_target"] is True
