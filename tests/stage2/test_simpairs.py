from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rephoto import geometry
from rephoto.errors import ConfigError, InputFileError
from rephoto.pairformat import MANIFEST_NAME
from rephoto.sim.pairs import SimPairConfig, generate_sim_pairs
from rephoto.stage2.imageio import read_rgb
from rephoto.stage2.kadfp.augment import PhotometricConfig
from rephoto.stage2.kadfp.data import DataConfig, PosedPairDataset
from rephoto.stage2.kadfp.simpairs import SimPairDataset, load_gt_flow, load_sim_pairs
from rephoto.stage2.kadfp.train import PRESETS, build_datasets, train

TINY = SimPairConfig(
    sites=("yard",),
    max_viewpoints=2,
    pairs_per_viewpoint=1,
    width=160,
    height=120,
    p_change=1.0,
    each_lighting=True,
    target_lightings=("noon",),
    current_lightings=("noon", "night"),
    seed=3,
)


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_sim_pairs(tmp_path_factory.mktemp("sim") / "pairs", TINY)


def _correspondences(rec) -> tuple[np.ndarray, np.ndarray]:
    flow, valid = load_gt_flow(rec)
    ys, xs = np.nonzero(valid)
    a = np.stack([xs, ys], axis=1).astype(np.float64)
    return a, a + flow[ys, xs]


def test_layout_and_records(sim_dir: Path) -> None:
    recs = load_sim_pairs(sim_dir)
    assert len(recs) == 4  # 2 viewpoints × 1 pose pair × 2 current lightings
    assert [r.lighting_current for r in recs] == ["noon", "night", "noon", "night"]
    for r in recs:
        t, c = read_rgb(r.target), read_rgb(r.current)
        assert t.shape == c.shape == (120, 160, 3)
        assert (r.K_target.width, r.K_target.height) == (r.K_current.width, r.K_current.height) == (160, 120)
        assert r.changes, "p_change=1 gives scene changes on every viewpoint"
        assert 0.3 <= r.valid_fraction < 1.0
        d = np.linalg.norm(r.pose_target.center - r.pose_current.center)
        assert 0.0 < d <= np.sqrt(3) * 0.5 + 1e-9  # ±0.5 m per axis around the target
        ang = geometry.rotation_angle(r.pose_target.R, r.pose_current.R)
        assert ang <= np.radians(5.0 * np.sqrt(2)) + 1e-9
    # same pose pair under noon and night: identical geometry, much darker current image
    assert recs[0].pose_current.matrix.tolist() == recs[1].pose_current.matrix.tolist()
    assert read_rgb(recs[1].current).mean() < 0.5 * read_rgb(recs[0].current).mean()
    # the evaluation-only flow is marked as such in the manifest
    m = json.loads((sim_dir / MANIFEST_NAME).read_text())
    assert all(p["gt_flow_eval_only"].startswith("eval_only/") for p in m["pairs"])


def test_gt_flow_satisfies_stored_epipolar_geometry(sim_dir: Path) -> None:
    """SED of the GT flow under F from the stored K and poses is ~0; under another pair's F it is not."""
    recs = load_sim_pairs(sim_dir)
    for r in recs:
        a, b = _correspondences(r)
        assert len(a) > 1000
        F = geometry.fundamental_from_poses(r.K_target, r.pose_target, r.K_current, r.pose_current)
        e = geometry.sampson_error(F, a, b)
        assert np.median(e) < 0.05 and np.percentile(e, 99) < 0.5, (r.id, np.median(e))
    a, b = _correspondences(recs[0])
    other = recs[2]
    F_wrong = geometry.fundamental_from_poses(other.K_target, other.pose_target, other.K_current, other.pose_current)
    assert np.median(geometry.sampson_error(F_wrong, a, b)) > 0.5


def test_dataset_round_trip_keeps_F_consistent(sim_dir: Path) -> None:
    """After the dataset's random crops, F still fits the GT correspondences mapped into the crops."""
    cfg = DataConfig(crop_hw=(64, 96), max_keypoints=16, photometric=PhotometricConfig(p_apply=0.0))
    ds = SimPairDataset(sim_dir, cfg, seed=0)
    assert isinstance(ds, PosedPairDataset) and len(ds) == 4
    for i in (0, 3):
        s = ds[i]["pose"]
        assert s["valid"] == 1.0 and s["img1"].shape == (3, 64, 96)
        rec = ds.records[i]
        a, b = _correspondences(rec)
        A1 = s["K1"].astype(np.float64) @ np.linalg.inv(rec.K_target.K)  # full image -> crop pixels
        A2 = s["K2"].astype(np.float64) @ np.linalg.inv(rec.K_current.K)
        ca = np.c_[a, np.ones(len(a))] @ A1.T
        cb = np.c_[b, np.ones(len(b))] @ A2.T
        e = geometry.sampson_error(s["F"].astype(np.float64), ca[:, :2], cb[:, :2])
        assert np.median(e) < 0.05
        assert np.median(geometry.sampson_error(s["F"].astype(np.float64), ca[:, :2], cb[:, :2] + [0, 3])) > 1.0


def test_training_finds_sim_pairs_and_skips_done_work(sim_dir: Path) -> None:
    data = build_datasets([sim_dir.parent], PRESETS["tiny"])
    assert len(data) == 4  # the 4 posed pairs only: their images are not also used as photo warps
    assert all(isinstance(d, PosedPairDataset) for d in data.datasets)
    mtime = (sim_dir / MANIFEST_NAME).stat().st_mtime_ns
    assert generate_sim_pairs(sim_dir, TINY) == sim_dir
    assert (sim_dir / MANIFEST_NAME).stat().st_mtime_ns == mtime


def test_config_and_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown site 'moon'"):
        SimPairConfig(sites=("moon",))
    with pytest.raises(ConfigError, match="unknown lighting 'eclipse'"):
        SimPairConfig(current_lightings=("eclipse",))
    with pytest.raises(InputFileError, match=r"simpairs\.json does not exist"):
        load_sim_pairs(tmp_path)
    (tmp_path / MANIFEST_NAME).write_text('{"format": "other"}')
    with pytest.raises(InputFileError, match="format"):
        load_sim_pairs(tmp_path)


def test_tiny_training_on_sim_pairs_uses_sed(sim_dir: Path, tmp_path: Path) -> None:
    ckpt = train("tiny", tmp_path / "ckpt", data_dirs=[sim_dir], progress=False)
    assert ckpt.is_file()
    rows = [json.loads(ln) for ln in (tmp_path / "ckpt" / "loss_log.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all(r["sed"] > 0 for r in rows)  # posed pairs -> the SED term is active
