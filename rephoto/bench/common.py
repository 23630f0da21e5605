"""Shared output format of every benchmark: a JSON file and a markdown table beside it, and the finite-value
statistics their tables report."""

from __future__ import annotations

import contextlib
import functools
import json
import math
import platform
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np


def _fmt(v: Any) -> str:
    if isinstance(v, float | np.floating):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def markdown_table(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None) -> str:
    """Rows of dicts as a GitHub markdown table, columns in the order given (or of the first row)."""
    if not rows:
        return "(no rows)\n"
    cols = list(columns or rows[0].keys())
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    lines += ["| " + " | ".join(_fmt(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


REPO = Path(__file__).resolve().parents[2]


@functools.cache
def git_commit(repo: Path = REPO) -> str:
    """The checkout's commit, short, with ``-dirty`` where tracked files have uncommitted changes; "unknown"
    outside a git checkout. Kept from the first call: ``rephoto bench`` makes it at start, so a run that
    outlasts a commit records the code it imported."""
    try:
        head = subprocess.run(["git", "-C", str(repo), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=5).stdout.strip()
        changed = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                                 capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{head}-dirty" if head and changed else head or "unknown"


def write_results(
    name: str,
    command: str,
    rows: Sequence[dict[str, Any]],
    out_dir: Path,
    *,
    columns: Sequence[str] | None = None,
    extra: dict[str, Any] | None = None,
    commit: str | None = None,
) -> tuple[Path, Path]:
    """Write ``<out_dir>/<name>.json`` and ``<out_dir>/<name>.md``; return both paths.

    ``commit``: the code the run started from (default: HEAD now; a long run should pass the one it
    read at its start, since commits may land while it runs)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = {
        "benchmark": name,
        "command": command,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "commit": commit or git_commit(),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
    }
    json_path = out_dir / f"{name}.json"
    json_path.write_text(json.dumps({**meta, **(extra or {}), "rows": list(rows)}, indent=2, default=float))
    md = f"### {name}\n\n`{command}` ({meta['date']}, commit {meta['commit']})\n\n" + markdown_table(rows, columns)
    md_path = out_dir / f"{name}.md"
    md_path.write_text(md)
    return json_path, md_path


@contextlib.contextmanager
def work_folder(work_dir: Path | None, prefix: str) -> Iterator[Path]:
    """``work_dir`` (kept: its maps are reused by the next run), else a temporary folder removed after."""
    if work_dir is not None:
        yield Path(work_dir)
        return
    tmp = Path(tempfile.mkdtemp(prefix=prefix))
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def median(values: Sequence[float]) -> float:
    """The median of the finite values (None and NaN left out); NaN when there are none."""
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return float(np.median(v)) if v else math.nan


def mean(values: Sequence[float]) -> float:
    """The mean of the finite values (None and NaN left out); NaN when there are none."""
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return float(np.mean(v)) if v else math.nan


def json_default(o: Any) -> Any:
    """``json.dumps``'s ``default`` for benchmark rows: numpy scalars and arrays as numbers and lists, else str."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def skipped_site(site: str, error: Exception, **row: Any) -> dict[str, Any]:
    """The row of a site a benchmark could not run, with why."""
    return {"site": site, **row, "skipped": True, "reason": f"{type(error).__name__}: {error}"}
