"""The fault bench's parts for the firmware's TCP telemetry port, on plain sockets: MAVLink frames cut from a
byte stream, the TCP proxy dropping whole frames with a fixed seed, its blackout, the heartbeats it passes
up, a dead vehicle leaving the ground station's side open, and the command line's firmware options."""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import threading
import time

import pytest

from rephoto.drone import link
from rephoto.netem.frames import Framer, msg_id
from rephoto.netem.tcp_proxy import TcpProxy
from rephoto.netem.udp_proxy import Impairment


def _frames(n: int, start: int = 0) -> list[bytes]:
    """n MAVLink 2 frames: HEARTBEATs carrying their index in custom_mode, every third a SYSTEM_TIME."""
    d = link.mavlink_dialect()
    mav = d.MAVLink(None, srcSystem=255, srcComponent=190)
    out = []
    for i in range(start, start + n):
        if i % 3 == 2:
            out.append(bytes(d.MAVLink_system_time_message(i, i).pack(mav)))
        else:
            out.append(bytes(d.MAVLink_heartbeat_message(6, 8, 0, i, 4, 3).pack(mav)))
    return out


def _indices(data: bytes) -> list[int]:
    d = link.mavlink_dialect()
    parser = d.MAVLink(None)
    parser.robust_parsing = True
    msgs = parser.parse_buffer(data) or []
    return [m.custom_mode if m.get_type() == "HEARTBEAT" else m.time_boot_ms for m in msgs]


def test_framer_cuts_frames_across_chunks_and_skips_garbage():
    frames = _frames(9)
    stream = b"\x00junk" + b"".join(frames)
    f = Framer()
    got = []
    for i in range(0, len(stream), 7):  # arbitrary chunk boundaries
        got += f.feed(stream[i:i + 7])
    assert got == frames and f.skipped == 5
    assert [msg_id(x) for x in got[:3]] == [0, 0, 2]
    v1 = bytes([0xFE, 0, 0, 1, 1, 0, 0, 0])  # a MAVLink 1 HEARTBEAT-shaped frame, empty payload
    assert Framer().feed(v1 + b"\xfe\x05") == [v1] and msg_id(v1) == 0


class Vehicle:
    """A TCP 'vehicle': accepts one connection, records what arrives, can send and close."""

    def __init__(self) -> None:
        self.listen = socket.create_server(("127.0.0.1", 0))
        self.addr = self.listen.getsockname()
        self.got = bytearray()
        self.conn: socket.socket | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        self.listen.settimeout(10)
        try:
            self.conn, _ = self.listen.accept()
        except OSError:
            return
        self.conn.settimeout(0.05)
        while True:
            try:
                data = self.conn.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            self.got += data

    def close(self) -> None:
        for s in (self.conn, self.listen):
            if s is not None:
                s.close()


def _gcs(proxy: TcpProxy) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", proxy.port), timeout=5)
    s.settimeout(0.5)
    return s


def _wait(pred, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


def _relay_with_loss(seed: int) -> list[int]:
    veh = Vehicle()
    with TcpProxy(veh.addr, Impairment(drop=0.3), seed=seed) as proxy:
        gcs = _gcs(proxy)
        for f in _frames(300):
            gcs.sendall(f)
        assert _wait(lambda: proxy.stats.up.received == 300)
        time.sleep(0.2)
        gcs.close()
    veh.close()
    return _indices(bytes(veh.got))


def test_tcp_proxy_drops_whole_frames_and_the_seed_fixes_which():
    a, b, c = _relay_with_loss(1), _relay_with_loss(1), _relay_with_loss(2)
    assert a == b and a != c  # seeded
    assert 150 < len(a) < 250 and a == sorted(a)  # ~30 % of whole frames gone; the rest parse, in order
    assert len(set(range(300)) - set(a)) == 300 - len(a)


def test_tcp_proxy_blackout_counts_heartbeats_up_and_a_dead_vehicle_leaves_the_ground_station_open():
    veh = Vehicle()
    with TcpProxy(veh.addr, seed=0) as proxy:
        gcs = _gcs(proxy)
        gcs.sendall(b"".join(_frames(3)))  # 2 HEARTBEATs, 1 SYSTEM_TIME
        assert _wait(lambda: len(proxy.heartbeats_up) == 2)
        start, end = proxy.blackout(0.5)
        gcs.sendall(b"".join(_frames(3, start=3)))
        assert _wait(lambda: proxy.stats.up.blacked_out == 3)
        assert proxy.last_heartbeat_up(end + 10) < start  # the last one up came before the blackout
        time.sleep(max(0.0, end - time.monotonic()) + 0.05)
        gcs.sendall(_frames(1, start=6)[0])
        assert _wait(lambda: _indices(bytes(veh.got)) == [0, 1, 2, 6])
        assert veh.conn is not None
        veh.conn.sendall(_frames(1, start=9)[0])  # down, then the vehicle dies
        assert _indices(gcs.recv(4096)) == [9]
        veh.close()
        assert _wait(lambda: proxy.vehicle_closed == 1)
        gcs.sendall(_frames(1, start=10)[0])  # into the void: no error, no close
        with pytest.raises(TimeoutError):
            gcs.recv(4096)
        gcs.close()


def test_firmware_options_are_checked_before_anything_starts(tmp_path):
    from rephoto.bench.faults import add_parser, config_from_args
    from rephoto.errors import ConfigError, FirmwareError

    p = argparse.ArgumentParser()
    sub = p.add_subparsers()
    add_parser(sub, lambda parent, name, fn, help: parent.add_parser(name, help=help))
    cfg = config_from_args(p.parse_args(["faults", "--quick"]))
    assert (cfg.autopilot, cfg.speedup, cfg.sitl) == ("rephoto", 1.0, None)
    assert config_from_args(p.parse_args(["faults", "--trials", "5"])).trials == 5
    with pytest.raises(ConfigError, match="trials"):
        config_from_args(p.parse_args(["faults", "--trials", "0"]))
    with pytest.raises(FirmwareError, match="not found"):
        config_from_args(p.parse_args(["faults", "--autopilot", "ardupilot", "--sitl", str(tmp_path / "nope")]))
    with pytest.raises(ConfigError, match="--autopilot"):
        config_from_args(argparse.Namespace(quick=True, faults="", seed=0, autopilot="px4", sitl=None, speedup=1.0,
                                            fs_gcs_timeout=None, trials=None))
    r = subprocess.run([sys.executable, "-m", "rephoto.cli", "bench", "faults", "--autopilot", "ardupilot",
                        "--sitl", str(tmp_path / "nope"), "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "nope" in r.stderr, r.stderr
    assert not (tmp_path / "out").exists()
