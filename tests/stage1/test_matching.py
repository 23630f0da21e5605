"""Mutual nearest neighbours with the ratio test, against a brute-force reference."""

import numpy as np

from rephoto.stage1.matching import MatchConfig, match_descriptors


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def _reference(a: np.ndarray, b: np.ndarray, c: MatchConfig) -> np.ndarray:
    S = a @ b.T
    order = np.argsort(-S, axis=1)
    d = np.sqrt(np.maximum(2 - 2 * np.take_along_axis(S, order[:, :2], 1), 0))
    ok = (d[:, 0] <= c.max_ratio * d[:, 1]) & (d[:, 0] <= c.max_distance)
    ok &= np.argmax(S, axis=0)[order[:, 0]] == np.arange(len(a))
    return np.stack([np.nonzero(ok)[0], order[ok, 0]], axis=1)


def test_matches_equal_the_brute_force_reference_in_any_chunking():
    rng = np.random.default_rng(0)
    b = _unit(rng.random((500, 128)))
    a = _unit(np.concatenate([b[:300] + 0.05 * rng.standard_normal((300, 128)), rng.random((400, 128))]))
    ref = _reference(a, b, MatchConfig())
    assert 250 <= len(ref) <= 300 and np.all(ref[:, 0] < 300) and np.all(ref[:, 0] == ref[:, 1])
    for chunk in (4096, 128, 1):
        assert np.array_equal(match_descriptors(a, b, MatchConfig(chunk=chunk)), ref)
    assert len(match_descriptors(a, b[:1])) == 0 and len(match_descriptors(a[:0], b)) == 0
