"""Photos from different cameras: the current view is put on the target's grid before dense flow."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from skimage import data

from rephoto.geometry import Intrinsics
from rephoto.stage2 import regrid
from rephoto.stage2.align import align_images
from rephoto.stage2.methods import AlignmentFailed, DISMethod
from rephoto.stage2.regrid import Regrid

# A textured plane seen by a virtual camera K0: any camera K at the same pose sees x = K K0⁻¹ x0.
K0 = Intrinsics(600.0, 600.0, 383.5, 383.5, 768, 768)
KT = Intrinsics(500.0, 500.0, 159.5, 119.5, 320, 240)  # the target camera
KC = Intrinsics(750.0, 750.0, 239.5, 179.5, 480, 360)  # another camera: 1.5× zoom, another size


@pytest.fixture(scope="module")
def texture() -> np.ndarray:
    return cv2.resize(data.astronaut(), (768, 768), interpolation=cv2.INTER_AREA)


def _view(texture: np.ndarray, K: Intrinsics, shift: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    G = K.K @ np.linalg.inv(K0.K)
    G[:2, 2] += shift
    return cv2.warpPerspective(texture, G, (K.width, K.height), flags=cv2.INTER_LINEAR)


def _true_current(pts_target: np.ndarray) -> np.ndarray:
    """Where a target pixel is in the current image (same pose, camera KC)."""
    G = KT.K @ np.linalg.inv(KC.K)
    q = np.c_[pts_target, np.ones(len(pts_target))] @ np.linalg.inv(G).T
    return q[:, :2] / q[:, 2:3]


def test_regrid_maps_points_and_flows_both_ways() -> None:
    g = regrid.from_intrinsics(KT, KC, (240, 320), (360, 480))
    assert g.source == "intrinsics" and g.scale == pytest.approx(500 / 750)
    pts = np.array([[0.0, 0.0], [239.5, 179.5], [479.0, 359.0]])
    np.testing.assert_allclose(g.to_current(g.to_grid(pts)), pts, atol=1e-9)
    np.testing.assert_allclose(g.to_grid(pts[1:2]), [[159.5, 119.5]])  # principal points meet
    fw_c, bw_c = g.flows_to_current(np.zeros((240, 320, 2), np.float32), np.zeros((240, 320, 2), np.float32))
    assert fw_c.shape == (240, 320, 2) and bw_c.shape == (360, 480, 2)
    np.testing.assert_allclose(fw_c[119, 159] + (159, 119), _true_current(np.array([[159.0, 119.0]]))[0], atol=1e-3)
    np.testing.assert_allclose(fw_c[0, 0], _true_current(np.array([[0.0, 0.0]]))[0], atol=1e-3)
    np.testing.assert_allclose(bw_c[359, 479] + (479, 359), g.to_grid(np.array([[479.0, 359.0]]))[0], atol=1e-3)
    # same camera: no resampling, the very same arrays
    same = regrid.choose((240, 320), (240, 320), KT, KT)
    img = np.zeros((240, 320, 3), np.uint8)
    assert same.identity and same.warp(img) is img


@pytest.mark.parametrize("with_intrinsics", [True, False])
def test_zoomed_copy_of_a_perfect_rephotograph_scores_zero(texture: np.ndarray, with_intrinsics: bool) -> None:
    target, current = _view(texture, KT), _view(texture, KC)
    Ks = {"K_target": KT, "K_current": KC} if with_intrinsics else {}
    res = align_images(target, current, DISMethod(), **Ks)
    assert res.aligned and res.reason == ""
    assert res.regrid.source == ("intrinsics" if with_intrinsics else "similarity")
    assert res.n_keyflow > 100
    assert res.e_kpa < 0.3  # on the common grid: nothing to correct
    # key flow: target ends in target pixels, current ends in the current photo's own pixels
    err = np.linalg.norm(res.keyflow[:, 2:4] - _true_current(res.keyflow[:, :2]), axis=1)
    assert np.median(err) < 0.3
    assert res.keyflow_grid.shape == res.keyflow.shape
    # dense flow on the target grid into current pixels; backward flow on the current grid
    assert res.flow.shape == (240, 320, 2) and res.flow_bw.shape == (360, 480, 2)
    ys, xs = np.mgrid[0:240, 0:320]
    pts = np.c_[xs.ravel(), ys.ravel()].astype(np.float64)
    truth = (_true_current(pts) - pts).reshape(240, 320, 2)
    assert np.median(np.linalg.norm(res.flow - truth, axis=-1)[16:-16, 16:-16]) < 0.2


def test_e_kpa_with_intrinsics_measures_the_real_misalignment(texture: np.ndarray) -> None:
    """A view 5 target px off: intrinsics keep the 5 px; a fitted similarity absorbs them."""
    target = _view(texture, KT)
    current = _view(texture, KC, shift=(7.5, 0.0))  # 7.5 current px = 5 target px
    known = align_images(target, current, DISMethod(), K_target=KT, K_current=KC)
    assert known.n_keyflow > 100 and known.e_kpa == pytest.approx(5.0, abs=0.4)
    fitted = align_images(target, current, DISMethod())
    assert fitted.e_kpa < 0.5


def test_unalignable_pair_of_another_size_raises_a_reason(texture: np.ndarray) -> None:
    noise = np.random.default_rng(0).integers(0, 256, (300, 400, 3), dtype=np.uint8)
    with pytest.raises(AlignmentFailed, match="could not be brought onto one grid"):
        align_images(_view(texture, KT), noise, DISMethod())


def test_same_size_path_is_unchanged(texture: np.ndarray) -> None:
    """Same size, no intrinsics: no regrid, the key flow is the paper's (keypoint ends)."""
    target = _view(texture, KT)
    current = _view(texture, KT, shift=(3.0, 2.0))
    res = align_images(target, current, DISMethod())
    assert res.regrid is None and res.keyflow_grid is None and res.keyflow_on_grid is res.keyflow
    assert res.e_kpa == pytest.approx(np.hypot(3.0, 2.0), abs=0.3)


