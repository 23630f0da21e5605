"""The radio between the ground station and the vehicle: each packet late by the preset's one-way delay.

``radio_link(connect, delay_s, jitter_s, seed)`` wraps a vehicle's ground-station URL (``udpout:`` for our
vehicle, ``tcp:`` for the firmware's SERIAL1) in a relay (``rephoto.netem``'s UDP or TCP proxy: whole
MAVLink frames) that holds every packet, both ways, ``delay_s`` plus a uniform draw in [0, ``jitter_s``], and
yields the URL a ground station connects to instead. Without delay it yields ``connect`` itself. Commands,
their acknowledgements and telemetry all come late, as over a real telemetry radio
(``FlightConditions.link_delay_s``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from rephoto.errors import ConfigError


@contextlib.contextmanager
def radio_link(connect: str, delay_s: float, jitter_s: float = 0.0, seed: int = 0) -> Iterator[str]:
    """The URL to connect to for a link ``delay_s`` (+ U(0, ``jitter_s``)) late each way; ``connect`` without."""
    if delay_s <= 0 and jitter_s <= 0:
        yield connect
        return
    from rephoto.netem.tcp_proxy import TcpProxy
    from rephoto.netem.udp_proxy import Impairment, UdpProxy

    scheme, _, rest = connect.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in ("udpout", "tcp") or not port.isdigit():
        raise ConfigError(f"radio link: expected udpout:HOST:PORT or tcp:HOST:PORT, got {connect!r}")
    impair = Impairment(delay_s=delay_s, jitter_s=jitter_s)
    proxy_type = UdpProxy if scheme == "udpout" else TcpProxy
    with proxy_type((host, int(port)), impair, seed=seed, poll_s=0.005) as proxy:
        yield proxy.url


__all__ = ["radio_link"]
