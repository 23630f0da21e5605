"""Self-contained HTML patrol reports (Jinja2, autoescaped) and an index page across patrols.

Everything a page shows is inside the file: photos as downscaled JPEG ``data:`` URIs, plots as
inline SVG, the before/after slider as a few lines of inline JavaScript. No fonts, scripts or styles
are fetched, so a page opens offline and in a mail attachment. Names of targets, sites and missions
go through Jinja2's autoescaping.

Output layout under ``out_dir``::

    index.html                      all patrols, newest first
    <patrol_id>/report.html         one patrol
    <patrol_id>/summary.csv         its CSV summary (rephoto.report.csv)
"""

from __future__ import annotations

import base64
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from markupsafe import Markup, escape

from rephoto.archive import Archive, TargetRecord
from rephoto.errors import InputFileError, check_fields
from rephoto.report.csv import summary_rows, write_summary_csv

log = logging.getLogger(__name__)

_TEMPLATES = Path(__file__).parent / "templates"


@dataclass(frozen=True, kw_only=True)
class ReportConfig:
    image_width: int = 480  # photos are downscaled to this width (pixels) before embedding
    jpeg_quality: int = 82
    plot_width: int = 440
    plot_height: int = 180

    def __post_init__(self) -> None:
        check_fields(self, {"image_width": self.image_width >= 1, "jpeg_quality": 1 <= self.jpeg_quality <= 100,
                            "plot_width": self.plot_width >= 1, "plot_height": self.plot_height >= 1})


def _env():
    import jinja2

    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(_TEMPLATES),
        autoescape=True,  # every template, whatever its extension
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["num"] = _num
    return env


def _num(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float | np.floating):
        return f"{v:.{digits}f}"
    return str(v)


def _is_nan(v: Any) -> bool:
    return v is None or (isinstance(v, float | np.floating) and not math.isfinite(float(v)))


def data_uri(rgb: np.ndarray | None, cfg: ReportConfig = ReportConfig()) -> str | None:
    """uint8 H×W×3 RGB (or H×W grey) -> ``data:image/jpeg;base64,...``, resized to cfg.image_width."""
    if rgb is None:
        return None
    img = rgb if rgb.ndim == 3 else np.dstack([rgb] * 3)
    h, w = img.shape[:2]
    if w != cfg.image_width:  # shown at exactly this width, so the browser does not rescale
        interp = cv2.INTER_AREA if w > cfg.image_width else cv2.INTER_LINEAR
        img = cv2.resize(img, (cfg.image_width, round(h * cfg.image_width / w)), interpolation=interp)
    params = [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality]
    params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]  # keep thin colour edges
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise InputFileError(f"report: cannot encode an image of shape {rgb.shape} as JPEG")
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


# ---- SVG plots ---------------------------------------------------------------------------------


def _nice_ticks(lo: float, hi: float, n: int = 4) -> list[float]:
    if hi <= lo:
        hi = lo + 1.0
    step = 10 ** math.floor(math.log10((hi - lo) / n))
    for m in (1, 2, 5, 10):
        if (hi - lo) / (m * step) <= n:
            step *= m
            break
    start = math.ceil(lo / step) * step
    return [start + i * step for i in range(int((hi - start) / step + 1e-9) + 1)]


