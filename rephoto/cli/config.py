"""``rephoto config show``: the settings a patrol flies, each with where it came from."""

from __future__ import annotations

import argparse
import json
from typing import Any

from rephoto.cli._common import add


def cmd_config_show(args: argparse.Namespace) -> int:
    from rephoto.patrol import PatrolConfig
    from rephoto.settings import effective, format_settings

    rows = effective(args.mission, data=args.data, reports=args.reports, vehicle=args.vehicle, patrol=PatrolConfig())
    if args.json:
        print(json.dumps([{"name": r.name, "value": r.value, "source": r.source} for r in rows], indent=2,
                         default=str))
    else:
        print(format_settings(rows))
    return 0


def register(sub: Any) -> None:
    """``config show``."""
    config = sub.add_parser("config", help="a patrol's settings").add_subparsers(dest="config_command", required=True)
    cs = add(config, "show", cmd_config_show,
             "every setting `rephoto patrol` flies with these flags, its value and where it came from "
             "(default, mission FILE:LINE, environment, flag)")
    cs.add_argument("--mission", required=True)
    cs.add_argument("--data", default=None, help="as for patrol")
    cs.add_argument("--reports", default=None, help="as for patrol")
    cs.add_argument("--vehicle", default=None, help="as for patrol")
    cs.add_argument("--json", action="store_true", help="a JSON list of {name, value, source}")
