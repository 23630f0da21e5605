"""The one image reader: EXIF orientation, and one clear InputFileError per kind of bad file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from rephoto.errors import InputFileError
from rephoto.imageio import DARK_LEVEL, luminance_level, read_image_rgb


def _gradient(h: int = 40, w: int = 60) -> np.ndarray:
    """An asymmetric test picture: red ramp left to right, green ramp top to bottom, a blue corner."""
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
    img[..., 1] = np.linspace(0, 255, h, dtype=np.uint8)[:, None]
    img[:8, :8, 2] = 255
    return img


def _save(path: Path, img: np.ndarray, orientation: int | None = None) -> Path:
    exif = Image.Exif()
    if orientation is not None:
        exif[0x0112] = orientation
    Image.fromarray(img).save(path, quality=98, exif=exif.tobytes())
    return path


@pytest.mark.parametrize(("orientation", "k"), [(6, 1), (8, -1), (3, 2)])
def test_exif_rotated_jpeg_reads_upright(tmp_path: Path, orientation: int, k: int) -> None:
    upright = _gradient()
    stored = np.ascontiguousarray(np.rot90(upright, k=k))  # what a camera held sideways stores
    img = read_image_rgb(_save(tmp_path / "rot.jpg", stored, orientation))
    assert img.shape == upright.shape and img.dtype == np.uint8 and img.flags.c_contiguous
    assert np.abs(img.astype(int) - upright).mean() < 3  # JPEG noise only
    assert img[:8, :8, 2].mean() > 200  # the blue corner is back at the top left


def test_untagged_image_is_unchanged(tmp_path: Path) -> None:
    img = _gradient()
    Image.fromarray(img).save(tmp_path / "a.png")
    np.testing.assert_array_equal(read_image_rgb(tmp_path / "a.png"), img)


def test_stage1_and_stage2_readers_are_the_one_reader(tmp_path: Path) -> None:
    from rephoto.stage1.features import read_image_rgb as stage1_reader
    from rephoto.stage2.imageio import read_rgb

    stored = np.ascontiguousarray(np.rot90(_gradient(), k=1))
    p = _save(tmp_path / "rot.jpg", stored, 6)
    assert stage1_reader is read_image_rgb
    np.testing.assert_array_equal(read_rgb(p), read_image_rgb(p))
    assert read_rgb(p).shape == (40, 60, 3)


def test_bad_files_name_the_file(tmp_path: Path) -> None:
    (tmp_path / "junk.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    (tmp_path / "empty.png").write_bytes(b"")
    Image.fromarray(_gradient(10, 60)).save(tmp_path / "tiny.png")
    Image.fromarray(np.full((64, 64, 3), 3, np.uint8)).save(tmp_path / "black.png")
    full = _save(tmp_path / "full.jpg", _gradient(200, 300))
    (tmp_path / "cut.jpg").write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    cases = {"nope.png": "does not exist", "empty.png": "is empty", "junk.jpg": "could not be decoded",
             "tiny.png": "too small", "black.png": "too dark", "cut.jpg": "could not be decoded"}
    for name, what in cases.items():
        with pytest.raises(InputFileError, match=what) as e:
            read_image_rgb(tmp_path / name)
        assert str(tmp_path / name) in str(e.value) and "\n" not in str(e.value)


def test_dark_but_real_night_frames_pass(tmp_path: Path) -> None:
    """A night frame (dim, a lamp, noise) reads; only a near-black one fails."""
    rng = np.random.default_rng(0)
    ys, xs = np.mgrid[0:120, 0:160]
    lamp = 1.0 / (1.0 + ((xs - 100) ** 2 + (ys - 40) ** 2) / 40.0**2)
    night = np.clip(6 + 40 * lamp[..., None] + rng.normal(0, 2, (120, 160, 3)), 0, 255).astype(np.uint8)
    Image.fromarray(night).save(tmp_path / "night.png")
    assert luminance_level(night) > 2 * DARK_LEVEL
    assert read_image_rgb(tmp_path / "night.png").shape == (120, 160, 3)
    capped = np.clip(rng.normal(2, 1, (120, 160, 3)), 0, 255).astype(np.uint8)  # lens cap on
    Image.fromarray(capped).save(tmp_path / "capped.png")
    with pytest.raises(InputFileError, match="too dark"):
        read_image_rgb(tmp_path / "capped.png")


def test_simulator_night_render_is_not_too_dark(tmp_path: Path) -> None:
    """The simulator's night preset, through the reader, stays well above the too-dark level."""
    from rephoto.cli import main

    out = tmp_path / "night.png"
    argv = ["sim", "snapshot", "--site", "yard", "--lighting", "night", "--pose", "0,0,-3,0,0", "--out", str(out),
            "--width", "160", "--height", "120", "--seed", "1"]
    if main(argv) != 0:
        pytest.skip("the headless renderer is not available here")
    assert luminance_level(read_image_rgb(out)) > 3 * DARK_LEVEL


def test_map_photos_reach_colmap_upright_when_they_carry_an_exif_orientation(tmp_path):
    from rephoto.imageio import exif_orientation
    from rephoto.stage1.mapping import _stage_image

    rng = np.random.default_rng(3)
    src = tmp_path / "rot.jpg"
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90° clockwise to display
    Image.fromarray(rng.integers(40, 220, (32, 64, 3), dtype=np.uint8)).save(src, exif=exif, quality=95)
    assert exif_orientation(src) == 6 and read_image_rgb(src).shape == (64, 32, 3)
    _stage_image(src, tmp_path / "staged" / "rot.jpg")
    with Image.open(tmp_path / "staged" / "rot.jpg") as im:  # what COLMAP reads: the raw pixels
        assert im.size == (32, 64) and exif_orientation(tmp_path / "staged" / "rot.jpg") == 1
    plain = tmp_path / "plain.png"
    Image.fromarray(rng.integers(40, 220, (32, 64, 3), dtype=np.uint8)).save(plain)
    _stage_image(plain, tmp_path / "staged" / "plain.png")
    assert (tmp_path / "staged" / "plain.png").stat().st_ino == plain.stat().st_ino  # linked, not rewritten
