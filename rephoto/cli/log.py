"""``rephoto log``: flight logs (MCAP)."""

from __future__ import annotations

import argparse
from typing import Any

from rephoto.cli._common import add


def cmd_log_summary(args: argparse.Namespace) -> int:
    from rephoto.flightlog import format_summary, summarize

    print(format_summary(summarize(args.file)))
    return 0


def register(sub: Any) -> None:
    """``log summary``."""
    lg = sub.add_parser("log", help="flight logs (MCAP)").add_subparsers(dest="log_command", required=True)
    add(lg, "summary", cmd_log_summary, "topics, schemas and counts of an MCAP flight log").add_argument("file")
