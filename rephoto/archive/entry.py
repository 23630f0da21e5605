"""One target's archive entry: the record (``TargetRecord``), the atomic writes and encodings of its
files, writing an entry folder and reading one back."""

from __future__ import annotations

import contextlib
import json
import os
import re
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rephoto.errors import ArchiveWriteError, ConfigError, InputFileError
from rephoto.geometry import Pose

STATUSES = ("ok", "failed", "skipped")
_SAFE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")


@dataclass(frozen=True)
class TargetRecord:
    """One target's result in one patrol. Images uint8 H×W×3; masks bool H×W; flow H×W×2 float32 on
    the target grid; keyflow N×4; e_kpa_history a list of {"stage": str, "e_kpa": float, ...} dicts;
    poses name -> world->camera Pose (e.g. "target", "stage1", "final", "final_true")."""

    target_id: str
    target_rgb: np.ndarray | None = None
    current_rgb: np.ndarray | None = None
    name: str = ""
    status: str = "ok"
    message: str = ""
    aligned_rgb: np.ndarray | None = None
    valid_mask: np.ndarray | None = None
    flow: np.ndarray | None = None
    keyflow: np.ndarray | None = None
    e_kpa_history: Sequence[dict[str, Any]] = ()
    e_kpa_stage1: float | None = None
    e_kpa_final: float | None = None
    poses: dict[str, Pose] = field(default_factory=dict)
    change_mask: np.ndarray | None = None
    change_score_map: np.ndarray | None = None
    change_score: float | None = None
    regions: Sequence[dict[str, Any]] = ()  # {"bbox": [x, y, w, h], "area": px, "score": 0..1}
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not _SAFE.match(self.target_id):
            raise ConfigError(f"archive: target id {self.target_id!r} is not a safe name (letters, digits, _ . -)")
        if self.status not in STATUSES:
            raise ConfigError(f"archive: status {self.status!r} of target {self.target_id!r} not in {STATUSES}")


# ---- atomic file helpers ----------------------------------------------------------------------


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``path`` whole or not at all; on failure (ENOSPC, EFBIG, ...) the temporary file goes and
    ArchiveWriteError names ``path``; the earlier content of ``path`` stays."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise ArchiveWriteError(f"archive: cannot write {path}: {e.strerror or e}") from e
    _fsync_dir(path.parent)


def _write_json_atomic(path: Path, obj: Any) -> None:
    _write_bytes_atomic(path, json.dumps(obj, indent=2, default=_json_default).encode())


def _json_default(v: Any) -> Any:
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"not JSON serialisable: {type(v)}")


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _png(img: np.ndarray) -> bytes:
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ConfigError(f"archive: cannot encode an image of shape {img.shape}")
    return buf.tobytes()


def _npy(a: np.ndarray) -> bytes:
    import io

    b = io.BytesIO()
    np.save(b, a)
    return b.getvalue()


def _finite_or_none(v: float | None) -> float | None:
    return None if v is None or not np.isfinite(v) else float(v)


def _check_image(name: str, img: np.ndarray | None, target_id: str) -> None:
    if img is not None and (img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3):
        raise ConfigError(f"archive: {name} of target {target_id!r} must be uint8 H×W×3, got {img.dtype} {img.shape}")


