"""One archive, many writers: patrols in real processes write to one archive at the same moment.

Every writer starts behind a barrier, opens a patrol, archives a few targets as fast as it can,
replaces its first one and finishes. The parent re-reads every entry pixel for pixel (each is
recomputed from a seed per writer and target), checks that ``index.csv`` as written already has
every row, and that ``index()`` matches the folders on disk. Variants: a process sweeping
``cleanup()`` meanwhile (what a resumed patrol does), and a writer SIGKILLed mid-write.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
import signal
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rephoto.archive import Archive, TargetRecord
from rephoto.geometry import Pose, rot_z

N_WRITERS = 3
N_TARGETS = 4
H, W = 48, 64
WAIT_S = 60.0  # every wait on a child has a timeout


def _record(w: int, t: int, again: bool = False) -> TargetRecord:
    """Writer ``w``'s record of target ``t`` (``again``: the replacement it saves later)."""
    rng = np.random.default_rng([w, t, int(again)])
    img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    return TargetRecord(
        target_id=f"t{t}", name=f"target {t}", target_rgb=img, current_rgb=rng.integers(0, 256, (H, W, 3), np.uint8),
        aligned_rgb=np.roll(img, 1, axis=0), valid_mask=rng.random((H, W)) > 0.3,
        flow=rng.normal(size=(H, W, 2)).astype(np.float32), keyflow=np.round(rng.uniform(0, 60, (6, 4)), 3),
        e_kpa_history=[{"stage": "stage1", "e_kpa": 12.0}], e_kpa_stage1=12.0, e_kpa_final=float(rng.uniform(1, 5)),
        poses={"final": Pose(rot_z(float(rng.uniform(-1, 1))), rng.normal(size=3))},
        change_mask=rng.random((H, W)) > 0.9, change_score_map=rng.random((H, W)).astype(np.float32),
        change_score=float(rng.random()), extra={"writer": w})


# ---- the child processes (spawned: they import this module afresh) ------------------------------


def _arm_kill(how: str, ready) -> None:
    """Make this writer stop inside its second target and tell the parent, which then SIGKILLs it:
    ``entry`` with a few files of the entry written, ``index`` holding the index lock."""
    import rephoto.archive as A
    import rephoto.archive.entry as entry

    if how == "entry":
        real, calls = entry._write_file, [0]

        def slow(path, data):
            real(path, data)
            calls[0] += 1
            if calls[0] == 15:  # an entry is 11 files: the fourth of the second
                ready.set()
                time.sleep(WAIT_S)

        entry._write_file = slow
    elif how == "index":
        real_ix, n = A.Archive._write_index, [0]

        def stuck(self, df):
            n[0] += 1
            if n[0] == 2:
                ready.set()
                time.sleep(WAIT_S)
            real_ix(self, df)

        A.Archive._write_index = stuck


def _writer(root: str, w: int, barrier, kill: str | None, ready) -> None:
    ar = Archive(root)
    if kill:
        _arm_kill(kill, ready)
    barrier.wait(WAIT_S)
    pid = ar.new_patrol("shared mission", site="yard", targets=[f"t{t}" for t in range(N_TARGETS)],
                        meta={"writer": w})
    for t in range(N_TARGETS):
        ar.save_target(pid, _record(w, t))
    ar.save_target(pid, _record(w, 0, again=True))  # a re-flown target replaces its entry
    ar.finish_patrol(pid)


def _janitor(root: str, barrier, stop) -> None:
    """Sweep leftovers over and over, as patrols that resume do, and now and then read the index as a
    report does."""
    ar = Archive(root)
    barrier.wait(WAIT_S)
    for i in itertools.count():
        if stop.is_set():
            break
        if ar.root.is_dir():
            ar.cleanup()
            if i % 20 == 0:
                ar.index()


# ---- the parent's checks ---------------------------------------------------------------------


def _expected(w: int, t: int) -> TargetRecord:
    return _record(w, t, again=t == 0)


