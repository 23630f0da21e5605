"""``rephoto align --pairs FILE.csv --out DIR``: many pairs, one model load.

The pairs file is CSV with a header: ``target,current`` and, optionally, ``name`` (the pair's output
folder; default ``pair_<line>``) and ``target_intrinsics`` / ``current_intrinsics`` (``"fx,fy,cx,cy"``,
both or neither). Relative image paths are read from the pairs file's folder. Every line is checked,
and every image read, before the model is loaded: a bad line is one error naming ``FILE:line: field``.

``DIR/NAME/`` holds what ``rephoto align`` writes for one pair; ``DIR/pairs.csv`` one row per pair
(aligned, reason, E_kpa, key flows, seconds) and ``DIR/batch.json`` the model's load time and the
per-pair wall time (median), which is what a batch costs once the model is in memory.
"""

from __future__ import annotations

import csv
import json
import math
import re
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rephoto.errors import InputFileError
from rephoto.stage2.align import align_loaded
from rephoto.stage2.imageio import read_rgb
from rephoto.stage2.keyflow import KeyFlowConfig
from rephoto.stage2.methods import KADFPInferenceConfig, make_method

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
_COLUMNS = ("name", "target", "current", "target_intrinsics", "current_intrinsics")


@dataclass(frozen=True)
class Pair:
    line: int
    name: str
    target: Path
    current: Path
    K_target: list[list[float]] | None
    K_current: list[list[float]] | None


def _intrinsics(text: str, where: str) -> list[list[float]] | None:
    if not text.strip():
        return None
    try:
        fx, fy, cx, cy = (float(v) for v in re.split(r"[,\s]+", text.strip()))
    except ValueError:
        raise InputFileError(f"{where}: expected 'fx,fy,cx,cy', got {text!r}") from None
    if not (all(math.isfinite(v) for v in (fx, fy, cx, cy)) and fx > 0 and fy > 0):
        raise InputFileError(f"{where}: focal lengths must be > 0 and all finite, got {text!r}")
    return [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]


def _pair(row: dict[str, str], line: int, path: Path) -> Pair:
    def field(name: str) -> str:
        return (row.get(name) or "").strip()

    for col in ("target", "current"):
        if not field(col):
            raise InputFileError(f"{path}:{line}: {col}: missing")
    name = field("name") or f"pair_{line}"
    if not _NAME.match(name):
        raise InputFileError(f"{path}:{line}: name: {name!r} is not a folder name (letters, digits, _ . -)")
    images = {col: (path.parent / field(col)) for col in ("target", "current")}
    for col, image in images.items():
        if not image.is_file():
            raise InputFileError(f"{path}:{line}: {col}: no such image {image}")
    Ks = [_intrinsics(field(c), f"{path}:{line}: {c}") for c in ("target_intrinsics", "current_intrinsics")]
    if (Ks[0] is None) != (Ks[1] is None):
        raise InputFileError(f"{path}:{line}: target_intrinsics, current_intrinsics: give both or neither")
    return Pair(line, name, images["target"], images["current"], Ks[0], Ks[1])


def read_pairs(path: str | Path) -> list[Pair]:
    """The pairs of a pairs file, every line checked (InputFileError naming ``FILE:line: field``)."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
            header = list(rows[0].keys()) if rows else []
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise InputFileError(f"{path}: cannot read the pairs file: {e}") from None
    unknown = [c for c in header if c not in _COLUMNS]
    if unknown or not {"target", "current"} <= set(header):
        raise InputFileError(f"{path}:1: header: expected columns target,current[,name,target_intrinsics,"
                             f"current_intrinsics], got {','.join(map(str, header)) or 'nothing'}")
    pairs = [_pair(row, i + 2, path) for i, row in enumerate(rows)]
    seen: dict[str, int] = {}
    for p in pairs:
        if p.name in seen:
            raise InputFileError(f"{path}:{p.line}: name: {p.name!r} again (line {seen[p.name]})")
        seen[p.name] = p.line
    return pairs


def _load(pair: Pair) -> tuple[np.ndarray, np.ndarray]:
    try:
        return read_rgb(pair.target), read_rgb(pair.current)
    except InputFileError as e:
        raise InputFileError(f"line {pair.line}: {e}") from None


def align_pairs(
    pairs_path: str | Path,
    out_dir: str | Path,
    method: str = "kadfp",
    checkpoint: str | Path | None = None,
    cfg: KeyFlowConfig | None = None,
    kadfp: KADFPInferenceConfig | None = None,
) -> dict[str, Any]:
    """Align every pair of ``pairs_path`` into ``out_dir`` with one loaded model; the batch summary."""
    pairs = read_pairs(pairs_path)
    for p in pairs:  # every image decodes before the model loads (read again below: memory stays one pair)
        _load(p)
    t0 = time.perf_counter()
    flow_method = make_method(method, checkpoint, kadfp)
    load_s = time.perf_counter() - t0
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for pair in pairs:
        t = time.perf_counter()
        target, current = _load(pair)
        res = align_loaded(flow_method, target, current, out / pair.name, cfg, paths=(pair.target, pair.current),
                           checkpoint=checkpoint, K_target=pair.K_target, K_current=pair.K_current)
        rows.append({"name": pair.name, "target": str(pair.target), "current": str(pair.current),
                     "aligned": res.aligned, "reason": res.reason,
                     "e_kpa": None if math.isnan(res.e_kpa) else round(res.e_kpa, 4),
                     "n_keyflow": res.n_keyflow, "seconds": round(time.perf_counter() - t, 4)})
    _write_rows(out / "pairs.csv", rows)
    walls = [r["seconds"] for r in rows]
    summary = {"pairs": len(rows), "aligned": sum(r["aligned"] for r in rows), "method": flow_method.name,
               "model_load_s": round(load_s, 3),
               "median_pair_s": round(statistics.median(walls), 4) if walls else None,
               "checkpoint": None if checkpoint is None else str(checkpoint), "rows": rows}
    (out / "batch.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    cols = ["name", "target", "current", "aligned", "reason", "e_kpa", "n_keyflow", "seconds"]
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
