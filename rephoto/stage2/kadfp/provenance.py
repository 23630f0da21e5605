"""How a checkpoint was trained: a summary of its loss log, kept in the weights and as TRAINING.md."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

LOSS_TERMS = ("bit", "kp", "sed", "total")


def loss_summary(log_path: str | Path, window: int = 100) -> dict[str, Any]:
    """Steps, summed step seconds, and the mean of each loss term over the first and last ``window`` steps."""
    p = Path(log_path)
    recs = [json.loads(ln) for ln in p.read_text().splitlines() if ln.strip()] if p.is_file() else []
    if not recs:
        return {"steps": 0, "compute_s": 0.0, "first": {}, "last": {}}

    def mean(rows: list[dict[str, Any]]) -> dict[str, float]:
        return {k: round(sum(float(r[k]) for r in rows) / len(rows), 3) for k in LOSS_TERMS if k in rows[0]}

    return {"steps": int(recs[-1]["step"]), "compute_s": round(sum(float(r.get("seconds", 0.0)) for r in recs), 1),
            "first": mean(recs[:window]), "last": mean(recs[-window:]), "window": min(window, len(recs))}


def training_markdown(record: dict[str, Any]) -> str:
    """TRAINING.md for shipped weights, from the record stored in them."""
    s = record.get("loss", {})
    lines = [
        "# KADFP weights: how they were trained",
        "",
        f"- **Command:** `{record.get('command') or '(not recorded)'}`",
        f"- **Data:** {', '.join(f'`{d}`' for d in record.get('data', [])) or '(not recorded)'}",
        f"- **Preset:** `{record.get('preset', '?')}`; {record.get('parameters', '?')} parameters; "
        f"{record.get('size_mb', '?')} MB",
        f"- **Steps:** {s.get('steps', '?')}; **wall time:** {record.get('wall', '(not recorded)')}; "
        f"compute inside the steps {s.get('compute_s', '?')} s",
        f"- **Machine:** {record.get('machine', '(not recorded)')}",
        "",
        f"Mean loss terms (final GRU iteration) over the first and last {s.get('window', '?')} steps:",
        "",
        "| term | first | last |",
        "|---|---|---|",
    ]
    lines += [f"| {k} | {s.get('first', {}).get(k, '')} | {s.get('last', {}).get(k, '')} |" for k in LOSS_TERMS]
    if record.get("note"):
        lines += ["", record["note"]]
    return "\n".join(lines) + "\n"
