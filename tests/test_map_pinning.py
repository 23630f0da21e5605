"""A map update never swaps a map under a patrol that is reading it.

A patrol process loads its ``SiteMap`` (pinned to one version folder) and keeps re-reading that
version's files while another process publishes new versions through ``mapstore``'s own staging and
publish; a third process loads the current map over and over. The pinned version stays byte for byte
as it was, every version a reader reaches through CURRENT is whole (all its files, all from one
build), CURRENT only moves forward, and no old version is removed. Registering new target photos into
the current version in place (``_register_targets``) replaces ``targets.json`` whole for a reader.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import time
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from rephoto import geometry as g
from rephoto import sitemap
from rephoto.mission import parse_mission
from rephoto.stage1 import mapstore
from rephoto.stage1.calibration import calibrate_from_poses, save_calibration

MISSION = """\
schema_version: 1
name: pinning test
site: {kind: sim, name: indoor}
targets:
  - {id: gauge_1, viewpoint: gauge_1}
  - {id: gauge_2, viewpoint: gauge_2}
"""
K = g.Intrinsics(500.0, 500.0, 319.5, 239.5, 640, 480)
N_NEW = 5  # versions published while the patrol reads
WAIT_S = 60.0  # every wait on a child has a timeout


def _mission():
    return parse_mission(MISSION, Path("m.yaml"))


def _publish(mroot: Path, stamp: int) -> Path:
    """One version through mapstore's staging and publish; every file carries ``stamp``."""
    with mapstore.staging(mroot) as st:
        mapstore.write_json(st / mapstore.MANIFEST, {"kind": "build", "config": {"intrinsics": asdict(K)},
                                                     "stamp": stamp})
        shots = [g.camera_pose_from_vehicle(np.array(p, float), 0.1 * stamp) for p in
                 ([0, 0, 0], [0, 1, 0], [0, 0, -1], [1, 0, 0])]
        save_calibration(calibrate_from_poses(*shots), st)
        mapstore.write_json(st / sitemap.SITEMAP_FILE, {"built_unix": time.time(), "anchor": None, "stamp": stamp})
        mapstore.write_json(st / sitemap.TARGETS_FILE, {
            tid: {"R": np.eye(3).tolist(), "t": [0.0, float(i), float(stamp)], "image": f"{tid}.png",
                  "photo_sha": ""} for i, tid in enumerate(("gauge_1", "gauge_2"))})
        np.save(st / "index.npy", np.full(50_000, stamp, np.int64))  # 400 kB: what localization would read
        return mapstore.publish(mroot, st)


def _hashes(version: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(version.iterdir()) if p.is_file()}


def _check_whole(sm: sitemap.SiteMap) -> int:
    """A loaded map is one build's: manifest, sitemap, targets and the big file share one stamp."""
    v = sm.version
    stamp = mapstore.read_manifest(v)["stamp"]
    assert mapstore.read_manifest(v)["version"] == v.name == f"v{stamp:04d}"
    assert sm.info["stamp"] == stamp and sm.targets["gauge_2"].pose.t[2] == stamp
    assert (np.load(v / "index.npy") == stamp).all()
    return stamp


# ---- the child processes (spawned) --------------------------------------------------------------


def _patrol(root: str, loaded, stop, out) -> None:
    """Load the site map once, then keep reading the pinned version until told to stop."""
    sm = sitemap.load_site_map(_mission(), root)
    first = _hashes(sm.version)
    loaded.set()
    reads, changed = 0, []
    while not stop.is_set() or reads == 0:
        now = _hashes(sm.version)
        changed += [n for n in first if now.get(n) != first[n]]
        reads += 1
        time.sleep(0.002)  # leave the shared cores to the writer
    out.put({"version": sm.version.name, "hashes": first, "changed": sorted(set(changed)), "reads": reads})


def _publisher(root: str, start) -> None:
    start.wait(WAIT_S)
    mroot = sitemap.map_root(_mission(), root)
    for stamp in range(2, 2 + N_NEW):
        _publish(mroot, stamp)
        time.sleep(0.1)  # let the readers meet each version


def _loader(root: str, ready, start, stop, out) -> None:
    """Load the current map over and over: each must be whole; record the versions seen, in order."""
    ready.set()
    start.wait(WAIT_S)
    seen, errors = [], []
    while not stop.is_set():
        try:
            seen.append(_check_whole(sitemap.load_site_map(_mission(), root)))
        except Exception as e:  # reported to the parent, which fails the test
            errors.append(repr(e))
        time.sleep(0.002)
    out.put({"seen": seen, "errors": errors[:3]})


# ---- the tests ----------------------------------------------------------------------------------


def _join(procs: list) -> None:
    for p in procs:
        p.join(WAIT_S)
        if p.is_alive():
            p.kill()
            p.join(WAIT_S)