def _assert_whole(ar: Archive, pid: str, w: int, t: int, exp: TargetRecord | None = None) -> None:
    """The entry reads back exactly what writer ``w`` wrote for target ``t`` (or ``exp``)."""
    exp = exp or _expected(w, t)
    got = ar.load_target(pid, f"t{t}")
    for name in ("target_rgb", "current_rgb", "aligned_rgb", "valid_mask", "change_mask", "flow"):
        np.testing.assert_array_equal(getattr(got, name), getattr(exp, name), err_msg=f"{pid}/t{t} {name}")
    np.testing.assert_array_equal(got.change_score_map, exp.change_score_map.astype(np.float16).astype(np.float32))
    np.testing.assert_allclose(got.keyflow, exp.keyflow, atol=1e-3)
    np.testing.assert_allclose(got.poses["final"].matrix, exp.poses["final"].matrix, atol=1e-12)
    assert got.e_kpa_final == exp.e_kpa_final and got.extra == {"writer": w}


def _folders(root: Path) -> set[tuple[str, str]]:
    """(patrol id, target id) of every visible entry folder on disk, listed directly."""
    base = root / "patrols"
    return {(p.name, e.name) for p in base.iterdir() for e in (p / "targets").iterdir() if not e.name.startswith(".")}


def _raw_index(root: Path) -> pd.DataFrame:
    return pd.read_csv(root / "index.csv", dtype=str, keep_default_na=False)


def _writers_by_patrol(ar: Archive) -> dict[str, int]:
    return {pid: ar.patrol_info(pid)["writer"] for pid in ar.patrols()}


def _run(root: Path, kill: str | None = None, janitor: bool = False, watch: bool = True) -> tuple[list, int]:
    """Start the writers (writer 0 the victim when ``kill``) behind one barrier with the parent, re-read
    entries while they write (``watch``), kill the victim once it stopped where armed. Returns the
    processes and how many entries the parent re-read while they wrote."""
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(N_WRITERS + 1 + int(janitor))
    ready, stop = ctx.Event(), ctx.Event()
    procs = [ctx.Process(target=_writer, args=(str(root), w, barrier, kill if w == 0 else None, ready))
             for w in range(N_WRITERS)]
    helper = ctx.Process(target=_janitor, args=(str(root), barrier, stop)) if janitor else None
    for p in procs + ([helper] if helper else []):
        p.start()
    try:
        barrier.wait(WAIT_S)
        seen = _watch(root, procs, kill, ready) if watch or kill else 0
        for p in procs:
            p.join(WAIT_S)
    finally:
        stop.set()
        for p in procs + ([helper] if helper else []):
            p.join(WAIT_S)
            if p.is_alive():
                p.kill()
    return procs, seen


def _watch(root: Path, procs: list, kill: str | None, ready) -> int:
    """While the writers run: every visible entry reads back whole; kill the victim when it is armed."""
    ar, seen, deadline = Archive(root), 0, time.monotonic() + WAIT_S
    while any(p.is_alive() for p in procs) and time.monotonic() < deadline:
        if kill and ready.is_set() and procs[0].is_alive():
            os.kill(procs[0].pid, signal.SIGKILL)
            procs[0].join(WAIT_S)
        for pid, w in _writers_by_patrol(ar).items() if (root / "patrols").is_dir() else ():
            for tid in ar.archived_targets(pid) - {"t0"}:  # t0 is replaced: its folder swaps under a reader
                _assert_whole(ar, pid, w, int(tid[1:]), _record(w, int(tid[1:])))
                seen += 1
    return seen


def _assert_index_matches(ar: Archive, raw: pd.DataFrame, expect: set[tuple[str, str]]) -> None:
    """The index as written, and ``index()``: one row per entry folder, no duplicates, no stale rows."""
    keys = list(zip(raw.patrol_id, raw.target_id, strict=True))
    assert len(keys) == len(set(keys)), f"duplicate index rows: {sorted(keys)}"
    assert set(keys) == expect, f"index.csv lost {expect - set(keys)}, stale {set(keys) - expect}"
    assert list(raw.path) == [f"patrols/{p}/targets/{t}" for p, t in keys]
    df = ar.index()
    assert sorted(zip(df.patrol_id, df.target_id, strict=True)) == sorted(expect) == sorted(_folders(ar.root))


