"""Descriptor matching for localization: mutual nearest neighbours with Lowe's ratio test."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MatchConfig:
    max_ratio: float = 0.8
    max_distance: float = 0.7  # on unit descriptors (COLMAP's default)
    mutual: bool = True
    chunk: int = 4096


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
    for s in range(0, len(a), config.chunk):
        sims = a[s : s + config.chunk] @ b.T  # chunk×M
        top2 = np.argpartition(-sims, 1, axis=1)[:, :2]
        r = np.arange(len(sims))
        s0, s1 = sims[r, top2[:, 0]], sims[r, top2[:, 1]]
        swap = s1 > s0
        first = np.where(swap, top2[:, 1], top2[:, 0])
        best_b[s : s + len(sims)] = first
        d1[s : s + len(sims)] = np.sqrt(np.maximum(2 - 2 * np.maximum(s0, s1), 0))
        d2[s : s + len(sims)] = np.sqrt(np.maximum(2 - 2 * np.minimum(s0, s1), 0))
        col_best = np.argmax(sims, axis=0)
        col_sim = sims[col_best, np.arange(sims.shape[1])]
        upd = col_sim > best_a_sim
        best_a_sim[upd] = col_sim[upd]
        best_a[upd] = col_best[upd] + s
    ok = (d1 <= config.max_ratio * d2) & (d1 <= config.max_distance)
    if config.mutual:
        ok &= best_a[best_b] == np.arange(len(a))
    ia = np.nonzero(ok)[0]
    return np.stack([ia, best_b[ia]], axis=1)
