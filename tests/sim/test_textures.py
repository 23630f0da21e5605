"""Textures: fixed and procedural keys, determinism, variety between seeds, no self-repetition."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rephoto.errors import ConfigError
from rephoto.sim import textures


def test_fixed_keys_are_photographic_rgb():
    for k in ("brick", "grass", "gravel"):
        img = textures.get_texture(k)
        assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
        assert img.std() > 10
    assert set(textures.texture_keys()) >= {"brick", "grass", "gravel"}


@pytest.mark.parametrize("family", textures.texture_families())
def test_every_family_small_and_deterministic(family):
    a = textures.get_texture(f"{family}:3@96")
    assert a.shape == (96, 96, 3) and a.dtype == np.uint8
    b = textures._procedural(f"{family}:3@96")  # drawn again, bypassing the cache
    assert np.array_equal(a, b)
    c = textures.get_texture(f"{family}:4@96")
    assert np.abs(a.astype(int) - c.astype(int)).mean() > 2.0, "different seeds must give different images"
    assert a.std() > 5, "a texture needs detail"


def test_default_sizes_are_modest():
    for family in ("concrete", "bricks", "asphalt", "poster", "gauge", "window"):
        img = textures.get_texture(f"{family}:1")
        assert max(img.shape[:2]) <= 1024


def test_cached_and_read_only():
    a = textures.get_texture("gauge:11@128")
    assert textures.get_texture("gauge:11@128") is a
    with pytest.raises(ValueError):
        a[0, 0, 0] = 1


def test_bad_keys_raise_config_error():
    with pytest.raises(ConfigError, match="nope"):
        textures.get_texture("nope")
    with pytest.raises(ConfigError, match="concrete:x"):
        textures.get_texture("concrete:x")
    with pytest.raises(ConfigError, match="size 9999"):
        textures.get_texture("concrete:1@9999")
    with pytest.raises(ConfigError, match="family 'marble'"):
        textures.key("marble", 1)
    assert textures.key("concrete", 5, 256) == "concrete:5@256"


def test_register_adds_a_fixed_key():
    textures.register("test_checker_key", lambda: np.full((8, 8, 3), 7, np.uint8))
    assert "test_checker_key" in textures.texture_keys()
    assert textures.get_texture("test_checker_key")[0, 0, 0] == 7


def _sift_matches(a: np.ndarray, b: np.ndarray) -> tuple[int, int]:
    sift = cv2.SIFT_create()
    ga, gb = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (a, b))
    ka, da = sift.detectAndCompute(ga, None)
    kb, db = sift.detectAndCompute(gb, None)
    if da is None or db is None or len(kb) < 2:
        return len(ka), 0
    good = [m for m, n in cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2) if m.distance < 0.75 * n.distance]
    return len(ka), len(good)


@pytest.mark.parametrize("family", ["concrete", "bricks", "plaster", "asphalt", "paving", "grass"])
def test_surfaces_do_not_repeat(family):
    """Two panels (seeds) of one family, or two halves of one panel, share few SIFT matches (a tiled
    texture would match most of its keypoints)."""
    a = textures.get_texture(f"{family}:21@512")
    b = textures.get_texture(f"{family}:22@512")
    n, m = _sift_matches(a, b)
    assert n > 100, f"{family}: too few keypoints ({n})"
    assert m < 0.08 * n, f"{family}: {m} of {n} keypoints match another seed"
    left, right = a[:, :256], a[:, 256:]
    n, m = _sift_matches(left, right)
    assert m < 0.08 * max(n, 1), f"{family}: {m} of {n} keypoints match the other half"


def test_gauge_reading_varies_with_seed():
    faces = [textures.get_texture(f"gauge:{s}@256") for s in range(4)]
    centre = [f[96:160, 96:160].astype(int) for f in faces]
    assert min(np.abs(centre[i] - centre[j]).mean() for i in range(4) for j in range(i + 1, 4)) > 1.0


def test_disk_cache_round_trips_bit_identical(tmp_path, monkeypatch):
    from rephoto.sim import textures

    monkeypatch.setenv("REPHOTO_CACHE_DIR", str(tmp_path))
    textures.get_texture.cache_clear()
    first = textures.get_texture("concrete:4242@64").copy()
    files = list(tmp_path.rglob("concrete_4242_64.png"))
    assert len(files) == 1
    textures.get_texture.cache_clear()
    again = textures.get_texture("concrete:4242@64")
    assert np.array_equal(first, again)
    monkeypatch.setenv("REPHOTO_CACHE_DIR", "off")
    assert textures.cache_dir() is None
    textures.get_texture.cache_clear()
