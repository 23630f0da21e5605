from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from skimage import data

from rephoto.bench import align as bench
from rephoto.errors import ConfigError
from rephoto.sim.pairs import benchmark_config
from rephoto.stage2.kadfp.checkpoint import save_checkpoint
from rephoto.stage2.kadfp.config import MODEL_PRESETS
from rephoto.stage2.kadfp.model import KADFP

SIM = replace(
    benchmark_config(quick=True),
    sites=("yard",),
    max_viewpoints=1,
    width=160,
    height=120,
    current_lightings=("noon", "night"),
    p_change=0.0,
    max_offset_m=0.2,  # small motions at 160×120 px: DIS is reliable there, so the test is stable
    max_angle_deg=2.0,
)


def _row(rows, suite, cond, method, config=""):
    (r,) = [r for r in rows if (r["suite"], r["condition"], r["method"], r["config"]) == (suite, cond, method, config)]
    return r


@pytest.fixture
def tiny_checkpoint(tmp_path: Path) -> Path:
    """An untrained tiny KADFP checkpoint: exercises the KADFP path, not its accuracy."""
    torch.manual_seed(0)
    cfg = MODEL_PRESETS["tiny"]
    return save_checkpoint(tmp_path / "ckpt" / "checkpoint.pt", KADFP(cfg), cfg, step=0)


def test_bench_on_two_tiny_pairs(tmp_path: Path, tiny_checkpoint: Path) -> None:
    cfg = bench.tiny_config(SIM)
    rows = bench.run(
        tmp_path / "bench",
        methods=("dis", "kadfp", "kadfp_cnn", "dis_lk"),
        checkpoints={"kadfp": tiny_checkpoint},
        config=cfg,
        quick=True,
    )
    assert all(set(bench.COLUMNS) <= set(r) for r in rows)
    skipped = _row(rows, "all", "-", "kadfp_cnn")
    assert skipped["note"].startswith("skipped: no checkpoint") and "rephoto train kadfp" in skipped["note"]
    for cond in ("noon", "night"):
        zero, dis = _row(rows, "sim", cond, "zero"), _row(rows, "sim", cond, "dis")
        assert zero["pairs"] == dis["pairs"] == 1
        assert zero["epe_px"] > 2.0  # the poses differ: doing nothing is measurably wrong
        assert dis["epe_px"] < 0.6 * zero["epe_px"], (cond, dis["epe_px"], zero["epe_px"])
    noon_dis = _row(rows, "sim", "noon", "dis")
    assert noon_dis["kf_count"] > 20 and noon_dis["kf_median_px"] < 1.0
    noon_zero = _row(rows, "sim", "noon", "zero")
    assert noon_dis["kf_median_px"] < noon_zero["kf_median_px"]
    assert noon_dis["kf_good"] > 20 > noon_zero["kf_good"]  # zero flow's "key flows" are wrong ones
    # the ground-truth flow: no dense error, and its key flow's error is the keypoints' own
    truth = _row(rows, "sim", "noon", "gt")
    assert truth["epe_px"] < 1e-4 and truth["kf_count"] >= noon_dis["kf_count"] * 0.8
    assert 0 < truth["kf_median_px"] < 1.0
    assert any(t["method"] == "gt" and "floor" in t["target"] for t in out_targets(tmp_path))
    # the (untrained) KADFP checkpoint runs through the same scoring, and in the curve
    k = _row(rows, "sim", "noon", "kadfp")
    assert k["note"] == "" and np.isfinite(k["epe_px"]) and k["seconds"] > 0
    assert _row(rows, "curve", "sim dusk+night", "dis", "long_side=160")["pairs"] == 1
    assert any(r["suite"] == "curve" and r["method"] == "kadfp" for r in rows)
    out = json.loads((tmp_path / "bench" / "align.json").read_text())
    # the command names what ran, so it reproduces the table
    want = f"rephoto bench align --quick --methods dis,kadfp,kadfp_cnn,dis_lk --checkpoint kadfp={tiny_checkpoint}"
    assert out["command"] == want and len(out["rows"]) == len(rows)
    assert any(t["method"] == "kadfp" and t["met"] is False for t in out["targets"])
    # the refinement ablation: same dense flow as DIS, key flow under the refined rule
    lk = _row(rows, "sim", "noon", "dis_lk")
    assert lk["epe_px"] == noon_dis["epe_px"] and lk["kf_count"] > 20
    md = (tmp_path / "bench" / "align.md").read_text()
    assert "| sim | night | dis |" in md and "#### Targets" in md


