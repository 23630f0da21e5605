"""The archive of patrols: patrol records, target entries saved atomically under the archive's lock,
reanalyses, the index table across patrols, and the cleanup of interrupted writes."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import shutil
import time
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from rephoto.archive.entry import (
    _SAFE,
    TargetRecord,
    _check_image,
    _fsync_dir,
    _write_bytes_atomic,
    _write_json_atomic,
    read_entry,
    write_entry,
)
from rephoto.errors import ArchiveWriteError, ConfigError, InputFileError
from rephoto.locks import exclusive_lock

log = logging.getLogger(__name__)

INDEX_COLUMNS = (
    "patrol_id",
    "mission",
    "site",
    "target_id",
    "name",
    "status",
    "e_kpa_stage1",
    "e_kpa_final",
    "change_score",
    "n_regions",
    "archived_utc",
    "path",
)
_LOCK_TIMEOUT_S = 30.0


class Archive:
    """A patrol archive rooted at ``root`` (created on first write)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    # paths
    @property
    def index_path(self) -> Path:
        return self.root / "index.csv"

    def patrol_dir(self, patrol_id: str) -> Path:
        if not _SAFE.match(patrol_id):
            raise ConfigError(f"archive: bad patrol id {patrol_id!r}")
        return self.root / "patrols" / patrol_id

    def target_dir(self, patrol_id: str, target_id: str) -> Path:
        if not _SAFE.match(target_id):
            raise ConfigError(f"archive: bad target id {target_id!r}")
        return self.patrol_dir(patrol_id) / "targets" / target_id

    def _lock(self) -> contextlib.AbstractContextManager:
        def busy(_f: object) -> InputFileError:
            return InputFileError(f"archive {self.root}: index lock held for over {_LOCK_TIMEOUT_S} s")

        return exclusive_lock(self.root / ".lock", _LOCK_TIMEOUT_S, busy, poll_s=0.05)

    # patrols
    def new_patrol(
        self,
        mission_name: str,
        *,
        site: str = "",
        targets: Sequence[str] = (),
        meta: dict[str, Any] | None = None,
        patrol_id: str | None = None,
    ) -> str:
        """Start a patrol; returns its id (``<UTC time>-<mission slug>-<4 hex>`` unless given)."""
        if patrol_id is None:
            slug = re.sub(r"[^A-Za-z0-9_.-]+", "-", mission_name).strip("-.")[:40] or "patrol"
            patrol_id = f"{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}-{slug}-{uuid.uuid4().hex[:4]}"
        d = self.patrol_dir(patrol_id)
        with self._lock():  # the sequence number orders patrols whatever the wall clock says
            return self._create_patrol(d, patrol_id, mission_name, site, targets, meta)

    def _create_patrol(self, d: Path, patrol_id: str, mission_name: str, site: str, targets: Sequence[str],
                       meta: dict[str, Any] | None) -> str:
        if (d / "patrol.json").exists():
            raise ConfigError(f"archive: patrol {patrol_id!r} already exists in {self.root}")
        (d / "targets").mkdir(parents=True, exist_ok=True)
        info = {
            "patrol_id": patrol_id,
            "mission": mission_name,
            "site": site,
            "targets": list(targets),
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "finished_utc": None,
            "status": "running",
            "seq": 1 + max((self._seq(p) for p in self._patrol_names()), default=0),
            **(meta or {}),
        }
        _write_json_atomic(d / "patrol.json", info)
        _fsync_dir(d.parent)
        log.info("archive: patrol %s started in %s", patrol_id, d)
        return patrol_id

    def patrol_info(self, patrol_id: str) -> dict[str, Any]:
        p = self.patrol_dir(patrol_id) / "patrol.json"
        try:
            info = json.loads(p.read_text())
        except FileNotFoundError:
            raise InputFileError(f"archive: no patrol {patrol_id!r} ({p} missing)") from None
        except json.JSONDecodeError as e:
            raise InputFileError(f"archive: {p} is not valid JSON: {e}") from None
        if not isinstance(info, dict):
            raise InputFileError(f"archive: {p} must hold a JSON object, got {type(info).__name__}")
        return info

    def patrols(self) -> list[str]:
        """Patrol ids, oldest first: in the order they were created (``seq`` in patrol.json), which holds
        when the wall clock that stamps the ids jumped back; patrols without a ``seq`` (older archives)
        come first, by id."""
        return sorted(self._patrol_names(), key=lambda p: (self._seq(p), p))

    def _patrol_names(self) -> list[str]:
        base = self.root / "patrols"
        if not base.is_dir():
            return []
        return [p.name for p in base.iterdir() if (p / "patrol.json").is_file()]

    def _seq(self, patrol_id: str) -> int:
        try:
            seq = json.loads((self.root / "patrols" / patrol_id / "patrol.json").read_text()).get("seq", 0)
        except (OSError, ValueError, AttributeError):
            return 0
        return seq if isinstance(seq, int) else 0

    def finish_patrol(self, patrol_id: str, status: str = "complete", **meta: Any) -> dict[str, Any]:
        """Mark a patrol finished ("complete", "partial", "aborted"); returns its updated info."""
        info = self.patrol_info(patrol_id)
        info.update(meta)
        info["finished_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        info["status"] = status
        _write_json_atomic(self.patrol_dir(patrol_id) / "patrol.json", info)
        return info

    def archived_targets(self, patrol_id: str) -> set[str]:
        """Ids of the targets with a complete entry in this patrol (to resume a patrol)."""
        base = self.patrol_dir(patrol_id) / "targets"
        if not base.is_dir():
            return set()
        return {p.name for p in base.iterdir() if not p.name.startswith(".") and (p / "meta.json").is_file()}

    # targets
    def save_target(self, patrol_id: str, rec: TargetRecord) -> Path:
        """Archive one target atomically; returns its folder. Replaces an earlier entry of the same id.

        A write that fails (disk full, file too large) removes the half-written folder and raises
        ArchiveWriteError; every earlier entry, and an earlier entry of this id, stays as it was. An
        index that cannot be written after the entry landed is logged and repaired by ``index()``.
        """
        info = self.patrol_info(patrol_id)
        for nm in ("target_rgb", "current_rgb", "aligned_rgb"):
            _check_image(nm, getattr(rec, nm), rec.target_id)
        final = self.target_dir(patrol_id, rec.target_id)
        tmp = final.parent / f".tmp-{rec.target_id}-{uuid.uuid4().hex[:8]}"
        with self._lock():  # temp folders live only under the lock: cleanup() takes only a dead writer's
            try:
                tmp.mkdir(parents=True)
                meta = write_entry(tmp, patrol_id, rec, info)
                self._move_into_place(tmp, final, rec.target_id)
            except OSError as e:
                shutil.rmtree(tmp, ignore_errors=True)
                raise ArchiveWriteError(f"archive {self.root}: cannot archive target {rec.target_id!r} of patrol "
                                        f"{patrol_id!r}: {e.strerror or e}; earlier entries are untouched") from e
            try:
                df = self._read_index()
                df = df[~((df.patrol_id == patrol_id) & (df.target_id == rec.target_id))]
                new = pd.DataFrame([self._row(meta, final)], columns=list(INDEX_COLUMNS))
                df = pd.concat([df, new], ignore_index=True) if len(df) else new
                self._write_index(df)
            except ArchiveWriteError as e:  # the entry is whole on disk; index() adds its row later
                log.warning("archive: %s/%s saved, but the index was not updated (%s)", patrol_id, rec.target_id, e)
                return final
        log.info("archive: %s/%s saved (%s)", patrol_id, rec.target_id, rec.status)
        return final

    @staticmethod
    def _move_into_place(tmp: Path, final: Path, target_id: str) -> None:
        """Rename the finished ``tmp`` to ``final``; an earlier entry is set aside first and put back if
        the rename fails (``cleanup`` also restores one left aside by a kill)."""
        old = None
        if final.exists():
            old = final.parent / f".old-{target_id}-{uuid.uuid4().hex[:8]}"
            os.rename(final, old)
        try:
            os.rename(tmp, final)
        except OSError:
            if old is not None:
                os.rename(old, final)
            raise
        _fsync_dir(final.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)

    # reanalyses
    def reanalysis_dir(self, patrol_id: str, name: str) -> Path:
        if not _SAFE.match(name):
            raise ConfigError(f"archive: reanalysis name {name!r} is not a safe name (letters, digits, _ . -)")
        return self.patrol_dir(patrol_id) / "reanalyses" / name

    def reanalyses(self, patrol_id: str) -> list[str]:
        """Names of the patrol's complete reanalyses."""
        base = self.patrol_dir(patrol_id) / "reanalyses"
        if not base.is_dir():
            return []
        return sorted(p.name for p in base.iterdir() if not p.name.startswith(".") and (p / "index.csv").is_file())

    def reanalysis(self, patrol_id: str, name: str) -> Archive:
        """The reanalysis ``name`` of a patrol, as an archive holding that patrol."""
        d = self.reanalysis_dir(patrol_id, name)
        if not (d / "index.csv").is_file():
            raise InputFileError(f"archive: patrol {patrol_id!r} has no reanalysis {name!r} "
                                 f"(have: {', '.join(self.reanalyses(patrol_id)) or 'none'})")
        return Archive(d)

    def save_reanalysis(self, patrol_id: str, name: str, records: Sequence[TargetRecord],
                        meta: dict[str, Any]) -> Path:
        """Write a reanalysis of the patrol whole or not at all; returns its folder (an archive root).

        The patrol's record (with ``meta`` under "reanalysis") and every entry go into a hidden folder
        beside the final one, fsynced, then it is renamed into place; an earlier reanalysis of that name
        is set aside first and removed only once the new one is in place. A write that fails removes
        the half-written folder and raises ArchiveWriteError; what was there stays.
        """
        info = self.patrol_info(patrol_id)
        final = self.reanalysis_dir(patrol_id, name)
        tmp = final.parent / f".tmp-{name}-{uuid.uuid4().hex[:8]}"
        with self._lock():  # temp folders live only under the lock, as save_target's
            try:
                final.parent.mkdir(parents=True, exist_ok=True)
                self._write_reanalysis(Archive(tmp), patrol_id, info, records, meta)
                self._move_into_place(tmp, final, name)
            except (OSError, ArchiveWriteError) as e:
                shutil.rmtree(tmp, ignore_errors=True)
                why = e.strerror or e if isinstance(e, OSError) else e
                raise ArchiveWriteError(f"archive {self.root}: cannot write reanalysis {name!r} of patrol "
                                        f"{patrol_id!r}: {why}; what was there is untouched") from e
        log.info("archive: reanalysis %s of %s saved (%d targets)", name, patrol_id, len(records))
        return final

    @staticmethod
    def _write_reanalysis(sub: Archive, patrol_id: str, info: dict[str, Any], records: Sequence[TargetRecord],
                          meta: dict[str, Any]) -> None:
        """The reanalysis as an archive of its own at ``sub.root``: the patrol's record, every entry, the index."""
        sub.new_patrol(info.get("mission", ""), site=info.get("site", ""), targets=info.get("targets", ()),
                       meta={**info, "reanalysis": meta}, patrol_id=patrol_id)
        for rec in records:
            sub.save_target(patrol_id, rec)
        sub.index()
        (sub.root / ".lock").unlink(missing_ok=True)  # its own writers are done
        _fsync_dir(sub.root)

    def load_meta(self, patrol_id: str, target_id: str) -> dict[str, Any]:
        p = self.target_dir(patrol_id, target_id) / "meta.json"
        try:
            return json.loads(p.read_text())
        except FileNotFoundError:
            raise InputFileError(f"archive: target {target_id!r} not archived in patrol {patrol_id!r}") from None
        except json.JSONDecodeError as e:
            raise InputFileError(f"archive: {p} is not valid JSON: {e}") from None

    def load_target(self, patrol_id: str, target_id: str) -> TargetRecord:
        """Read an archived entry back (missing optional parts come back as None / empty)."""
        meta = self.load_meta(patrol_id, target_id)
        return read_entry(self.target_dir(patrol_id, target_id), meta)

    # the index
    def _row(self, meta: dict[str, Any], folder: Path) -> dict[str, Any]:
        row = {c: meta.get(c) for c in INDEX_COLUMNS}
        row["path"] = str(folder.relative_to(self.root))
        return row

    def _read_index(self) -> pd.DataFrame:
        if not self.index_path.is_file():
            return pd.DataFrame(columns=list(INDEX_COLUMNS))
        try:
            df = pd.read_csv(self.index_path, dtype={"patrol_id": str, "target_id": str, "name": str},
                             keep_default_na=False, na_values=[""])
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
            raise InputFileError(f"archive: index {self.index_path} unreadable: {e}") from None
        missing = [c for c in INDEX_COLUMNS if c not in df.columns]
        if missing:
            raise InputFileError(f"archive: index {self.index_path} lacks columns {', '.join(missing)}")
        return df[list(INDEX_COLUMNS)]

    def _write_index(self, df: pd.DataFrame) -> None:
        df = df.sort_values(["patrol_id", "target_id"]).reset_index(drop=True)
        _write_bytes_atomic(self.index_path, df.to_csv(index=False).encode())

    def _entries_on_disk(self) -> list[tuple[str, str]]:
        return [(pid, tid) for pid in self.patrols() for tid in sorted(self.archived_targets(pid))]

    def index(self) -> pd.DataFrame:
        """The index table (columns ``INDEX_COLUMNS``), one row per archived target per patrol.

        Entries on disk that the table lacks (a kill between rename and index write) are added, and
        rows without an entry are dropped; the repaired table is written back.
        """
        with self._lock():
            df = self._read_index()
            have = set(zip(df.patrol_id.astype(str), df.target_id.astype(str), strict=True))
            disk = self._entries_on_disk()
            add = [(p, t) for p, t in disk if (p, t) not in have]
            stale = have - set(disk)
            if add or stale:
                if stale:
                    keys = list(zip(df.patrol_id.astype(str), df.target_id.astype(str), strict=True))
                    df = df[[k not in stale for k in keys]]
                rows = [self._row(self.load_meta(p, t), self.target_dir(p, t)) for p, t in add]
                if rows:
                    df = pd.concat([df, pd.DataFrame(rows)], ignore_index=True) if len(df) else pd.DataFrame(rows)
                log.warning("archive: index repaired (%d added, %d stale dropped)", len(add), len(stale))
                if self.root.is_dir():
                    self._write_index(df)
            return df.sort_values(["patrol_id", "target_id"]).reset_index(drop=True)

    def target_history(self, target_id: str) -> pd.DataFrame:
        """Index rows of one target across patrols, oldest first."""
        df = self.index()
        return df[df.target_id.astype(str) == target_id].sort_values("patrol_id").reset_index(drop=True)

    def cleanup(self) -> int:
        """Remove leftover temporary folders of interrupted writes; returns how many.

        An earlier entry (or reanalysis) set aside for a replacement that never landed (``.old-<id>-*``
        with no ``<id>``) is put back instead.
        """
        n = 0
        if not self.root.is_dir():
            return n
        with self._lock():  # every write in flight holds it: what is left now, a killed writer left
            for pid in self.patrols():
                for folder, whole in (("targets", "meta.json"), ("reanalyses", "index.csv")):
                    n += self._cleanup_folder(pid, self.patrol_dir(pid) / folder, whole)
        return n

    @staticmethod
    def _cleanup_folder(pid: str, base: Path, whole: str) -> int:
        """``cleanup`` of one folder of entries; ``whole``: the file a complete entry holds."""
        n = 0
        for p in sorted(base.iterdir()) if base.is_dir() else ():
            if not p.is_dir():
                continue
            if p.name.startswith(".old-"):
                tid = p.name[len(".old-") :].rsplit("-", 1)[0]
                if not (base / tid).exists() and (p / whole).is_file():
                    os.rename(p, base / tid)
                    log.warning("archive: restored %s/%s from an interrupted replacement", pid, tid)
                    continue
            if p.name.startswith((".tmp-", ".old-")):
                shutil.rmtree(p, ignore_errors=True)
                n += 1
        return n