def test_a_patrol_keeps_its_version_while_new_ones_are_published(tmp_path):
    m = _mission()
    mroot = sitemap.map_root(m, tmp_path)
    v1 = _publish(mroot, 1)
    at_start = _hashes(v1)
    ctx = mp.get_context("spawn")
    loaded, ready, start, stop = ctx.Event(), ctx.Event(), ctx.Event(), ctx.Event()
    patrol_out, loader_out = ctx.Queue(), ctx.Queue()
    patrol = ctx.Process(target=_patrol, args=(str(tmp_path), loaded, stop, patrol_out))
    loader = ctx.Process(target=_loader, args=(str(tmp_path), ready, start, stop, loader_out))
    publisher = ctx.Process(target=_publisher, args=(str(tmp_path), start))
    for p in (patrol, loader, publisher):
        p.start()
    try:
        assert loaded.wait(WAIT_S) and ready.wait(WAIT_S), "the patrol or the loader did not start"
        start.set()
        publisher.join(WAIT_S)
        time.sleep(0.2)  # the readers go on a little after the last switch
    finally:
        stop.set()
        got, loads = patrol_out.get(timeout=WAIT_S), loader_out.get(timeout=WAIT_S)
        _join([patrol, loader, publisher])
    assert publisher.exitcode == 0 and patrol.exitcode == 0 and loader.exitcode == 0
    assert got["version"] == "v0001" and got["hashes"] == at_start
    assert got["changed"] == [], f"files of the pinned version changed under the patrol: {got['changed']}"
    assert loads["errors"] == [], f"a reader saw a version that was not whole: {loads['errors']}"
    assert loads["seen"] == sorted(loads["seen"]) and loads["seen"][-1] == 1 + N_NEW  # CURRENT only moves on
    assert len(set(loads["seen"])) >= 3  # the loader met versions while they were being published
    assert mapstore.versions(mroot) == [f"v{i:04d}" for i in range(1, 2 + N_NEW)]  # none removed
    assert _hashes(v1) == at_start and sitemap.load_site_map(m, tmp_path).version.name == f"v{1 + N_NEW:04d}"
    print(f"patrol re-read v0001 {got['reads']} times; loader saw versions {sorted(set(loads['seen']))}")


class _Loc:
    """A fake localizer: the photo's first pixel value is its pose's z."""

    def localize(self, rgb, K):
        t = [0.0, 0.0, float(rgb[0, 0, 0])]
        return type("R", (), {"to_json": lambda self: {"R": np.eye(3).tolist(), "t": t}})()


def _photo(folder: Path, tid: str, value: int) -> Path:
    p = folder / f"{tid}.png"
    cv2.imwrite(str(p), np.full((16, 16, 3), value, np.uint8))
    return p


def _registrar(root: str, photos_dir: str, base: dict, start, rounds: int) -> None:
    """Register one more target photo into the current version per round, as ``update_map`` does."""
    version = mapstore.resolve(sitemap.map_root(_mission(), root))
    photos = {k: Path(v) for k, v in base.items()}
    start.wait(WAIT_S)
    for i in range(rounds):
        photos[f"new_{i}"] = _photo(Path(photos_dir), f"new_{i}", 20 + i % 200)
        sitemap.store._register_targets(version, photos, _Loc(), 0.0)


def test_registering_targets_in_place_replaces_targets_json_whole(tmp_path):
    m = _mission()
    version = _publish(sitemap.map_root(m, tmp_path), 1)
    folder = tmp_path / "photos"
    folder.mkdir()
    base = {f"old_{i}": _photo(folder, f"old_{i}", 20 + i % 200) for i in range(150)}  # a big targets.json
    sitemap.store._register_targets(version, {**base, **{t: _photo(folder, t, 77) for t in ("gauge_1", "gauge_2")}},
                              _Loc(), 0.0)
    base = {**base, "gauge_1": folder / "gauge_1.png", "gauge_2": folder / "gauge_2.png"}
    ctx = mp.get_context("spawn")
    start, rounds = ctx.Event(), 20
    proc = ctx.Process(target=_registrar, args=(str(tmp_path), str(folder), {k: str(v) for k, v in base.items()},
                                                start, rounds))
    proc.start()
    sizes = []
    try:
        start.set()
        while proc.is_alive():  # read as a patrol loading its map does, while the file is replaced
            sizes.append(len(json.loads((version / sitemap.TARGETS_FILE).read_text())))
            assert sitemap.load_site_map(m, tmp_path).targets["gauge_1"].pose.t[2] == 77
            time.sleep(0.002)
    finally:
        _join([proc])
    assert proc.exitcode == 0
    assert sizes == sorted(sizes) and all(len(base) <= n <= len(base) + rounds for n in sizes)
    assert len(json.loads((version / sitemap.TARGETS_FILE).read_text())) == len(base) + rounds
    print(f"read targets.json {len(sizes)} times while it was replaced, sizes {sizes[0]}..{sizes[-1]}")