def out_targets(tmp_path: Path) -> list[dict]:
    return json.loads((tmp_path / "bench" / "align.json").read_text())["targets"]


def test_keyflow_radius_override_tightens_every_rule(tmp_path: Path) -> None:
    cfg = replace(bench.tiny_config(SIM), curve_long_sides=())
    own = bench.run(tmp_path / "own", methods=("dis",), config=cfg, quick=True)
    tight = bench.run(tmp_path / "tight", methods=("dis",), config=replace(cfg, keyflow_radius=0.5), quick=True)
    for m in ("dis", "gt"):
        a, b = _row(own, "sim", "noon", m), _row(tight, "sim", "noon", m)
        assert b["kf_count"] < a["kf_count"] and b["kf_median_px"] < a["kf_median_px"], (m, a, b)
    command = json.loads((tmp_path / "tight" / "align.json").read_text())["command"]
    assert command.endswith("--keyflow-radius 0.5")
    with pytest.raises(ConfigError, match="--keyflow-radius"):
        replace(cfg, keyflow_radius=0.0)


def test_ground_truth_flow_needs_its_pair() -> None:
    oracle = bench.GroundTruthFlow()
    img = np.zeros((12, 16, 3), np.uint8)
    with pytest.raises(ValueError, match="set_truth"):
        oracle.flow_pair(img, img)
    gt = np.full((12, 16, 2), 1.5, np.float32)
    valid = np.ones((12, 16), bool)
    valid[0] = False
    oracle.set_truth(gt, valid)
    fw, bw = oracle.flow_pair(img, img)
    assert np.all(fw[1:] == 1.5) and np.all(fw[0] > 16) and not bw.any()


def test_dense_and_keyflow_errors() -> None:
    gt = np.zeros((20, 30, 2), np.float32)
    gt[..., 0] = 4.0
    valid = np.ones((20, 30), bool)
    valid[:, :5] = False
    flow = gt + np.array([2.0, 0.0], np.float32)  # 2 px off everywhere
    e = bench.dense_errors(flow, gt, valid)
    assert e["epe_px"] == pytest.approx(2.0) and e["out1"] == 1.0 and e["out3"] == 0.0
    kf = np.array([[10.0, 10.0, 14.5, 10.0], [20.2, 5.5, 24.2, 5.5], [2.0, 3.0, 6.0, 3.0]], np.float32)
    err = bench.keyflow_errors(kf, gt, valid)
    np.testing.assert_allclose(err, [0.5, 0.0], atol=1e-5)  # the third starts on invalid GT


def test_real_synth_cases_have_exact_gt(tmp_path: Path) -> None:
    real = tmp_path / "real"
    (real / "sacre_coeur" / "mapping").mkdir(parents=True)
    cv2.imwrite(str(real / "sacre_coeur" / "mapping" / "x.jpg"), cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR))
    cfg = replace(bench.tiny_config(SIM), real_photos=1, real_long_side=256)
    cases = bench.real_synth_cases(real, cfg)
    assert [c[0] for c in cases] == list(bench.REAL_LIGHTINGS)
    _, target, current, gt, valid, _ = cases[0]  # "none": geometry only
    assert target.shape == current.shape == (256, 256, 3) and valid.mean() > 0.8
    ys, xs = np.mgrid[0:256, 0:256].astype(np.float32)
    back = cv2.remap(current, xs + gt[..., 0], ys + gt[..., 1], cv2.INTER_LINEAR).astype(float)
    inner = np.zeros_like(valid)
    inner[8:-8, 8:-8] = True
    m = valid & inner
    err_gt = np.abs(back[m] - target[m]).mean()
    err_zero = np.abs(current[m].astype(float) - target[m]).mean()
    assert err_gt < 0.3 * err_zero
    by_kind = {c[0]: c[2] for c in cases}
    assert by_kind["night"].mean() < 0.4 * current.mean()
    assert by_kind["dusk"].mean() < 0.6 * current.mean()
    warm = by_kind["white_balance"].reshape(-1, 3).mean(0) - current.reshape(-1, 3).mean(0)
    assert warm[0] > 5 and warm[2] < -5  # 3200 K light under a daylight balance: red up, blue down


