"""Scenes by name: which Strecha-style scenes a run trains on or holds out, and their sites.

A Strecha-style scene is a folder with ``images/`` and ``gt_cameras/``, named by the folder
(``Herz-Jesus-P25``). Scenes of one site share its name less the ``-P<n>`` suffix: Herz-Jesus-P8
and Herz-Jesus-P25 are the same church, so a benchmark skips every scene of a site a checkpoint
trained on (``trained_sites``), not only the scenes themselves.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

_VIEWS = re.compile(r"-P\d+$")


def site_of(scene: str) -> str:
    """``Herz-Jesus-P25`` -> ``Herz-Jesus``; a name without the suffix is its own site."""
    return _VIEWS.sub("", scene)


def trained_sites(blob: dict[str, Any]) -> set[str]:
    """Sites of the scenes a checkpoint (``read_checkpoint``'s dict) trained on (``extra["train_scenes"]``)."""
    return {site_of(s) for s in (blob.get("extra") or {}).get("train_scenes", [])}


def is_scene(folder: Path) -> bool:
    return (folder / "images").is_dir() and (folder / "gt_cameras").is_dir()


def scenes_under(root: str | Path) -> list[Path]:
    """Strecha-style scene folders at or under ``root``, sorted."""
    return sorted(c.parent for c in Path(root).rglob("gt_cameras") if is_scene(c.parent))


def enclosing_scenes(paths: Sequence[Path]) -> list[str | None]:
    """The name of the Strecha-style scene holding each path (at any depth above it), or None."""
    memo: dict[Path, str | None] = {}

    def owner(folder: Path) -> str | None:
        if folder not in memo:
            memo[folder] = next((a.name for a in (folder, *folder.parents) if is_scene(a)), None)
        return memo[folder]

    return [owner(Path(p).absolute().parent) for p in paths]


def log_hold_out(hold_out: Iterable[str], held: set[str], photos: int) -> None:
    """Log what was held out; warn of names that match no scene in the data."""
    for name in sorted(set(hold_out) - held):
        log.warning("hold-out %r matches no scene in the training data", name)
    if held:
        log.info("held out %s (their posed pairs and %d photos)", ", ".join(sorted(held)), photos)