def write_entry(tmp: Path, patrol_id: str, rec: TargetRecord, info: dict[str, Any]) -> dict[str, Any]:
    """Every file of the entry into ``tmp``, meta.json last, fsynced; returns the meta."""
    files: dict[str, str] = {}

    def put(name: str, data: bytes) -> None:
        _write_file(tmp / name, data)
        files[name.split(".")[0]] = name

    if rec.target_rgb is not None:
        put("target.png", _png(rec.target_rgb))
    if rec.current_rgb is not None:
        put("current.png", _png(rec.current_rgb))
    if rec.aligned_rgb is not None:
        put("aligned.png", _png(rec.aligned_rgb))
    if rec.valid_mask is not None:
        put("valid.png", _png(np.asarray(rec.valid_mask, bool).astype(np.uint8) * 255))
    if rec.flow is not None:
        put("flow.npy", _npy(np.asarray(rec.flow, np.float32)))
    if rec.keyflow is not None:
        kf = np.asarray(rec.keyflow, np.float64).reshape(-1, 4)
        lines = ["x_target,y_target,x_current,y_current", *(",".join(f"{v:.3f}" for v in r) for r in kf)]
        put("keyflow.csv", ("\n".join(lines) + "\n").encode())
    if rec.change_mask is not None:
        put("change_mask.png", _png(np.asarray(rec.change_mask, bool).astype(np.uint8) * 255))
    if rec.change_score_map is not None:
        put("change_score.npy", _npy(np.asarray(rec.change_score_map, np.float16)))
    history = [
        {"stage": "", "e_kpa": float(h)} if isinstance(h, int | float | np.floating) else dict(h)
        for h in rec.e_kpa_history
    ]
    put("e_kpa.json", json.dumps(history, default=_json_default).encode())
    poses = {k: p.matrix.tolist() for k, p in rec.poses.items()}
    put("poses.json", json.dumps(poses).encode())
    meta = {
        "patrol_id": patrol_id,
        "mission": info.get("mission", ""),
        "site": info.get("site", ""),
        "target_id": rec.target_id,
        "name": rec.name,
        "status": rec.status,
        "message": rec.message,
        "e_kpa_stage1": _finite_or_none(rec.e_kpa_stage1),
        "e_kpa_final": _finite_or_none(rec.e_kpa_final),
        "change_score": _finite_or_none(rec.change_score),
        "regions": [dict(r) for r in rec.regions],
        "n_regions": len(rec.regions),
        "archived_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "files": files,
        "extra": rec.extra,
    }
    _write_file(tmp / "meta.json", json.dumps(meta, indent=2, default=_json_default).encode())
    _fsync_dir(tmp)
    return meta


def read_entry(d: Path, meta: dict[str, Any]) -> TargetRecord:
    """The entry in folder ``d`` (its ``meta``, read already) as a TargetRecord; missing optional parts
    come back as None / empty."""

    def img(name: str) -> np.ndarray | None:
        p = d / name
        if not p.is_file():
            return None
        a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if a is None:
            raise InputFileError(f"archive: cannot read image {p}")
        return cv2.cvtColor(a, cv2.COLOR_BGR2RGB) if a.ndim == 3 else a

    def mask(name: str) -> np.ndarray | None:
        a = img(name)
        return None if a is None else a > 127

    def npy(name: str) -> np.ndarray | None:
        p = d / name
        return np.load(p) if p.is_file() else None

    kf = None
    if (d / "keyflow.csv").is_file():
        kf = np.loadtxt(d / "keyflow.csv", delimiter=",", skiprows=1, ndmin=2, dtype=np.float32).reshape(-1, 4)
    score_map = npy("change_score.npy")
    poses_raw = json.loads((d / "poses.json").read_text()) if (d / "poses.json").is_file() else {}
    return TargetRecord(
        target_id=meta["target_id"],
        target_rgb=img("target.png"),
        current_rgb=img("current.png"),
        name=meta.get("name", ""),
        status=meta.get("status", "ok"),
        message=meta.get("message", ""),
        aligned_rgb=img("aligned.png"),
        valid_mask=mask("valid.png"),
        flow=npy("flow.npy"),
        keyflow=kf,
        e_kpa_history=json.loads((d / "e_kpa.json").read_text()) if (d / "e_kpa.json").is_file() else [],
        e_kpa_stage1=meta.get("e_kpa_stage1"),
        e_kpa_final=meta.get("e_kpa_final"),
        poses={k: Pose.from_matrix(np.array(v)) for k, v in poses_raw.items()},
        change_mask=mask("change_mask.png"),
        change_score_map=None if score_map is None else score_map.astype(np.float32),
        change_score=meta.get("change_score"),
        regions=meta.get("regions", []),
        extra=meta.get("extra", {}),
    )
