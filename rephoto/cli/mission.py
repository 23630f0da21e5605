"""``rephoto mission``: check mission files, print the mission JSON Schema."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from rephoto.cli._common import add
from rephoto.errors import RephotoError


def cmd_mission_validate(args: argparse.Namespace) -> int:
    """Every file is checked; every problem is one ``file:line: field: message`` line on stderr; exit 2 if any."""
    from rephoto.mission import MissionError, load_mission

    failed = False
    for path in args.missions:
        try:
            m = load_mission(path)
        except MissionError as e:
            print("\n".join(e.errors), file=sys.stderr)
            failed = True
        except RephotoError as e:  # an unreadable file: the message names it
            print(e, file=sys.stderr)
            failed = True
        else:
            print(f"{path}: ok ({m.site.kind} site {m.site.name!r}, {len(m.targets)} targets)")
    return 2 if failed else 0


def cmd_mission_schema(args: argparse.Namespace) -> int:
    from rephoto.mission import mission_json_schema

    text = json.dumps(mission_json_schema(), indent=2) + "\n"
    if args.out:
        Path(args.out).write_text(text)
    else:
        print(text, end="")
    return 0


def register(sub: Any) -> None:
    """``mission validate|schema``."""
    mission = sub.add_parser("mission", help="patrol missions").add_subparsers(dest="mission_command", required=True)
    mv = add(mission, "validate", cmd_mission_validate, "check mission files (schema, names, files)")
    mv.add_argument("missions", nargs="+")
    ms = add(mission, "schema", cmd_mission_schema, "print the mission JSON Schema (for editors)")
    ms.add_argument("--out", default=None)
