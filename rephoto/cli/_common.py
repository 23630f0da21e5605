"""What every command group shares: number parsing for options, the ``add`` helper that registers one
sub-command, and COLMAP's verbosity. Light on purpose: every group imports it to build its parser."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import Any

from rephoto.errors import ConfigError

Command = Callable[[argparse.Namespace], int]


def add(parent: Any, name: str, fn: Command, help: str) -> argparse.ArgumentParser:
    """Register sub-command ``name`` of ``parent`` (a subparsers action), run by ``fn(args)``.

    Bench modules that define their own options call it too, as ``add_parser(bench, add)``."""
    sp = parent.add_parser(name, help=help, description=help)
    sp.set_defaults(func=fn)
    return sp


def parse_floats(text: str, n: int | tuple[int, ...], field: str) -> list[float]:
    """'1,2,3' -> [1.0, 2.0, 3.0]; ConfigError naming ``field`` when malformed."""
    counts = (n,) if isinstance(n, int) else n
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if not all(math.isfinite(v) for v in values):
        raise ConfigError(f"{field}: numbers must be finite, got {text!r}")
    if len(values) not in counts:
        want = " or ".join(str(c) for c in counts)
        raise ConfigError(f"{field}: expected {want} comma-separated numbers, got {text!r}")
    return values


def positive(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return v


def quiet_colmap(args: argparse.Namespace) -> None:
    """COLMAP's own logging only with ``-vv``."""
    from rephoto.stage1.features import set_colmap_verbosity

    set_colmap_verbosity(args.verbose >= 2)
