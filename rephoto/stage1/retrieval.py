"""Global image descriptor learnt from the map's own images: VLAD over root-SIFT, no download.

The vocabulary is k-means on a sample of the map's descriptors (fixed seed). A VLAD vector sums the
residuals to each visual word, intra-normalizes per word, applies signed square-root (power) norm and
a final L2 norm, so image similarity is a dot product.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rephoto.errors import InputFileError, check_fields
from rephoto.stage1.features import unit_descriptors

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class RetrievalConfig:
    num_words: int = 64
    sample_per_image: int = 1000
    max_samples: int = 100_000
    kmeans_iters: int = 20
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, {name: getattr(self, name) >= 1 for name in (
            "num_words", "sample_per_image", "max_samples", "kmeans_iters")})


def _onehot(a: np.ndarray, k: int) -> np.ndarray:
    """k×N float32 assignment matrix."""
    m = np.zeros((k, len(a)), dtype=np.float32)
    m[a, np.arange(len(a))] = 1.0
    return m


def kmeans(X: np.ndarray, k: int, iters: int, seed: int) -> np.ndarray:
    """Spherical-ish k-means on N×D float32 rows (k-means++ init, fixed seed) -> k×D centres."""
    rng = np.random.default_rng(seed)
    X = X.astype(np.float32)
    sq = (X**2).sum(1)
    C = [X[rng.integers(len(X))]]
    d2 = sq - 2 * X @ C[0] + (C[0] ** 2).sum()
    for _ in range(1, k):
        p = np.maximum(d2, 0)
        c = X[rng.choice(len(X), p=p / p.sum())] if p.sum() > 0 else X[rng.integers(len(X))]
        C.append(c)
        d2 = np.minimum(d2, sq - 2 * X @ c + (c**2).sum())
    C = np.stack(C)
    for _ in range(iters):
        a = np.argmax(X @ C.T - 0.5 * (C**2).sum(1)[None], axis=1)
        counts = np.bincount(a, minlength=k).astype(np.float32)
        sums = _onehot(a, k) @ X
        empty = counts == 0
        C = np.where(empty[:, None], C, sums / np.maximum(counts, 1)[:, None])
    return C


def _vlad(desc: np.ndarray, words: np.ndarray) -> np.ndarray:
    """N×128 float32 unit descriptors, W×128 words -> (W·128,) float32 VLAD vector."""
    W = len(words)
    v = np.zeros((W, desc.shape[1]), dtype=np.float32)
    if len(desc):
        # nearest word: maximize d·w − |w|²/2
        sims = desc @ words.T - 0.5 * (words**2).sum(1)[None]
        a = np.argmax(sims, axis=1)
        v = _onehot(a, W) @ (desc - words[a])
    n = np.linalg.norm(v, axis=1, keepdims=True)
    v = v / np.maximum(n, 1e-12)
    v = np.sign(v) * np.sqrt(np.abs(v))
    v = v.ravel()
    return (v / max(float(np.linalg.norm(v)), 1e-12)).astype(np.float32)


class RetrievalIndex:
    """VLAD vocabulary and the global descriptors of the map images (names in map order)."""

    def __init__(self, words: np.ndarray, vectors: np.ndarray, names: list[str]) -> None:
        self.words = np.asarray(words, dtype=np.float32)  # W×128
        self.vectors = np.asarray(vectors, dtype=np.float32)  # M×(W·128)
        self.names = list(names)

    @classmethod
    def build(
        cls, descriptors: dict[str, np.ndarray], config: RetrievalConfig | None = None
    ) -> RetrievalIndex:
        """``descriptors``: image name -> N×128 uint8 SIFT descriptors."""
        config = config or RetrievalConfig()
        rng = np.random.default_rng(config.seed)
        names = sorted(descriptors)
        samples = []
        for n in names:
            d = descriptors[n]
            if len(d) > config.sample_per_image:
                d = d[rng.choice(len(d), config.sample_per_image, replace=False)]
            samples.append(unit_descriptors(d))
        X = np.concatenate(samples) if samples else np.zeros((0, 128), np.float32)
        if len(X) > config.max_samples:
            X = X[rng.choice(len(X), config.max_samples, replace=False)]
        k = max(1, min(config.num_words, len(X) // 20))
        if len(X) < k:
            raise InputFileError("retrieval index: the map images have too few features to learn a vocabulary")
        words = kmeans(X, k, config.kmeans_iters, config.seed)
        vectors = np.stack([_vlad(unit_descriptors(descriptors[n]), words) for n in names]) if names else \
            np.zeros((0, words.size), np.float32)
        logger.info("retrieval index: %d images, %d visual words", len(names), k)
        return cls(words, vectors, names)

    def describe(self, descriptors: np.ndarray) -> np.ndarray:
        """N×128 uint8 descriptors of one image -> its global VLAD vector."""
        return _vlad(unit_descriptors(descriptors), self.words)

    def query(self, descriptors: np.ndarray, k: int) -> list[tuple[str, float]]:
        """Top-k map images (name, cosine similarity), best first."""
        sims = self.vectors @ self.describe(descriptors)
        order = np.argsort(-sims)[:k]
        return [(self.names[i], float(sims[i])) for i in order]

    def save(self, path: Path) -> None:
        np.savez(path, words=self.words, vectors=self.vectors, names=np.array(self.names))

    @classmethod
    def load(cls, path: Path) -> RetrievalIndex:
        try:
            with np.load(path) as z:
                return cls(z["words"], z["vectors"], [str(n) for n in z["names"]])
        except (OSError, KeyError, ValueError) as e:
            raise InputFileError(f"{path}: unreadable retrieval index ({e})") from e
