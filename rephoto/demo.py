"""`make demo`: a patrol of missions/demo-indoor.yaml on the simulator, end to end, and its report.

The mission has three targets photographed at noon and re-captured at dusk after two injected scene
changes (graffiti on a wall, a workbench removed). The first run builds the site's patrol map (a
survey flight, SfM, the drone-frame calibration flight, the target photos registered) into the data
folder (``data/`` or ``$REPHOTO_DATA``); later runs reuse it while it is fresh. Then the patrol flies
every target (Stage 1 + Stage 2), archives each aligned pair with its E_kpa and change mask, and
writes the HTML/CSV report.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

log = logging.getLogger(__name__)

DEMO_MISSION = Path(__file__).resolve().parents[1] / "missions" / "demo-indoor.yaml"


def main(out: Path, *, mission: Path | None = None, data: Path | None = None) -> int:
    """Run the demo patrol; the report goes under ``out``. Returns 0 when every target was flown."""
    from rephoto.mission import load_mission
    from rephoto.patrol import run_patrol
    from rephoto.sitemap import data_root, map_status

    mission = Path(mission or DEMO_MISSION)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    m = load_mission(mission)
    status = map_status(m, data)
    print(f"demo: mission {m.name} ({len(m.targets)} targets, {m.sim.target_lighting if m.sim else 'noon'} target "
          f"photos, patrol at {m.sim.lighting if m.sim else 'noon'}, changes: "
          f"{', '.join(m.sim.changes) if m.sim else 'none'})")
    print(f"demo: map: {status.reason}" + ("" if status.fresh else " -> building it (survey, SfM, calibration)"))
    res = run_patrol(mission, root=data, reports=out)
    total = time.monotonic() - t0
    summary = {"patrol_id": res.patrol_id, "status": res.status, "report": str(res.report), "index": str(res.index),
               "archive": str(res.archive_root), "data": str(data_root(data)), "rows": res.rows, "total_s": total}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    for r in res.rows:
        print(f"  {r['target_id']:<10} {r['status']:<8} E_kpa stage1 {_f(r.get('e_kpa_stage1'))} -> final "
              f"{_f(r.get('e_kpa_final'))} px; change {_f(r.get('change_score'), 3)} in {r.get('n_regions') or 0} "
              f"regions")
    print(f"demo: patrol {res.patrol_id} {res.status} in {total:.0f} s")
    print(f"demo: report: {res.report}")
    print(f"demo: index of all patrols: {res.index}; archive: {res.archive_root}")
    return 0 if all(r["status"] in ("ok", "failed") for r in res.rows) else 1


def _f(v: object, digits: int = 2) -> str:
    try:
        x = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return "-"
    return "-" if x != x else f"{x:.{digits}f}"
