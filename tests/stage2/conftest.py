from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from skimage import data

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def photo() -> np.ndarray:
    """A textured uint8 RGB photo, 256×256 (skimage's astronaut, downscaled)."""
    return cv2.resize(data.astronaut(), (256, 256), interpolation=cv2.INTER_AREA)


@pytest.fixture
def photo_dir(tmp_path: Path) -> Path:
    d = tmp_path / "photos"
    d.mkdir()
    for name in ("astronaut", "coffee", "chelsea"):
        img = getattr(data, name)()
        cv2.imwrite(str(d / f"{name}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return d


@pytest.fixture(scope="session")
def real_dir() -> Path:
    if not REAL.is_dir():
        pytest.skip(f"real photos not present at {REAL}")
    return REAL


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Pin torch to one thread: the shared CPU is oversubscribed, and spinning threads crawl."""
    import torch

    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)