# ---- the tests ----------------------------------------------------------------------------------


def test_concurrent_patrols_leave_every_entry_whole_and_the_index_complete(tmp_path):
    root = tmp_path / "arch"
    procs, seen = _run(root)
    assert [p.exitcode for p in procs] == [0] * N_WRITERS
    ar = Archive(root)
    by_patrol = _writers_by_patrol(ar)
    assert sorted(by_patrol.values()) == list(range(N_WRITERS))  # one patrol per writer, none lost
    seqs = [ar.patrol_info(p)["seq"] for p in by_patrol]
    assert sorted(seqs) == list(range(1, N_WRITERS + 1))  # patrol sequence numbers unique
    expect = {(p, f"t{t}") for p in by_patrol for t in range(N_TARGETS)}
    _assert_index_matches(ar, _raw_index(root), expect)  # raw first: no index update was lost
    for pid, w in by_patrol.items():
        assert ar.patrol_info(pid)["status"] == "complete"
        for t in range(N_TARGETS):
            _assert_whole(ar, pid, w, t)
    print(f"{seen} entries re-read whole while the writers wrote")


def test_a_cleanup_sweep_meanwhile_takes_no_live_write(tmp_path):
    """A resumed patrol sweeps the archive's leftovers (``cleanup``) while others write: it must remove
    only what dead writers left, never another patrol's write in flight."""
    root = tmp_path / "arch"
    procs, _ = _run(root, janitor=True, watch=False)
    assert [p.exitcode for p in procs] == [0] * N_WRITERS  # no write failed under the sweep
    ar = Archive(root)
    by_patrol = _writers_by_patrol(ar)
    expect = {(p, f"t{t}") for p in by_patrol for t in range(N_TARGETS)}
    _assert_index_matches(ar, _raw_index(root), expect)
    for pid, w in by_patrol.items():
        for t in range(N_TARGETS):
            _assert_whole(ar, pid, w, t)


@pytest.mark.parametrize("kill", ["entry", "index"])
def test_a_writer_killed_mid_write_leaves_the_others_whole(tmp_path, kill):
    root = tmp_path / "arch"
    procs, _ = _run(root, kill=kill)
    assert procs[0].exitcode == -signal.SIGKILL
    assert [p.exitcode for p in procs[1:]] == [0] * (N_WRITERS - 1)
    ar = Archive(root)
    by_patrol = _writers_by_patrol(ar)
    victim = next(p for p, w in by_patrol.items() if w == 0)
    # killed in its second target: "entry" before its folder landed, "index" after, its row unwritten
    victim_has = {"t0"} if kill == "entry" else {"t0", "t1"}
    assert ar.archived_targets(victim) == victim_has
    raw = _raw_index(root)
    expect = {(p, f"t{t}") for p, w in by_patrol.items() if w for t in range(N_TARGETS)}
    expect |= {(victim, t) for t in victim_has}
    lost = {(victim, "t1")} if kill == "index" else set()
    assert set(zip(raw.patrol_id, raw.target_id, strict=True)) == expect - lost  # only the victim's row
    df = ar.index()  # repairs the row the "index" kill left out
    assert sorted(zip(df.patrol_id, df.target_id, strict=True)) == sorted(expect) == sorted(_folders(root))
    assert _raw_index(root).shape[0] == len(expect)
    for pid, w in by_patrol.items():
        for tid in ar.archived_targets(pid):
            _assert_whole(ar, pid, w, int(tid[1:]), _record(w, int(tid[1:]), again=w > 0 and tid == "t0"))
    assert ar.patrol_info(victim)["status"] == "running"
    leftovers = [e.name for e in (ar.patrol_dir(victim) / "targets").iterdir() if e.name.startswith(".")]
    assert len(leftovers) == (kill == "entry")  # only the hidden temp folder of the killed write ...
    assert ar.cleanup() == len(leftovers)  # ... which cleanup removes
    assert ar.archived_targets(victim) == victim_has
