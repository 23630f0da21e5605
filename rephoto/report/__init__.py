"""Patrol reports: a self-contained HTML page per patrol, a CSV summary, and an index across patrols.

``build_report(archive_root, patrol_id, out_dir)`` and ``build_index(archive_root, out_dir)`` are
what ``rephoto report`` calls (``build_for(run, archive_root, out_dir)`` picks by RUN: a patrol id,
``latest``, ``all`` or an archive folder); ``build_all`` does every patrol and the index.
"""

from rephoto.report.csv import summary_rows, write_summary_csv
from rephoto.report.html import ReportConfig, build_all, build_for, build_index, build_report

__all__ = [
    "ReportConfig",
    "build_all",
    "build_for",
    "build_index",
    "build_report",
    "summary_rows",
    "write_summary_csv",
]
