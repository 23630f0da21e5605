"""Network emulation on loopback: relays that delay, jitter, drop, duplicate and reorder whole MAVLink frames
(UDP datagrams, or frames cut from a TCP stream). Below both their users: the simulator's radio
(``rephoto.sim.radio``) and the fault benchmarks (``rephoto.bench.faults``)."""