def test_noise_against_texture_is_not_aligned(texture: np.ndarray) -> None:
    noise = np.random.default_rng(1).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    res = align_images(_view(texture, KT), noise, DISMethod())
    assert not res.aligned and "key flows" in res.reason


def _write(path: Path, img: np.ndarray) -> Path:
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return path


def test_cli_aligns_photos_of_different_sizes(tmp_path: Path, texture: np.ndarray) -> None:
    from rephoto.cli import main

    t = _write(tmp_path / "target.png", _view(texture, KT))
    c = _write(tmp_path / "current.png", _view(texture, KC))
    assert main(["align", str(t), str(c), "--out", str(tmp_path / "est"), "--method", "dis"]) == 0
    out = json.loads((tmp_path / "est" / "result.json").read_text())
    assert out["aligned"] is True and out["reason"] == "" and out["regrid"]["source"] == "similarity"
    assert out["current_size"] == [480, 360] and out["e_kpa"] < 0.5
    assert np.load(tmp_path / "est" / "flow.npy").shape == (240, 320, 2)
    k = [f"{KT.fx},{KT.fy},{KT.cx},{KT.cy}", f"{KC.fx},{KC.fy},{KC.cx},{KC.cy}"]
    argv = ["align", str(t), str(c), "--out", str(tmp_path / "K"), "--method", "dis",
            "--target-intrinsics", k[0], "--current-intrinsics", k[1]]
    assert main(argv) == 0
    assert json.loads((tmp_path / "K" / "result.json").read_text())["regrid"]["source"] == "intrinsics"
    assert main(argv[:-2]) == 2  # one camera's intrinsics alone is a usage error


@pytest.mark.parametrize("size", [(240, 320), (300, 400)])
def test_cli_unalignable_pair_exits_3_with_a_reason(tmp_path: Path, texture: np.ndarray, size) -> None:
    from rephoto.cli import main

    t = _write(tmp_path / "target.png", _view(texture, KT))
    noise = np.random.default_rng(2).integers(0, 256, (*size, 3), dtype=np.uint8)
    c = _write(tmp_path / "noise.png", noise)
    assert main(["align", str(t), str(c), "--out", str(tmp_path / "o"), "--method", "dis"]) == 3
    out = json.loads((tmp_path / "o" / "result.json").read_text())
    assert out["aligned"] is False and len(out["reason"]) > 10 and out["e_kpa"] is None
    assert (tmp_path / "o" / "overlay.png").is_file()
    # a flow exists only where the photos could be put on one grid (the same size: yes)
    assert (tmp_path / "o" / "flow.npy").exists() == (size == (240, 320))


def test_regrid_summary_is_json(texture: np.ndarray) -> None:
    g = Regrid.same((240, 320))
    assert json.loads(json.dumps(g.summary()))["source"] == "same"


def test_rotated_and_scaled_view_is_found_from_matches(texture: np.ndarray) -> None:
    """Another camera rolled 20° and zoomed out to 0.8, at 400×300: a similarity from SIFT matches."""
    a, s = np.deg2rad(20.0), 0.8
    S = np.array([[s * np.cos(a), -s * np.sin(a), 60.0], [s * np.sin(a), s * np.cos(a), 10.0], [0, 0, 1]])
    base = KT.K @ np.linalg.inv(K0.K)
    target = _view(texture, KT)
    current = cv2.warpPerspective(texture, S @ base, (400, 300), flags=cv2.INTER_LINEAR)
    res = align_images(target, current, DISMethod())
    assert res.aligned and res.regrid.source == "similarity"
    assert res.regrid.scale == pytest.approx(1 / s, rel=0.01)
    q = np.c_[res.keyflow[:, :2], np.ones(res.n_keyflow)] @ S.T
    inside = (q[:, 0] > 20) & (q[:, 0] < 380) & (q[:, 1] > 20) & (q[:, 1] < 280)
    assert inside.sum() > 50
    assert np.median(np.linalg.norm(res.keyflow[inside, 2:4] - q[inside, :2], axis=1)) < 0.3
