"""The radio's delay: every packet late both ways by the preset's figure, over real sockets."""

import socket
import time

import pytest

from rephoto.errors import ConfigError
from rephoto.sim.conditions import conditions
from rephoto.sim.radio import radio_link


def _heartbeat() -> bytes:
    from pymavlink.dialects.v20 import common

    mav = common.MAVLink(None, srcSystem=255, srcComponent=190)
    return mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav)


def test_packets_cross_the_radio_late_both_ways():
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.settimeout(2.0)
    with radio_link(f"udpout:127.0.0.1:{vehicle.getsockname()[1]}", 0.05, 0.0, seed=1) as url:
        assert url.startswith("udpout:127.0.0.1:") and not url.endswith(str(vehicle.getsockname()[1]))
        gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        gcs.settimeout(2.0)
        host, port = url.removeprefix("udpout:").rsplit(":", 1)
        t0 = time.monotonic()
        gcs.sendto(_heartbeat(), (host, int(port)))
        data, peer = vehicle.recvfrom(65535)
        up = time.monotonic() - t0
        vehicle.sendto(data, peer)
        gcs.recvfrom(65535)
        both = time.monotonic() - t0
        gcs.close()
    vehicle.close()
    assert 0.045 <= up < 0.3 and both >= 0.095


def test_no_delay_is_no_relay_and_a_bad_url_names_itself():
    with radio_link("udpout:127.0.0.1:5", 0.0) as url:
        assert url == "udpout:127.0.0.1:5"
    with pytest.raises(ConfigError, match="radio link: expected"), radio_link("serial:/dev/ttyUSB0", 0.05):
        pass
    assert conditions("paper").link_delay_s > 0 and conditions("calm").link_delay_s == 0
    with pytest.raises(ConfigError, match="link delay"):
        type(conditions("paper"))("x", conditions("paper").indoor, conditions("paper").outdoor, link_delay_s=2.0)
