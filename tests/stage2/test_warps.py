from __future__ import annotations

import cv2
import numpy as np

from rephoto.stage2.kadfp.augment import PhotometricConfig, photometric
from rephoto.stage2.kadfp.warps import AffineWarp, WarpConfig, dense_flows, grid_points, random_warp, warp_image


def test_random_warps_invert() -> None:
    rng = np.random.default_rng(0)
    p = grid_points(40, 60)
    kinds = set()
    for _ in range(12):
        T = random_warp(rng, 40, 60, WarpConfig(p_tps=0.5))
        kinds.add(type(T).__name__)
        assert np.abs(T.inverse(T.forward(p)) - p).max() < 1e-3
        assert np.abs(T.forward(T.inverse(p)) - p).max() < 1e-3
        assert np.abs(T.forward(p) - p).max() > 0.5  # really a warp
    assert kinds == {"AffineWarp", "TPSWarp"}


def test_warp_image_and_flows_agree(photo: np.ndarray) -> None:
    """B'(T(x)) = B(x) where valid, and the two GT flows are inverse of each other."""
    rng = np.random.default_rng(3)
    img = photo[:96, :128]
    T = random_warp(rng, 96, 128, WarpConfig(p_tps=1.0))
    _, valid = warp_image(img, T, (96, 128))
    fw, vfw, bw, vbw = dense_flows(T, (96, 128), (96, 128))
    assert 0.3 < vfw.mean() <= 1.0 and 0.3 < vbw.mean() <= 1.0
    np.testing.assert_array_equal(valid, vbw)
    ys, xs = np.nonzero(vbw)
    back = (np.stack([xs, ys], 1) + bw[ys, xs]).astype(np.float32)  # B' pixel -> B position
    # B(T^-1(y)) == B'(y): compare bilinear samples of a smoothed copy
    smooth = cv2.GaussianBlur(img, (0, 0), 2.0).astype(np.float32)
    bps, _ = warp_image(smooth.astype(np.uint8), T, (96, 128))
    s = cv2.remap(smooth, np.ascontiguousarray(back[:, :1]), np.ascontiguousarray(back[:, 1:]), cv2.INTER_LINEAR)
    assert np.abs(s.reshape(-1, 3) - bps[ys, xs]).mean() < 1.0
    # flows compose to identity: x -> x + fw(x) -> + bw(...)
    yy, xx = np.nonzero(vfw)
    q = np.stack([xx, yy], 1) + fw[yy, xx]
    qi = np.round(q).astype(int)
    back_err = np.abs(q + bw[qi[:, 1], qi[:, 0]] - np.stack([xx, yy], 1))
    assert np.median(back_err) < 0.6  # nearest-pixel lookup of bw


def test_affine_inverse_exact() -> None:
    T = AffineWarp(np.array([[1.1, 0.2, 3.0], [-0.1, 0.9, -2.0]]))
    p = np.array([[0.0, 0.0], [10.0, 5.0]])
    np.testing.assert_allclose(T.inverse(T.forward(p)), p, atol=1e-12)


def test_photometric_night_darkens_and_is_seeded(photo: np.ndarray) -> None:
    cfg = PhotometricConfig(p_apply=1.0, p_night=1.0)
    a = photometric(photo, np.random.default_rng(1), cfg)
    b = photometric(photo, np.random.default_rng(1), cfg)
    assert a.dtype == np.uint8 and a.shape == photo.shape
    np.testing.assert_array_equal(a, b)
    assert a.mean() < 0.5 * photo.mean()
    off = photometric(photo, np.random.default_rng(1), PhotometricConfig(p_apply=0.0))
    np.testing.assert_array_equal(off, photo)
