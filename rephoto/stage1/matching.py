"""Descriptor matching for localization: mutual nearest neighbours with Lowe's ratio test."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

from rephoto.errors import check_fields


@dataclass(frozen=True, kw_only=True)
class MatchConfig:
    max_ratio: float = 0.8
    max_distance: float = 0.7  # on unit descriptors (COLMAP's default)
    mutual: bool = True
    chunk: int = 4096
    # BLAS threads for the similarity products; one is ~2× quicker next to other work on a small CPU
    # (None: the library's default)
    blas_threads: int | None = 1

    def __post_init__(self) -> None:
        check_fields(self, {"max_ratio": 0.0 < self.max_ratio <= 1.0, "max_distance": self.max_distance > 0,
                            "chunk": self.chunk >= 1,
                            "blas_threads": self.blas_threads is None or self.blas_threads >= 1})


def match_descriptors(a: np.ndarray, b: np.ndarray, config: MatchConfig | None = None) -> np.ndarray:
    """Match N×D and M×D float32 unit descriptors. Returns K×2 int indices (into a, into b)."""
    config = config or MatchConfig()
    if len(a) == 0 or len(b) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    best_b = np.empty(len(a), dtype=np.int64)
    d1 = np.empty(len(a), dtype=np.float32)
    d2 = np.empty(len(a), dtype=np.float32)
    best_a_sim = np.full(len(b), -np.inf, dtype=np.float32)
    best_a = np.full(len(b), -1, dtype=np.int64)
    cols = np.arange(len(b))
    with threadpool_limits(limits=config.blas_threads, user_api="blas"):
        _best_pairs(a, b, config.chunk, best_b, d1, d2, best_a_sim, best_a, cols)
    ok = (d1 <= config.max_ratio * d2) & (d1 <= config.max_distance)
    if config.mutual:
        ok &= best_a[best_b] == np.arange(len(a))
    ia = np.nonzero(ok)[0]
    return np.stack([ia, best_b[ia]], axis=1)


def _best_pairs(a: np.ndarray, b: np.ndarray, chunk: int, best_b: np.ndarray, d1: np.ndarray, d2: np.ndarray,
                best_a_sim: np.ndarray, best_a: np.ndarray, cols: np.ndarray) -> None:
    """Fill the nearest/second-nearest distances per row of ``a`` and the best row per column of ``b``."""
    for s in range(0, len(a), chunk):
        sims = a[s : s + chunk] @ b.T  # chunk×M
        r = np.arange(len(sims))
        first = np.argmax(sims, axis=1)
        s0 = sims[r, first]
        col_best = np.argmax(sims, axis=0)
        col_sim = sims[col_best, cols]
        sims[r, first] = -np.inf  # (argmax and max: ~3× quicker than argpartition for the top two)
        s1 = np.max(sims, axis=1)
        best_b[s : s + len(sims)] = first
        d1[s : s + len(sims)] = np.sqrt(np.maximum(2 - 2 * s0, 0))
        d2[s : s + len(sims)] = np.sqrt(np.maximum(2 - 2 * s1, 0))
        upd = col_sim > best_a_sim
        best_a_sim[upd] = col_sim[upd]
        best_a[upd] = col_best[upd] + s
