"""The MAVLink link helpers: URLs, mode mapping, the vehicle-side UDP endpoint, lazy pymavlink."""

import os
import socket
import subprocess
import sys
import time

import pytest

from rephoto.drone import link
from rephoto.errors import ConfigError, LinkError


def test_udp_urls_parse_and_swap_ends():
    assert link.parse_udp_url("udpin:127.0.0.1:14550") == link.UdpUrl("udpin", "127.0.0.1", 14550)
    assert link.parse_udp_url("udp:0.0.0.0:14550").mode == "udpin", "pymavlink's udp: listens"
    assert link.peer_url("udpin:0.0.0.0:14550") == "udpout:127.0.0.1:14550"
    assert link.peer_url("udpout:10.0.0.2:14555") == "udpin:10.0.0.2:14555"
    for bad in ("tcp:127.0.0.1:5760", "udpin:127.0.0.1", "udpin:127.0.0.1:port", "udpin:h:70000"):
        with pytest.raises(ConfigError, match="MAVLink URL"):
            link.parse_udp_url(bad)


def test_mode_requests_for_ardupilot_and_px4():
    d = link.mavlink_dialect()
    params, name = link.mode_request(d.MAV_AUTOPILOT_ARDUPILOTMEGA, d.MAV_TYPE_QUADROTOR, "guided")
    assert params == (float(d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 4.0, 0.0) and name == "GUIDED"
    assert link.mode_request(d.MAV_AUTOPILOT_ARDUPILOTMEGA, d.MAV_TYPE_QUADROTOR, "RTL")[0][1] == 6.0
    assert link.mode_request(d.MAV_AUTOPILOT_ARDUPILOTMEGA, d.MAV_TYPE_QUADROTOR, "LAND")[0][1] == 9.0
    params, name = link.mode_request(d.MAV_AUTOPILOT_PX4, d.MAV_TYPE_QUADROTOR, "GUIDED")
    assert name == "OFFBOARD" and params[1] == 6.0
    with pytest.raises(ConfigError, match="FLY_AWAY"):
        link.mode_request(d.MAV_AUTOPILOT_ARDUPILOTMEGA, d.MAV_TYPE_QUADROTOR, "fly_away")
    assert link.enum_name("MAV_RESULT", d.MAV_RESULT_DENIED) == "MAV_RESULT_DENIED"
    assert link.text_field([104, 105, 0, 120]) == "hi"
    assert link.text_field("abc\x00\x00") == "abc"


def test_server_link_learns_only_valid_peers_and_survives_garbage():
    server = link.UdpServerLink("udpin:127.0.0.1:0")
    d = link.mavlink_dialect()
    port = link.parse_udp_url(server.url).port
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.settimeout(2.0)
    try:
        for data in (b"", b"\xfd", b"\xfd\x09" + bytes(40), b"\xfe\xff" + bytes(300), bytes(range(256))):
            junk.sendto(data, ("127.0.0.1", port))
        enc = d.MAVLink(None, srcSystem=255, srcComponent=190)
        hb = d.MAVLink_heartbeat_message(d.MAV_TYPE_GCS, d.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3).pack(enc)
        gcs.sendto(hb, ("127.0.0.1", port))
        got = []
        end = time.monotonic() + 2.0
        while not got and time.monotonic() < end:
            got = server.recv(0.1)
        assert [m.get_type() for m, _ in got] == ["HEARTBEAT"]
        assert [a[1] for a in server.peers] == [gcs.getsockname()[1]], "the garbage sender is not a peer"
        assert server.bad_packets >= 1
        server.mav.statustext_send(6, b"hello")
        parser = d.MAVLink(None)
        msgs = parser.parse_buffer(gcs.recv(1024))
        assert msgs[0].get_type() == "STATUSTEXT" and link.text_field(msgs[0].text) == "hello"
        assert msgs[0].get_srcSystem() == 1
    finally:
        junk.close()
        gcs.close()
        server.close()


def test_server_link_reports_a_busy_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        with pytest.raises(LinkError, match="cannot listen"):
            link.UdpServerLink(f"udpin:127.0.0.1:{s.getsockname()[1]}")
        with pytest.raises(ConfigError, match="udpin"):
            link.UdpServerLink("udpout:127.0.0.1:14550")
    finally:
        s.close()


def test_importing_link_has_no_side_effects_and_pymavlink_speaks_mavlink2():
    code = (
        "import os, sys; import rephoto.drone.link, rephoto.drone.client, rephoto.sim.autopilot, "
        "rephoto.sim.serve; assert 'MAVLINK20' not in os.environ; "
        "assert not [m for m in sys.modules if m.startswith('pymavlink')]; "
        "from rephoto.drone import link; mu = link.mavutil(); d = link.mavlink_dialect(); "
        "assert mu.mavlink is d and d.WIRE_PROTOCOL_VERSION == '2.0', mu.mavlink; "
        "assert 'MAVLINK20' not in os.environ and 'MAVLINK_DIALECT' not in os.environ"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAVLINK")}
    out = subprocess.run([sys.executable, "-W", "error", "-c", code], capture_output=True, text=True, timeout=60,
                         env=env)
    assert out.returncode == 0, out.stderr[-2000:]


KEY = bytes(range(32))


def test_signing_key_comes_from_a_file_or_the_environment_and_bad_keys_are_config_errors(tmp_path):
    from rephoto.drone import signing

    hex_file, raw_file, bad_file = tmp_path / "k.hex", tmp_path / "k.bin", tmp_path / "bad"
    hex_file.write_text(KEY.hex() + "\n")
    raw_file.write_bytes(KEY)
    bad_file.write_text("abcd")
    assert signing.load_key(hex_file, env={}) == KEY
    assert signing.load_key(raw_file, env={}) == KEY
    assert signing.load_key(None, env={signing.KEY_ENV: KEY.hex()}) == KEY
    assert signing.load_key(None, env={signing.KEY_FILE_ENV: str(raw_file)}) == KEY
    assert signing.load_key(None, env={}) is None
    with pytest.raises(ConfigError, match="bad"):
        signing.load_key(bad_file, env={})
    with pytest.raises(ConfigError, match="missing"):
        signing.load_key(tmp_path / "missing", env={})
    with pytest.raises(ConfigError, match=signing.KEY_ENV):
        signing.load_key(None, env={signing.KEY_ENV: "00" * 31})


def test_a_signing_server_link_takes_only_packets_signed_with_its_key_and_signs_its_own():
    from rephoto.drone import signing

    server = link.UdpServerLink("udpin:127.0.0.1:0", signing_key=KEY)
    d = link.mavlink_dialect()
    port = link.parse_udp_url(server.url).port
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(2.0)

    def heartbeat(key):
        enc = d.MAVLink(None, srcSystem=255, srcComponent=190)
        if key is not None:
            signing.sign(enc, key)
        return d.MAVLink_heartbeat_message(d.MAV_TYPE_GCS, d.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3).pack(enc)

    def received():
        got, end = [], time.monotonic() + 0.5
        while time.monotonic() < end:
            got += server.recv(0.05)
        return [m.get_type() for m, _ in got]

    try:
        for key in (None, bytes(32)):  # unsigned, then signed with another key: refused, no peer learnt
            sock.sendto(heartbeat(key), ("127.0.0.1", port))
            assert received() == []
        assert server.peers == [] and server.rejected_unsigned == 2
        sock.sendto(heartbeat(KEY), ("127.0.0.1", port))
        assert received() == ["HEARTBEAT"] and len(server.peers) == 1
        server.encoder(link.COMP_CAMERA).statustext_send(6, b"signed")
        data = sock.recv(1024)
        strict = d.MAVLink(None)
        signing.verify(strict, KEY)
        msg = strict.parse_buffer(data)[0]
        assert msg.get_type() == "STATUSTEXT" and msg.get_srcComponent() == link.COMP_CAMERA and msg._signed
        wrong = d.MAVLink(None)
        signing.verify(wrong, bytes(32))
        wrong.robust_parsing = True
        assert [m.get_type() for m in wrong.parse_buffer(data)] == ["BAD_DATA"], "another key cannot read it"
    finally:
        sock.close()
        server.close()