def test_real_photos_are_the_held_out_strecha_scenes_in_turn(tmp_path: Path) -> None:
    real = tmp_path / "real"
    for scene, n in (("a", 3), ("b", 1)):
        (real / "strecha" / scene / "images").mkdir(parents=True)
        for i in range(n):
            (real / "strecha" / scene / "images" / f"{i}.jpg").touch()
    (real / "sacre_coeur" / "mapping").mkdir(parents=True)
    (real / "sacre_coeur" / "mapping" / "trained_on.jpg").touch()
    names = [p.relative_to(real).as_posix() for p in bench.real_photo_paths(real, 5)]
    assert names == ["strecha/a/images/0.jpg", "strecha/b/images/0.jpg", "strecha/a/images/1.jpg",
                     "strecha/a/images/2.jpg", "sacre_coeur/mapping/trained_on.jpg"]
    assert len(bench.real_photo_paths(real, 2)) == 2


def _target_row(cond: str, method: str, median: float, count: float, good: float | None = None) -> dict:
    return {
        "suite": "sim",
        "condition": cond,
        "method": method,
        "config": "",
        "note": "",
        "kf_median_px": median,
        "kf_count": count,
        "kf_good": count if good is None else good,
        "seconds": 0.2,
    }


def _targets(rows: list[dict]) -> dict:
    return {(t["target"].split(":")[0], t["method"]): t for t in bench.check_targets(rows, (320, 240))}


def test_targets_no_key_flow_is_a_miss_and_an_unmeasured_condition_is_open() -> None:
    targets = _targets([_target_row("night", "dis", 0.4, 250), _target_row("night", "kadfp", float("nan"), 0)])
    assert targets[("sim night", "dis")]["met"] is True
    assert targets[("sim night", "kadfp")]["met"] is False  # measured, and no key flow survived
    assert targets[("sim dusk", "kadfp")]["met"] is None  # no dusk pairs at all
    checked = bench.check_targets([_target_row("night", "kadfp", 0.4, 250)], (320, 240))
    real = [t for t in checked if t["target"].startswith("real photos")]
    assert len(real) == 4 * len(bench.REAL_LIGHTINGS) and all(t["met"] is None for t in real)  # none measured
    speed = targets[("<= 0.5 s per 320×240 sim pair", "kadfp")]
    assert speed["met"] is True and speed["value"] == "0.2 s"


def _real_row(cond: str, method: str, epe: float, kf: float, count: float) -> dict:
    return {"suite": "real_synth", "condition": cond, "method": method, "config": "", "note": "",
            "epe_median_px": epe, "kf_median_px": kf, "kf_count": count}


def test_real_photo_targets_ask_for_dis_or_better_and_a_fifth_better_in_the_dark() -> None:
    rows = [_real_row("overcast", "dis", 0.30, 0.20, 500), _real_row("overcast", "kadfp", 0.30, 0.19, 500),
            _real_row("dusk", "dis", 0.50, 0.30, 400), _real_row("dusk", "kadfp", 0.45, 0.20, 399)]
    get = {(r["condition"], r["method"], k): r[k] for r in rows for k in ("epe_median_px", "kf_median_px", "kf_count")}
    t = {x["target"]: x["met"] for x in bench.real_photo_targets(lambda _s, c, m, k: get.get((c, m, k), float("nan")))}
    assert t["real photos, overcast: median dense error <= 1× DIS's"] is True  # a tie is enough in mild light
    assert t["real photos, overcast: key flows per pair >= DIS's"] is True
    assert t["real photos, dusk: median dense error <= 0.8× DIS's"] is False  # 0.9× is not a fifth better
    assert t["real photos, dusk: key-flow error <= 0.8× DIS's"] is True
    assert t["real photos, dusk: key flows per pair >= DIS's"] is False
    assert t["real photos, night: key-flow error <= 0.8× DIS's"] is None  # not measured


