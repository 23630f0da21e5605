"""The patrol archive: round trip, index, resume, and a patrol killed halfway."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from rephoto.archive import INDEX_COLUMNS, Archive, TargetRecord
from rephoto.errors import ConfigError, InputFileError
from rephoto.geometry import Pose, rot_z


def _record(tid: str, seed: int, **kw) -> TargetRecord:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    fields = dict(
        target_id=tid,
        name=f"Target {tid}",
        target_rgb=img,
        current_rgb=np.roll(img, 1, axis=1),
        aligned_rgb=img,
        valid_mask=rng.random((24, 32)) > 0.2,
        flow=rng.normal(size=(24, 32, 2)).astype(np.float32),
        keyflow=rng.uniform(0, 30, (5, 4)),
        e_kpa_history=[{"stage": "stage1", "e_kpa": 20.0}, {"stage": "stage2", "e_kpa": 3.5}, 1.25],
        e_kpa_stage1=20.0,
        e_kpa_final=1.25,
        poses={"target": Pose(rot_z(0.3), [1.0, 2.0, 3.0])},
        change_mask=rng.random((24, 32)) > 0.9,
        change_score_map=rng.random((24, 32)).astype(np.float32),
        change_score=0.1,
        regions=[{"bbox": [1, 2, 3, 4], "area": 12, "score": 0.8}],
    )
    fields.update(kw)
    return TargetRecord(**fields)


def test_round_trip_and_index(tmp_path):
    ar = Archive(tmp_path / "arch")
    pid = ar.new_patrol("yard demo/1", site="yard", targets=["a", "b"])
    assert "/" not in pid and ar.patrols() == [pid]
    rec = _record("a", 1)
    ar.save_target(pid, rec)
    ar.save_target(pid, _record("b", 2, status="failed", message="no lock"))
    back = ar.load_target(pid, "a")
    np.testing.assert_array_equal(back.target_rgb, rec.target_rgb)
    np.testing.assert_array_equal(back.current_rgb, rec.current_rgb)
    np.testing.assert_array_equal(back.valid_mask, rec.valid_mask)
    np.testing.assert_array_equal(back.change_mask, rec.change_mask)
    np.testing.assert_allclose(back.flow, rec.flow)
    np.testing.assert_allclose(back.keyflow, rec.keyflow, atol=1e-3)
    np.testing.assert_allclose(back.poses["target"].matrix, rec.poses["target"].matrix)
    assert [h["e_kpa"] for h in back.e_kpa_history] == [20.0, 3.5, 1.25]
    assert back.e_kpa_final == 1.25 and back.regions[0]["bbox"] == [1, 2, 3, 4]
    df = ar.index()
    assert list(df.columns) == list(INDEX_COLUMNS)
    assert list(df.target_id) == ["a", "b"] and list(df.status) == ["ok", "failed"]
    assert ar.archived_targets(pid) == {"a", "b"}
    # saving again replaces, does not duplicate
    ar.save_target(pid, _record("a", 3))
    assert len(ar.index()) == 2
    info = ar.finish_patrol(pid, "complete")
    assert info["status"] == "complete" and info["finished_utc"]


def test_history_across_patrols_and_bad_ids(tmp_path):
    ar = Archive(tmp_path)
    p1 = ar.new_patrol("m", patrol_id="20260101T000000Z-m-0001")
    p2 = ar.new_patrol("m", patrol_id="20260102T000000Z-m-0002")
    ar.save_target(p2, _record("a", 2, e_kpa_final=2.0))
    ar.save_target(p1, _record("a", 1, e_kpa_final=5.0))
    h = ar.target_history("a")
    assert list(h.patrol_id) == [p1, p2] and list(h.e_kpa_final) == [5.0, 2.0]
    with pytest.raises(ConfigError, match="safe name"):
        _record("../evil", 0)
    with pytest.raises(InputFileError, match="no patrol"):
        ar.save_target("nope", _record("x", 0))
    with pytest.raises(ConfigError, match="already exists"):
        ar.new_patrol("m", patrol_id=p1)


def test_index_repairs_from_disk(tmp_path):
    ar = Archive(tmp_path)
    pid = ar.new_patrol("m")
    ar.save_target(pid, _record("a", 1))
    ar.save_target(pid, _record("b", 2))
    ar.index_path.unlink()  # as if killed between the folder rename and the index write
    assert set(ar.index().target_id) == {"a", "b"}
    assert ar.index_path.is_file()


_CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    sys.path.insert(0, {tests!r})
    import rephoto.archive as A
    import rephoto.archive.entry as entry
    from test_archive import _record
    ar = A.Archive({root!r})
    pid = ar.new_patrol("killme", patrol_id="20260101T000000Z-killme-0001", targets=["t1", "t2", "t3"])
    ar.save_target(pid, _record("t1", 1))
    ar.save_target(pid, _record("t2", 2))
    real = entry._write_file
    count = [0]
    def slow(path, data):
        real(path, data)
        count[0] += 1
        if count[0] == 3:  # third target: a few files written, meta.json not yet
            print("MID", flush=True)
            time.sleep(60)
    entry._write_file = slow
    ar.save_target(pid, _record("t3", 3))
    print("DONE", flush=True)
    """
)


def test_patrol_killed_halfway_loses_nothing(tmp_path):
    root = tmp_path / "arch"
    code = _CHILD.format(tests=str(Path(__file__).parent), root=str(root))
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent.parent)}
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline().strip()  # the child prints MID while blocked inside save_target
        assert line == "MID", f"child did not reach the third target (got {line!r})"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    ar = Archive(root)
    pid = "20260101T000000Z-killme-0001"
    assert ar.archived_targets(pid) == {"t1", "t2"}
    df = ar.index()
    assert sorted(df.target_id) == ["t1", "t2"]
    for tid, seed in (("t1", 1), ("t2", 2)):
        rec = ar.load_target(pid, tid)
        np.testing.assert_array_equal(rec.target_rgb, _record(tid, seed).target_rgb)
        assert json.loads((ar.target_dir(pid, tid) / "meta.json").read_text())["status"] == "ok"
    targets = ar.patrol_dir(pid) / "targets"
    assert not (targets / "t3").exists()
    leftovers = [p.name for p in targets.iterdir() if p.name.startswith(".tmp-t3")]
    assert len(leftovers) == 1  # the half-written entry is only a hidden temp folder ...
    assert ar.cleanup() == 1  # ... which cleanup removes
    assert sorted(p.name for p in targets.iterdir()) == ["t1", "t2"]
    assert ar.patrol_info(pid)["status"] == "running"  # never finished: a partial patrol


def test_ids_that_look_like_missing_values_stay_strings(tmp_path):
    ar = Archive(tmp_path / "arch")
    pid = ar.new_patrol("m", site="yard", targets=["NA", "null"])
    for _ in range(2):
        ar.save_target(pid, _record("NA", 1))
    ar.save_target(pid, _record("null", 2))
    lines = ar.index_path.read_text().splitlines()
    assert len(lines) == 3, lines  # header + one row per target: re-saving "NA" replaced its row
    assert sorted(ar.index()["target_id"]) == ["NA", "null"]


def test_a_patrol_file_that_is_not_an_object_is_named(tmp_path):
    ar = Archive(tmp_path / "arch")
    pid = ar.new_patrol("m", site="yard", targets=["a"])
    (ar.patrol_dir(pid) / "patrol.json").write_text("[1, 2]")
    with pytest.raises(InputFileError, match=r"patrol\.json must hold a JSON object"):
        ar.patrol_info(pid)
