"""The CSV summary of one patrol: one row per planned or archived target, missing ones included."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd

from rephoto.archive import INDEX_COLUMNS, Archive

SUMMARY_COLUMNS = (*(c for c in INDEX_COLUMNS if c not in ("archived_utc", "path")), "message")


def summary_rows(archive: Archive, patrol_id: str) -> list[dict[str, Any]]:
    """Rows in the order the patrol planned its targets, then any unplanned archived ones.

    A planned target with no archived entry gets status ``missing``.
    """
    info = archive.patrol_info(patrol_id)
    done = archive.archived_targets(patrol_id)
    order = list(dict.fromkeys([*info.get("targets", []), *sorted(done)]))
    rows = []
    for tid in order:
        if tid in done:
            m = archive.load_meta(patrol_id, tid)
            row = {c: m.get(c) for c in SUMMARY_COLUMNS}
        else:
            row = {c: None for c in SUMMARY_COLUMNS}
            row.update(target_id=tid, name="", status="missing", message="not archived (patrol interrupted?)")
        row.update(patrol_id=patrol_id, mission=info.get("mission", ""), site=info.get("site", ""))
        rows.append(row)
    return rows


def write_summary_csv(archive: Archive, patrol_id: str, path: str | Path) -> Path:
    """Write the patrol's summary CSV (columns ``SUMMARY_COLUMNS``); returns its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    df = pd.DataFrame(summary_rows(archive, patrol_id), columns=list(SUMMARY_COLUMNS))
    tmp = path.with_name(f".{path.name}.tmp")
    df.to_csv(tmp, index=False)
    tmp.replace(path)
    return path
