"""Versioned map folders: a failed build never replaces the last good map.

Layout of a map root ``MAP``::

    MAP/CURRENT                 name of the current version, e.g. "v0002" (replaced atomically)
    MAP/versions/v0001/         one complete map, never modified after publishing:
        sparse/                 COLMAP model (cameras/images/points3D .bin); open in the COLMAP GUI
                                with database.db and images/ beside it
        database.db, images/    COLMAP database and the map's photos
        index.npz               what localization needs (per-image 2D–3D observations + descriptors)
        retrieval.npz           global-descriptor retrieval index
        manifest.json           config, quality stats, parent version, image list
        positions.json          the vehicle's local-NED position at each photo, where ``rephoto map capture``
                                recorded one (the calibration is planned on it)
        calibration.json        drone-frame calibration, targets.json target poses, sitemap.json (what
                                a patrol map was built from): optional, the only files added after publishing
    MAP/staging/<name>/         a build in progress; removed when it fails

A version is built in ``staging/`` and moved into ``versions/`` only after the quality gate passed;
then ``CURRENT`` is switched with an atomic rename. Patrols record ``version_name(dir)``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from rephoto.errors import InputFileError

logger = logging.getLogger(__name__)

CURRENT = "CURRENT"
MANIFEST = "manifest.json"
POSITIONS_FILE = "positions.json"
_VERSION_RE = re.compile(r"^v(\d{4,})$")


def versions(root: Path) -> list[str]:
    """Published version names, oldest first."""
    d = Path(root) / "versions"
    if not d.is_dir():
        return []
    return sorted((p.name for p in d.iterdir() if p.is_dir() and _VERSION_RE.match(p.name)),
                  key=lambda n: int(n[1:]))


def current_name(root: Path) -> str | None:
    f = Path(root) / CURRENT
    if not f.is_file():
        return None
    return f.read_text().strip() or None


def resolve(map_dir: Path) -> Path:
    """A map root (with CURRENT) or a version folder -> the version folder to read."""
    map_dir = Path(map_dir)
    if (map_dir / MANIFEST).is_file():
        return map_dir
    name = current_name(map_dir)
    if name is None:
        raise InputFileError(f"{map_dir}: not a rephoto map (no {CURRENT} file or {MANIFEST})")
    v = map_dir / "versions" / name
    if not (v / MANIFEST).is_file():
        raise InputFileError(f"{v}: current map version is missing or incomplete")
    return v


def version_name(version_dir: Path) -> str:
    return Path(version_dir).name


def next_version_name(root: Path) -> str:
    vs = versions(root)
    n = int(vs[-1][1:]) + 1 if vs else 1
    return f"v{n:04d}"


@contextlib.contextmanager
def staging(root: Path) -> Iterator[Path]:
    """A fresh staging folder; removed if the block raises. Publish it with ``publish`` inside the block."""
    root = Path(root)
    st = root / "staging" / f"{next_version_name(root)}-{os.getpid()}-{time.time_ns()}"
    st.mkdir(parents=True)
    try:
        yield st
    except BaseException:
        shutil.rmtree(st, ignore_errors=True)
        logger.info("build failed: discarded %s; current map stays %s", st, current_name(root))
        raise
    finally:
        with contextlib.suppress(OSError):
            (root / "staging").rmdir()  # only if empty


def publish(root: Path, staged: Path) -> Path:
    """Move a complete staged version into versions/ and make it current (atomic switch)."""
    return _make_current(Path(root), Path(staged), "publish", "")


def adopt(root: Path, version_dir: Path) -> Path:
    """Move a complete version built elsewhere (e.g. a candidate map root on the same disk) into
    ``root``'s versions/ and make it current. The previous version stays; nothing moves on a failure."""
    return _make_current(Path(root), Path(version_dir), "adopt", f" (from {version_dir})")


def _make_current(root: Path, src: Path, verb: str, note: str) -> Path:
    """Rename ``src`` to the next version of ``root``, stamp its manifest, then switch CURRENT to it."""
    if not (src / MANIFEST).is_file():
        raise InputFileError(f"{src}: refusing to {verb} a version without {MANIFEST}")
    name = next_version_name(root)
    dest = root / "versions" / name
    dest.parent.mkdir(parents=True, exist_ok=True)
    src.rename(dest)
    manifest = read_manifest(dest)
    manifest["version"] = name
    write_json(dest / MANIFEST, manifest)
    write_text_atomic(root / CURRENT, name + "\n")
    logger.info("map %s: version %s%s is now current", root, name, note)
    return dest


def read_manifest(version_dir: Path) -> dict[str, Any]:
    path = Path(version_dir) / MANIFEST
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputFileError(f"{path}: unreadable map manifest ({e})") from e


def read_json(path: Path) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise InputFileError(f"{path}: unreadable JSON ({e})") from e


def write_text_atomic(path: Path, text: str) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(text)
    tmp.replace(path)


def write_json(path: Path, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, default=float))


def link_or_copy(src: Path, dst: Path) -> None:
    """Hard-link a file (versions share unchanged images), copying where links are not possible."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def clone_version(src: Path, dst: Path) -> None:
    """Copy a version folder into ``dst`` (images hard-linked), for an update that must not touch src."""
    dst.mkdir(parents=True, exist_ok=True)
    for p in Path(src).rglob("*"):
        rel = p.relative_to(src)
        if p.is_dir():
            (dst / rel).mkdir(parents=True, exist_ok=True)
        elif rel.parts[0] == "images":
            link_or_copy(p, dst / rel)
        else:
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(p, dst / rel)