def line_plot_svg(
    series: Sequence[tuple[str, Sequence[float], str]],
    *,
    width: int = 440,
    height: int = 180,
    x_labels: Sequence[str] | None = None,
    y_label: str = "",
    hline: float | None = None,
) -> Markup:
    """An inline SVG line plot: series are (label, y values at x = 0..n-1, CSS colour)."""
    ml, mr, mt, mb = 46, 12, 22, 30
    pw, ph = width - ml - mr, height - mt - mb
    ys = [float(y) for _, vals, _ in series for y in vals if not _is_nan(y)]
    n = max((len(v) for _, v, _ in series), default=0)
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" class="plot">']
    parts.append(f'<rect x="{ml}" y="{mt}" width="{pw}" height="{ph}" fill="#fbfbfb" stroke="#bbb"/>')
    if not ys:
        parts.append(f'<text x="{ml + pw / 2}" y="{mt + ph / 2}" text-anchor="middle" fill="#888">no data</text></svg>')
        return Markup("".join(parts))
    lo, hi = 0.0, max(ys + ([hline] if hline is not None else [])) * 1.1 or 1.0
    ticks = _nice_ticks(lo, hi)
    hi = max(hi, ticks[-1])

    def X(i: float) -> float:
        return ml + (pw * i / (n - 1) if n > 1 else pw / 2)

    def Y(v: float) -> float:
        return mt + ph * (1 - (v - lo) / (hi - lo))

    for t in ticks:
        parts.append(f'<line x1="{ml}" x2="{ml + pw}" y1="{Y(t):.1f}" y2="{Y(t):.1f}" stroke="#e3e3e3"/>')
        parts.append(f'<text x="{ml - 4}" y="{Y(t) + 4:.1f}" text-anchor="end" font-size="11">{t:g}</text>')
    if hline is not None:
        parts.append(
            f'<line x1="{ml}" x2="{ml + pw}" y1="{Y(hline):.1f}" y2="{Y(hline):.1f}" stroke="#999" '
            'stroke-dasharray="4 3"/>'
        )
    if x_labels:
        step = max(1, math.ceil(len(x_labels) / 6))
        for i, lab in enumerate(x_labels):
            if i % step == 0:
                anchor = "start" if i == 0 and n > 1 else "end" if i == n - 1 and n > 1 else "middle"
                parts.append(
                    f'<text x="{X(i):.1f}" y="{height - 10}" text-anchor="{anchor}" font-size="10">{escape(lab)}</text>'
                )
    parts.append(f'<text x="8" y="14" font-size="11" fill="#444">{escape(y_label)}</text>')
    lx = ml + 6
    for label, vals, colour in series:
        pts = [(X(i), Y(float(v))) for i, v in enumerate(vals) if not _is_nan(v)]
        if len(pts) > 1:
            d = " ".join(f"{x:.1f},{y:.1f}" for x, y in pts)
            parts.append(f'<polyline points="{d}" fill="none" stroke="{colour}" stroke-width="2"/>')
        for x, y in pts:
            parts.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="3" fill="{colour}"/>')
        parts.append(f'<text x="{lx}" y="{mt + 14}" font-size="11" fill="{colour}">{escape(label)}</text>')
        lx += 16 + 7 * len(label)
    parts.append("</svg>")
    return Markup("".join(parts))


def bar_pair_svg(stage1: float | None, final: float | None, *, width: int = 440, height: int = 90) -> Markup:
    """Two horizontal bars: Stage 1 E_kpa against final E_kpa (pixels)."""
    vals = [v for v in (stage1, final) if not _is_nan(v)]
    top = max(vals) if vals else 1.0
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" class="plot">']
    for row, (label, v, colour) in enumerate((("Stage 1", stage1, "#d9822b"), ("final", final, "#2b7bd9"))):
        y = 12 + row * 36
        parts.append(f'<text x="4" y="{y + 16}" font-size="12">{label}</text>')
        if _is_nan(v):
            parts.append(f'<text x="70" y="{y + 16}" font-size="12" fill="#999">missing</text>')
            continue
        w = max(2.0, (width - 150) * float(v) / (top or 1.0))
        parts.append(f'<rect x="70" y="{y}" width="{w:.1f}" height="22" fill="{colour}"/>')
        parts.append(f'<text x="{76 + w:.1f}" y="{y + 16}" font-size="12">{float(v):.2f} px</text>')
    parts.append("</svg>")
    return Markup("".join(parts))


# ---- images of one target --------------------------------------------------------------------


def blend_image(rec: TargetRecord, width: int | None = None) -> np.ndarray | None:
    """The paper's Fig. 9 view: 50/50 blend, target edges red, new photo edges blue, key flow green.

    Drawn at ``width`` pixels (the display width), so the one-pixel edges survive embedding.
    """
    if rec.target_rgb is None or rec.current_rgb is None:
        return None
    from rephoto.stage2.align import overlay_image

    target = rec.target_rgb
    kf = np.zeros((0, 4)) if rec.keyflow is None else np.asarray(rec.keyflow, np.float64).reshape(-1, 4).copy()
    if width is not None and width != target.shape[1]:
        s = width / target.shape[1]
        interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
        target = cv2.resize(target, (width, round(target.shape[0] * s)), interpolation=interp)
        kf[:, :2] = (kf[:, :2] + 0.5) * s - 0.5
    return overlay_image(target, rec.current_rgb, kf)


