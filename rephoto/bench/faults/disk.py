"""The disk fills up while archiving: the archive folder is a size-limited tmpfs (when running as root
and ``mount`` works), filled with ballast once the first target is archived so that the next write
fails with ENOSPC; otherwise ``RLIMIT_FSIZE`` on the patrol process (EFBIG on any file larger than the
limit). The output says which was used. Afterwards the ballast goes and ``--resume latest`` finishes."""

from __future__ import annotations

import contextlib
import os
import resource
import shutil
import signal
import subprocess
import threading
import time
from typing import Any

from rephoto.archive import Archive
from rephoto.bench.faults.archive_check import check_archive
from rephoto.bench.faults.outcome import did, outcome
from rephoto.bench.faults.rig import Trial

TMPFS_MB = 48
LEAVE_KB = 160  # free space left once the first target is archived: less than one entry
RLIMIT_BYTES = 256 << 10


def _mount_tmpfs(path: os.PathLike, size_mb: int) -> str | None:
    """Mount a tmpfs of ``size_mb`` at ``path``; None when it worked, else why not."""
    if os.geteuid() != 0:
        return "not running as root"
    try:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(path)],
                           capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"mount failed: {e}"
    return None if r.returncode == 0 else f"mount failed: {r.stderr.strip()}"


def _umount(path: os.PathLike) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True, timeout=20, check=False)


def _free_bytes(path: os.PathLike) -> int:
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


def _fill(path: os.PathLike, leave: int) -> int:
    """Write a ballast file that leaves about ``leave`` bytes free; returns its size."""
    ballast = os.path.join(path, ".ballast")
    size = max(0, _free_bytes(path) - leave)
    with open(ballast, "wb") as f:
        chunk = b"\0" * (1 << 20)
        left = size
        while left > 0:
            n = f.write(chunk[: min(left, len(chunk))])
            left -= n
    return size


def _limit_file_size() -> None:
    """preexec: RLIMIT_FSIZE on the patrol, with SIGXFSZ ignored so that writes fail with EFBIG."""
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (RLIMIT_BYTES, RLIMIT_BYTES))


def run_disk_full(trial: Trial, fault: str = "disk_full") -> dict[str, Any]:
    trial.prepare()
    trial.archive.mkdir(parents=True)
    why_not = _mount_tmpfs(trial.archive, TMPFS_MB)
    method = f"tmpfs of {TMPFS_MB} MB on the archive folder, ballast leaving {LEAVE_KB} kB after the first entry"
    if why_not is None:
        trial.cleanups.append(lambda: _umount(trial.archive))
    else:
        method = f"RLIMIT_FSIZE {RLIMIT_BYTES >> 10} kB on the patrol process ({why_not})"
    opened = trial.open(prepare=False)  # prepared above, its archive folder mounted
    mon, proxy = opened.monitor, opened.proxy
    filled: dict[str, Any] = {}

    def fill_after_first(_proc: Any, done: threading.Event) -> None:
        ar = Archive(trial.archive)
        while not done.wait(0.2):
            pids = ar.patrols()
            if pids and ar.archived_targets(pids[-1]):
                filled["ballast_bytes"] = _fill(trial.archive, LEAVE_KB << 10)
                filled["t"] = time.monotonic()
                filled["free_after_bytes"] = _free_bytes(trial.archive)
                return

    first = trial.patrol(proxy.url, name="patrol-1", on_start=fill_after_first if why_not is None else None,
                         preexec=_limit_file_size if why_not is not None else None)
    before = check_archive(trial.archive)
    with contextlib.suppress(OSError):
        os.remove(trial.archive / ".ballast")
    second = trial.patrol(proxy.url, name="patrol-2", resume=bool(Archive(trial.archive).patrols()))
    recover = round(time.monotonic() - filled["t"], 1) if "t" in filled else None
    result = outcome(trial, fault, {"method": method, **{k: v for k, v in filled.items() if k != "t"}},
                     [first, second], mon, before=[before],
                     system=f"while full: {did(first)}; after space was freed, resumed: {did(second)}",
                     recover_s=recover, first_errors=first.summary()["error"],
                     archive_while_full={"entries": len(before.entries), "problems": before.problems,
                                         "leftovers": before.leftovers})
    if why_not is None:  # keep a copy: the tmpfs goes with the trial
        with contextlib.suppress(OSError):
            shutil.copytree(trial.archive, trial.dir / "archive-copy")
    return result


__all__ = ["run_disk_full"]
