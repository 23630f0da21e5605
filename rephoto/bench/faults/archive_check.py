"""Re-read a patrol archive after a fault and prove nothing archived was lost.

``check_archive(root)`` reads every archived entry back: meta.json parses, every file its ``files``
lists exists and decodes (PNG -> an image, ``.npy`` -> an array, ``.csv`` -> N×4 numbers, ``.json``
-> JSON), ``Archive.load_target`` succeeds, and the index table on disk (``index.csv``, read as it is,
before ``Archive.index()`` would repair it) has exactly one row per entry folder. It returns the
problems found (an empty list: all whole) and a fingerprint of each entry.

``lost(before, after)`` compares two fingerprints: an entry present before a fault that is missing
after it, or whose files changed, is lost (a ``skipped`` entry may be replaced: the patrol re-flies
those on resume).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd

from rephoto.archive import Archive
from rephoto.errors import RephotoError


@dataclass
class ArchiveCheck:
    """What re-reading an archive found."""

    entries: dict[str, dict[str, Any]] = field(default_factory=dict)  # "patrol/target" -> {status, digest, files}
    problems: list[str] = field(default_factory=list)
    leftovers: list[str] = field(default_factory=list)  # .tmp-/.old- folders of interrupted writes
    index_rows: int = 0
    index_repaired: list[str] = field(default_factory=list)  # index.csv mismatches that Archive.index() fixed

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "ok": self.ok}


def _read_file(path: Path) -> str | None:
    """None when ``path`` reads back as what its name says, else what is wrong with it."""
    try:
        data = path.read_bytes()
    except OSError as e:
        return f"unreadable ({e.strerror})"
    suffix = path.suffix.lower()
    try:
        if suffix == ".png":
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            if img is None or img.size == 0:
                return "PNG does not decode"
        elif suffix == ".npy":
            import io

            np.load(io.BytesIO(data), allow_pickle=False)
        elif suffix == ".json":
            json.loads(data)
        elif suffix == ".csv":
            text = data.decode()
            rows = [r for r in text.splitlines()[1:] if r.strip()]
            if any(len(r.split(",")) != 4 for r in rows):
                return "CSV rows are not 4 numbers"
            [float(v) for r in rows for v in r.split(",")]
    except (ValueError, UnicodeDecodeError, EOFError) as e:
        return f"does not parse ({type(e).__name__}: {e})"
    return None


def _check_entry(ar: Archive, pid: str, tid: str, d: Path) -> tuple[dict[str, Any], list[str]]:
    where = f"{pid}/{tid}"
    problems: list[str] = []
    digest = hashlib.sha256()
    try:
        meta = json.loads((d / "meta.json").read_text())
    except (OSError, ValueError) as e:
        return {"status": None, "digest": "", "files": []}, [f"{where}: meta.json unreadable ({e})"]
    files = meta.get("files", {})
    if not isinstance(files, dict):
        return {"status": meta.get("status"), "digest": "", "files": []}, [f"{where}: meta.files is not a mapping"]
    for name in sorted(files.values()):
        p = d / name
        if not p.is_file():
            problems.append(f"{where}: {name} listed in meta.json but missing")
            continue
        why = _read_file(p)
        if why is not None:
            problems.append(f"{where}: {name} {why}")
        digest.update(name.encode() + p.read_bytes())
    digest.update((d / "meta.json").read_bytes())
    try:
        ar.load_target(pid, tid)
    except (RephotoError, OSError, ValueError, KeyError) as e:
        problems.append(f"{where}: load_target failed ({type(e).__name__}: {e})")
    return {"status": meta.get("status"), "digest": digest.hexdigest(), "files": sorted(files.values())}, problems


def _raw_index(ar: Archive) -> tuple[set[tuple[str, str]], int, list[str]]:
    if not ar.index_path.is_file():
        return set(), 0, []
    try:
        df = pd.read_csv(ar.index_path, dtype=str, keep_default_na=False)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
        return set(), 0, [f"index.csv unreadable ({e})"]
    if not {"patrol_id", "target_id"} <= set(df.columns):
        return set(), 0, ["index.csv lacks patrol_id/target_id"]
    keys = list(zip(df.patrol_id, df.target_id, strict=True))
    dup = sorted({k for k in keys if keys.count(k) > 1})
    return set(keys), len(df), [f"index.csv: row {p}/{t} appears twice" for p, t in dup]


def check_archive(root: str | Path) -> ArchiveCheck:
    """See the module doc."""
    ar = Archive(root)
    out = ArchiveCheck()
    on_disk: set[tuple[str, str]] = set()
    for pid in ar.patrols():
        base = ar.patrol_dir(pid) / "targets"
        for d in sorted(base.iterdir()) if base.is_dir() else ():
            if d.name.startswith("."):
                out.leftovers.append(f"{pid}/{d.name}")
                continue
            if not (d / "meta.json").is_file():
                out.problems.append(f"{pid}/{d.name}: entry folder without meta.json")
                continue
            on_disk.add((pid, d.name))
            entry, problems = _check_entry(ar, pid, d.name, d)
            out.entries[f"{pid}/{d.name}"] = entry
            out.problems += problems
    rows, out.index_rows, problems = _raw_index(ar)
    out.problems += problems
    mismatch = _mismatch(on_disk, rows)
    if mismatch and not problems:  # what the next reader would see: Archive.index() repairs the table
        try:
            ar.index()
        except (RephotoError, OSError) as e:
            out.problems.append(f"index repair failed ({type(e).__name__}: {e})")
        rows, out.index_rows, problems = _raw_index(ar)
        out.problems += problems
        left = _mismatch(on_disk, rows)
        out.index_repaired = [m for m in mismatch if m not in left]
        mismatch = left
    out.problems += mismatch
    return out


def _mismatch(on_disk: set[tuple[str, str]], rows: set[tuple[str, str]]) -> list[str]:
    return ([f"index.csv lacks the row of {p}/{t}" for p, t in sorted(on_disk - rows)]
            + [f"index.csv has a row for {p}/{t} with no entry folder" for p, t in sorted(rows - on_disk)])


def lost(before: ArchiveCheck, after: ArchiveCheck) -> list[str]:
    """Entries of ``before`` missing or changed in ``after`` (a replaced ``skipped`` entry is fine)."""
    out = []
    for key, entry in before.entries.items():
        now = after.entries.get(key)
        if now is None:
            out.append(f"{key}: missing after the fault")
        elif now["digest"] != entry["digest"] and entry["status"] != "skipped":
            out.append(f"{key}: changed after the fault")
    return out


__all__ = ["ArchiveCheck", "check_archive", "lost"]