def heatmap_image(rec: TargetRecord) -> np.ndarray | None:
    """The change score as a heat overlay on the target, region boxes in yellow."""
    if rec.target_rgb is None:
        return None
    from rephoto.change import ChangeResult, Region, heatmap_rgb

    score = rec.change_score_map
    if score is None and rec.change_mask is not None:
        score = rec.change_mask.astype(np.float32)
    if score is None:
        return None
    if score.shape != rec.target_rgb.shape[:2]:
        score = cv2.resize(score.astype(np.float32), rec.target_rgb.shape[1::-1], interpolation=cv2.INTER_LINEAR)
    regions = [Region(tuple(int(v) for v in r["bbox"]), int(r["area"]), float(r["score"])) for r in rec.regions]
    res = ChangeResult(score > 0.5, score, regions, float(rec.change_score or 0.0), 0.5)
    return heatmap_rgb(rec.target_rgb, res)


def _patrol_date(pid: str) -> str:
    """``20260102T...`` -> ``2026-01-02``; other ids unchanged (shortened)."""
    return f"{pid[:4]}-{pid[4:6]}-{pid[6:8]}" if len(pid) >= 8 and pid[:8].isdigit() else pid[:12]


def _target_view(
    archive: Archive, patrol_id: str, row: dict[str, Any], history: Any, cfg: ReportConfig
) -> dict[str, Any]:
    tid = row["target_id"]
    view: dict[str, Any] = {"id": tid, "name": row.get("name") or "", "status": row["status"], "row": row}
    view["missing_parts"] = []
    if row["status"] == "missing":
        view.update(images={}, plots={}, history=[])
        return view
    rec = archive.load_target(patrol_id, tid)
    images = {
        "target": data_uri(rec.target_rgb, cfg),
        "current": data_uri(rec.current_rgb, cfg),
        "aligned": data_uri(rec.aligned_rgb if rec.aligned_rgb is not None else rec.current_rgb, cfg),
        "blend": data_uri(blend_image(rec, cfg.image_width), cfg),
        "heatmap": data_uri(heatmap_image(rec), cfg),
    }
    labels = {"target": "target photo", "current": "new photo", "blend": "blend", "heatmap": "change map"}
    view["missing_parts"] = [labels[k] for k in labels if images[k] is None]
    if not rec.e_kpa_history:
        view["missing_parts"].append("E_kpa history")
    ek = [h.get("e_kpa") for h in rec.e_kpa_history]
    plots = {
        "convergence": line_plot_svg(
            [("E_kpa", ek, "#2b7bd9")],
            width=cfg.plot_width,
            height=cfg.plot_height,
            x_labels=[str(i) for i in range(len(ek))],
            y_label="E_kpa (px) per iteration",
            hline=rec.extra.get("theta_px"),
        ),
        "stages": bar_pair_svg(rec.e_kpa_stage1, rec.e_kpa_final, width=cfg.plot_width),
    }
    hist_rows = history.to_dict("records") if history is not None else []
    plots["history"] = line_plot_svg(
        [
            ("E_kpa final", [r.get("e_kpa_final") for r in hist_rows], "#2b7bd9"),
            (
                "change %",
                [100 * r["change_score"] if not _is_nan(r.get("change_score")) else None for r in hist_rows],
                "#c0392b",
            ),
        ],
        width=cfg.plot_width,
        height=cfg.plot_height,
        x_labels=[_patrol_date(str(r["patrol_id"])) for r in hist_rows],
        y_label="across patrols",
    )
    view.update(images=images, plots=plots, history=hist_rows, regions=list(rec.regions), message=rec.message)
    return view


# ---- pages -----------------------------------------------------------------------------------


