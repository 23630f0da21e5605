"""Reading simulator training pairs back: the folders ``rephoto sim pairs`` writes (``rephoto.sim.pairs``).

Layout (``rephoto.pairformat``)::

  simpairs.json            manifest: format, config, one record per pair (site, viewpoint, lightings,
                           change specs, image paths, K and world-to-camera poses of both views)
  images/NNNNNN_target.png, images/NNNNNN_current.png   uint8 RGB
  eval_only/NNNNNN.npz     ground-truth flow target->current (``flow`` H×W×2 float32, ``valid`` H×W
                           bool: occlusions and changed regions invalid). EVALUATION ONLY: training
                           stays weakly supervised (SED from the poses, as in the paper); only the
                           benchmark reads these files.

``SimPairDataset(folder)`` (a ``PosedPairDataset``) and ``sim_posed_pairs(folder)`` read it back;
``train(..., data_dirs=[folder])`` finds any folder holding a ``simpairs.json``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rephoto.errors import InputFileError
from rephoto.geometry import Intrinsics, Pose
from rephoto.pairformat import FORMAT, MANIFEST_NAME
from rephoto.stage2.kadfp.data import DataConfig, PosedPair, PosedPairDataset


@dataclass(frozen=True)
class SimPairRecord:
    """One stored pair, paths absolute. ``gt_flow`` is the evaluation-only file (or None)."""

    id: int
    site: str
    viewpoint: str
    lighting_target: str
    lighting_current: str
    changes: tuple[str, ...]
    target: Path
    current: Path
    K_target: Intrinsics
    K_current: Intrinsics
    pose_target: Pose
    pose_current: Pose
    gt_flow: Path | None
    valid_fraction: float

    def posed_pair(self) -> PosedPair:
        return PosedPair(self.target, self.current, self.K_target, self.K_current, self.pose_target, self.pose_current)


# ---- reading back -----------------------------------------------------------------------------


def _K_from_json(v: list[float], where: str) -> Intrinsics:
    if len(v) != 6:
        raise InputFileError(f"{where}: intrinsics must be [fx, fy, cx, cy, width, height], got {v}")
    return Intrinsics(float(v[0]), float(v[1]), float(v[2]), float(v[3]), int(v[4]), int(v[5]))


def _pose_from_json(v: list[list[float]], where: str) -> Pose:
    T = np.asarray(v, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputFileError(f"{where}: pose must be a finite 4×4 world-to-camera matrix")
    return Pose.from_matrix(T)


def load_sim_pairs(folder: str | Path) -> list[SimPairRecord]:
    """The records of a folder written by ``generate_sim_pairs`` (InputFileError if malformed)."""
    d = Path(folder)
    path = d / MANIFEST_NAME
    if not path.is_file():
        raise InputFileError(f"{path} does not exist: generate the pairs with generate_sim_pairs first")
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputFileError(f"{path} is not valid JSON: {e}") from e
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        got = m.get("format") if isinstance(m, dict) else type(m).__name__
        raise InputFileError(f"{path}: format must be {FORMAT!r}, got {got!r}")
    out = []
    for k, r in enumerate(m.get("pairs", [])):
        where = f"{path} pair {k}"
        try:
            gt = r.get("gt_flow_eval_only")
            out.append(
                SimPairRecord(
                    id=int(r["id"]),
                    site=str(r["site"]),
                    viewpoint=str(r["viewpoint"]),
                    lighting_target=str(r["lighting_target"]),
                    lighting_current=str(r["lighting_current"]),
                    changes=tuple(r.get("changes", ())),
                    target=d / r["target"],
                    current=d / r["current"],
                    K_target=_K_from_json(r["K_target"], where),
                    K_current=_K_from_json(r["K_current"], where),
                    pose_target=_pose_from_json(r["pose_target"], where),
                    pose_current=_pose_from_json(r["pose_current"], where),
                    gt_flow=None if gt is None else d / gt,
                    valid_fraction=float(r.get("valid_fraction", math.nan)),
                )
            )
        except (KeyError, TypeError, ValueError) as e:
            raise InputFileError(f"{where}: malformed record ({e})") from e
    return out


def sim_posed_pairs(folder: str | Path) -> list[PosedPair]:
    """The folder's pairs as ``PosedPair`` (images, K, poses): the weakly supervised training view."""
    return [r.posed_pair() for r in load_sim_pairs(folder)]


def find_sim_pair_dirs(root: str | Path) -> list[Path]:
    """Folders under ``root`` (itself included) holding a ``simpairs.json``, sorted."""
    return sorted(p.parent for p in Path(root).rglob(MANIFEST_NAME))


def load_gt_flow(record: SimPairRecord) -> tuple[np.ndarray, np.ndarray]:
    """EVALUATION ONLY: (flow H×W×2 float32 target->current, valid H×W bool) of a stored pair."""
    if record.gt_flow is None:
        raise InputFileError(f"sim pair {record.id} has no ground-truth flow (generated with gt_flow=False)")
    try:
        with np.load(record.gt_flow) as z:
            return z["flow"].astype(np.float32), z["valid"].astype(bool)
    except (OSError, KeyError, ValueError) as e:
        raise InputFileError(f"ground-truth flow {record.gt_flow} is unreadable: {e}") from e


class SimPairDataset(PosedPairDataset):
    """A ``generate_sim_pairs`` folder as a weakly supervised ``PosedPairDataset`` (SED + BiT/KP).

    Never reads the evaluation-only ground-truth flow.
    """

    def __init__(self, folder: str | Path, cfg: DataConfig | None = None, seed: int = 0) -> None:
        self.records = load_sim_pairs(folder)
        super().__init__([r.posed_pair() for r in self.records], cfg or DataConfig(), seed)
