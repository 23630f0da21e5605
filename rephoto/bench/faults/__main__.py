"""``python -m rephoto.bench.faults [--quick] [--out DIR] [--faults a,b] [--work DIR]``."""

from __future__ import annotations

import argparse
import logging
import sys

from rephoto.bench.faults import add_arguments, cmd_bench_faults
from rephoto.errors import RephotoError


def main(argv: list[str] | None = None) -> int:
    p = add_arguments(argparse.ArgumentParser(prog="python -m rephoto.bench.faults",
                                              description="inject faults on loopback into real patrols"))
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return cmd_bench_faults(args)
    except RephotoError as e:
        print(f"rephoto: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