def build_report(
    archive_root: str | Path, patrol_id: str, out_dir: str | Path, cfg: ReportConfig = ReportConfig()
) -> Path:
    """Write ``<out_dir>/<patrol_id>/report.html`` and ``summary.csv``; returns the HTML path.

    A partial patrol reports too: planned targets without an archived entry are marked missing.
    """
    archive = Archive(archive_root)
    info = archive.patrol_info(patrol_id)
    rows = summary_rows(archive, patrol_id)
    index = archive.index()
    targets = []
    for row in rows:
        hist = index[index.target_id.astype(str) == row["target_id"]].sort_values("patrol_id")
        targets.append(_target_view(archive, patrol_id, row, hist, cfg))
    counts = {s: sum(1 for r in rows if r["status"] == s) for s in ("ok", "failed", "skipped", "missing")}
    partial = counts["missing"] > 0 or info.get("status") not in ("complete",)
    out = Path(out_dir) / patrol_id
    out.mkdir(parents=True, exist_ok=True)
    write_summary_csv(archive, patrol_id, out / "summary.csv")
    html = (
        _env()
        .get_template("patrol.html.j2")
        .render(info=info, targets=targets, counts=counts, partial=partial, patrol_id=patrol_id)
    )
    path = out / "report.html"
    tmp = path.with_name(".report.html.tmp")
    tmp.write_text(html, encoding="utf-8")
    tmp.replace(path)
    log.info("report: %s (%d targets, %d missing)", path, len(rows), counts["missing"])
    return path


def build_index(archive_root: str | Path, out_dir: str | Path) -> Path:
    """Write ``<out_dir>/index.html`` listing every patrol (newest first); returns its path."""
    archive = Archive(archive_root)
    patrols = []
    for pid in reversed(archive.patrols()):
        info = archive.patrol_info(pid)
        rows = summary_rows(archive, pid)
        finals = [float(r["e_kpa_final"]) for r in rows if not _is_nan(r.get("e_kpa_final"))]
        changes = [r for r in rows if r.get("n_regions")]
        patrols.append(
            {
                "id": pid,
                "info": info,
                "n": len(rows),
                "ok": sum(r["status"] == "ok" for r in rows),
                "failed": sum(r["status"] == "failed" for r in rows),
                "missing": sum(r["status"] == "missing" for r in rows),
                "median_e_kpa": float(np.median(finals)) if finals else None,
                "with_changes": len(changes),
                "link": f"{pid}/report.html",
                "has_report": (Path(out_dir) / pid / "report.html").is_file(),
            }
        )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    html = _env().get_template("index.html.j2").render(patrols=patrols, root=str(archive.root))
    path = out / "index.html"
    tmp = path.with_name(".index.html.tmp")
    tmp.write_text(html, encoding="utf-8")
    tmp.replace(path)
    return path


def build_all(archive_root: str | Path, out_dir: str | Path, cfg: ReportConfig = ReportConfig()) -> Path:
    """Reports for every patrol in the archive, then the index; returns the index path."""
    archive = Archive(archive_root)
    pids = archive.patrols()
    if not pids:
        raise InputFileError(f"report: no patrols in archive {archive.root}")
    for pid in pids:
        build_report(archive_root, pid, out_dir, cfg)
    return build_index(archive_root, out_dir)


def build_for(run: str, archive_root: str | Path, out_dir: str | Path, cfg: ReportConfig = ReportConfig()) -> Path:
    """``rephoto report RUN``: RUN is a patrol id, ``latest``, ``all``, or an archive folder.

    A patrol id / ``latest`` builds that patrol's report plus the index and returns the report; ``all``
    or a folder holding an archive builds every patrol and returns the index.
    """
    if Path(run).is_dir() and (Path(run) / "patrols").is_dir():
        return build_all(run, out_dir, cfg)
    archive = Archive(archive_root)
    pids = archive.patrols()
    if run == "all":
        return build_all(archive_root, out_dir, cfg)
    if run == "latest":
        if not pids:
            raise InputFileError(f"report: no patrols in archive {archive.root}")
        run = pids[-1]
    if run not in pids:
        known = ", ".join(pids[-5:]) or "(none)"
        raise InputFileError(f"report: no patrol {run!r} in archive {archive.root}; latest: {known}")
    path = build_report(archive_root, run, out_dir, cfg)
    build_index(archive_root, out_dir)
    return path
