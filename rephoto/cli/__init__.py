"""The `rephoto` command line. Each command imports its machinery lazily so `--help` stays fast.

One module per command group registers its sub-commands (``register(sub)``) with argparse-level
imports only, and imports what a command runs inside the command's function; building the parser
imports no benchmark, torch, OpenCV or pycolmap (a test checks it). To add a sub-command, add it to
its group's ``register`` (``add(parent, name, cmd_fn, help)``); a new group is a module with a
``register(sub)`` added to ``GROUPS``.

A RephotoError becomes one line on stderr and exit status 2, with no traceback.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rephoto.cli import align, bench, config, drone, log, mission, patrol, reanalyse, sim
from rephoto.cli import map as map_group
from rephoto.cli._common import add, parse_floats, positive
from rephoto.errors import RephotoError

# in the order `rephoto --help` lists them
GROUPS = (sim, drone, map_group, align, mission, config, log, bench, patrol, reanalyse)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rephoto", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="count", default=0, help="debug logging (-vv: COLMAP's own logging too)")
    p.add_argument("--signing-key-file", default=None, metavar="PATH",
                   help="MAVLink 2 signing key for every link this command opens, and the simulated vehicles it "
                        "starts (64 hex digits or 32 bytes; default $REPHOTO_MAVLINK_KEY(_FILE); never in a mission)")
    sub = p.add_subparsers(dest="command", required=True)
    for group in GROUPS:
        group.register(sub)
    return p


def use_signing_key(path: str) -> None:
    """Check the key file, and hand it to every link and vehicle process of this command (through the environment)."""
    from rephoto.drone import signing

    signing.load_key(path)
    os.environ[signing.KEY_FILE_ENV] = str(Path(path).resolve())
    os.environ.pop(signing.KEY_ENV, None)


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled as Ctrl-C is: every context unwinds, so a vehicle lands and child processes stop."""


def _on_sigterm(signum: int, frame: Any) -> None:
    raise Terminated()


def main(argv: Sequence[str] | None = None) -> int:
    if threading.current_thread() is not threading.main_thread():
        return _main(argv)
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return _main(argv)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _main(argv: Sequence[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    for i in range(len(argv) - 1):  # `sim serve` options belong to the vehicle process's own parser
        if argv[i : i + 2] == ["sim", "serve"]:
            argv = [*argv[: i + 2], "--", *argv[i + 2 :]]
            break
    args = build_parser().parse_args(argv)
    level = logging.DEBUG if args.verbose else logging.INFO
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.signing_key_file:
            use_signing_key(args.signing_key_file)
        return int(args.func(args) or 0)
    except RephotoError as e:
        print(f"rephoto: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a bad --out or input path the command did not check itself
        print(f"rephoto: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        term = isinstance(e, Terminated)
        print(f"rephoto: {'terminated (SIGTERM)' if term else 'interrupted'}", file=sys.stderr)
        return 143 if term else 130


__all__ = ["GROUPS", "Terminated", "add", "build_parser", "main", "parse_floats", "positive", "use_signing_key"]