def test_beating_the_baselines_needs_a_lower_median_and_as_many_good_key_flows() -> None:
    base = [_target_row("dusk", "dis", 0.30, 400, 380), _target_row("dusk", "sift", 0.25, 500, 480)]
    fewer = _targets([*base, _target_row("dusk", "kadfp", 0.20, 450, 440)])
    assert fewer[("sim dusk", "kadfp")]["met"] is False  # more precise, but fewer good key flows than SIFT
    assert fewer[("sim dusk", "dis")]["met"] is True  # the baselines only need the absolute target
    worse = _targets([*base, _target_row("dusk", "kadfp_raw", 0.26, 600, 580)])
    assert worse[("sim dusk", "kadfp_raw")]["met"] is False  # more, but a higher median than SIFT
    alone = _targets([_target_row("dusk", "kadfp", 0.20, 600, 590)])
    assert alone[("sim dusk", "kadfp")]["met"] is None  # no baselines measured: not "beating" them
    both = _targets([*base, _target_row("dusk", "kadfp", 0.24, 520, 500)])
    assert both[("sim dusk", "kadfp")]["met"] is True
    assert both[("sim dusk", "kadfp")]["value"] == "0.24 px, 520 (500 within 1 px)"


def test_scenes_of_a_site_trained_on_are_not_scored(tmp_path: Path) -> None:
    """Herz-Jesus-P8 is the church of Herz-Jesus-P25: a checkpoint trained on P25 is never scored on P8."""
    real = tmp_path / "real"
    for scene in ("Herz-Jesus-P8", "Herz-Jesus-P25", "fountain-P11"):
        (real / "strecha" / scene / "images").mkdir(parents=True)
        (real / "strecha" / scene / "images" / "0000.jpg").touch()
    model = KADFP(MODEL_PRESETS["tiny"])
    ckpt = save_checkpoint(tmp_path / "p25.pt", model, model.cfg, step=1, extra={"train_scenes": ["Herz-Jesus-P25"]})
    skip = bench.trained_sites_of({"kadfp": ckpt}, {"kadfp": bench.ZeroFlow(), "dis": bench.ZeroFlow()})
    assert skip == {"Herz-Jesus"}
    assert [p.name for p in bench.held_out_scenes(real, skip)] == ["fountain-P11"]
    assert [p.parts[-3] for p in bench.real_photo_paths(real, 5, skip)] == ["fountain-P11"]
    assert len(bench.real_photo_paths(real, 5)) == 3  # nothing trained on: every scene is scored


def test_each_fusion_variant_takes_out_its_own_part() -> None:
    shipped = bench.KADFPInferenceConfig()
    prev = bench.fusion_variant("kadfp_prev", shipped)
    assert prev.fuse.variational is None and prev.fuse.dis_margin == 0 and not prev.fuse.dis_backward
    assert prev.refine.fallback_radius is None
    novr = bench.fusion_variant("kadfp_novr", shipped)
    assert novr.fuse.variational is None and novr.fuse.dis_margin == shipped.fuse.dis_margin
    assert novr.refine == shipped.refine and bench.fusion_variant("kadfp_nodisbw", shipped).fuse.dis_backward is False


def test_a_pair_counts_as_worse_only_past_the_better_candidate_on_that_pair() -> None:
    tallies = {("night", m): bench.Tally(pair_epe=v) for m, v in (
        ("kadfp", [0.50, 1.00, 0.30, float("nan")]),  # the 4th failed: worse
        ("dis", [0.40, 2.00, 0.30, 0.50]),
        ("kadfp_raw", [2.00, 0.99, 0.90, 0.50]))}
    assert bench.worse_than_candidates(tallies, "night") == 2  # pair 1 (0.50 > 0.40·1.02) and the failed one
    assert np.isnan(bench.worse_than_candidates(tallies, "dusk"))


def test_strecha_neighbours_are_scored_as_taken_and_relit(real_dir: Path) -> None:
    cfg = bench.AlignBenchConfig(strecha_pairs_per_scene=1, strecha_long_side=256)
    cases = bench.strecha_cases(real_dir, cfg, {"Herz-Jesus"})
    conds = [c[0] for c in cases]
    assert conds[:3] == ["neighbours", "neighbours/dusk", "neighbours/night"] and len(cases) % 3 == 0
    taken, night = cases[0][2], cases[2][2]
    assert night.shape == taken.shape and night.mean() < 0.5 * taken.mean()  # the current view, darkened
    np.testing.assert_array_equal(cases[2][1], cases[0][1])  # the target stays as taken
    assert all(c[5] is not None for c in cases)  # each with the true F
