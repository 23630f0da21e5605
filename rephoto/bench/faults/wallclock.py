"""Run the ``rephoto`` command line with its wall clock jumped: ``time.time``, ``time.time_ns``,
``time.gmtime``, ``time.localtime`` and ``time.strftime`` (with no time given) read ``offset_s`` off
from ``at_s`` seconds after start. ``time.monotonic`` is left alone (it cannot jump), and so are
clocks read in C (``datetime.now``, file modification times): this is the wall clock as the Python
code of the patrol sees it.

``python -m rephoto.bench.faults.wallclock --at-s 2 --offset-s -86400 -- patrol --mission M.yaml``
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence


def install(at_s: float, offset_s: float) -> None:
    """Patch the ``time`` module's wall-clock readers of this process (see the module doc)."""
    real_time, real_time_ns = time.time, time.time_ns
    real_gmtime, real_localtime, real_strftime = time.gmtime, time.localtime, time.strftime
    t0 = time.monotonic()

    def off() -> float:
        return offset_s if time.monotonic() - t0 >= at_s else 0.0

    def fake_time() -> float:
        return real_time() + off()

    def fake_time_ns() -> int:
        return real_time_ns() + int(off() * 1e9)

    def fake_gmtime(secs: float | None = None) -> time.struct_time:
        return real_gmtime(fake_time() if secs is None else secs)

    def fake_localtime(secs: float | None = None) -> time.struct_time:
        return real_localtime(fake_time() if secs is None else secs)

    def fake_strftime(fmt: str, t: time.struct_time | None = None) -> str:
        return real_strftime(fmt, fake_localtime() if t is None else t)

    time.time, time.time_ns = fake_time, fake_time_ns
    time.gmtime, time.localtime, time.strftime = fake_gmtime, fake_localtime, fake_strftime


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rephoto.bench.faults.wallclock")
    p.add_argument("--at-s", type=float, default=0.0)
    p.add_argument("--offset-s", type=float, required=True)
    p.add_argument("rest", nargs=argparse.REMAINDER)
    args = p.parse_args(argv)
    rest = args.rest[1:] if args.rest[:1] == ["--"] else args.rest
    install(args.at_s, args.offset_s)
    from rephoto.cli import main as cli_main

    return int(cli_main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
