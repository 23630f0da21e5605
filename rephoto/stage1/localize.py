"""Localization of a photo in a map: retrieval -> local matching -> 2D–3D -> RANSAC PnP + refinement.

``Localizer(map_dir)`` loads the map once. ``localize(image_rgb, K)`` returns a ``LocalizationResult``
or raises ``LocalizationFailed`` (too few inliers, low inlier ratio, implausible pose) rather than
returning a wrong pose. ``localize_files`` is what ``rephoto localize`` calls.

The camera: ``K`` when given (a fixed pinhole); else, for a photo of a map camera's size, that camera as
the map has it (``mapping.map_camera``: known, or self-calibrated with its distortion); else (another
camera) InputFileError, or with ``LocalizeConfig.other_camera = "estimate"`` a focal length estimated
from the photo itself (P4Pf RANSAC, then refined).

Speed: SIFT extraction is most of a query's time, and 2× upsampling (``first_octave=-1``) makes it
~3.5× slower. The default extracts the query from octave 0 and falls back to the upsampled settings
only when that fails. ``localize_worker.LocalizerProcess`` runs a Localizer in its own process, for
callers with threads that must keep running (pycolmap holds the GIL while it extracts).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from rephoto.errors import InputFileError, LocalizationFailed, check_fields
from rephoto.geometry import Intrinsics, Pose
from rephoto.stage1 import mapstore
from rephoto.stage1.colmap import pycolmap
from rephoto.stage1.features import (
    FeatureConfig,
    colmap_camera,
    extract,
    read_image_rgb,
    unit_descriptors,
)
from rephoto.stage1.mapping import INDEX_FILE, RETRIEVAL_FILE, map_camera, map_cameras
from rephoto.stage1.matching import MatchConfig, match_descriptors
from rephoto.stage1.retrieval import RetrievalIndex

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class LocalizeConfig:
    top_k: int = 8
    match: MatchConfig = field(default_factory=MatchConfig)
    ransac_max_error_px: float = 3.0
    ransac_confidence: float = 0.99999
    min_inliers: int = 30
    min_inlier_ratio: float = 0.12
    max_centre_extent: float = 3.0  # centre within this many map radii of the map's centre
    features: FeatureConfig | None = None  # None: the map's own feature settings, with the query overrides below
    # Query SIFT from the first octave up (no 2× upsampling): ~3.5× quicker extraction and a quarter of
    # the features, still matching the map's descriptors (same SIFT and CLAHE); None keeps the map's value.
    query_first_octave: int | None = 0
    query_peak_threshold: float | None = 0.004
    # images with a shorter side below this keep the map's settings (too few features otherwise; cheap anyway)
    quick_min_side_px: int = 400
    # a query that fails with the quick features is tried once more with the map's own settings, 2× upsampled
    fallback: bool = True
    # a photo of another size than the map's cameras, no K given: "refuse" (InputFileError) or "estimate"
    # its focal length from the photo (a target photo from another camera), starting at 1.2 × the longer side
    other_camera: str = "refuse"
    num_threads: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, {"other_camera": self.other_camera in ("refuse", "estimate")},
                     how="must be 'refuse' or 'estimate'")
        check_fields(self, {"top_k": self.top_k >= 1, "min_inliers": self.min_inliers >= 4,
                            "min_inlier_ratio": 0.0 <= self.min_inlier_ratio < 1.0,
                            "ransac_max_error_px": self.ransac_max_error_px > 0,
                            "ransac_confidence": 0.0 < self.ransac_confidence < 1.0})


# "default": quick query features, the map's own as a fallback (≈0.3–0.5 s per 640×480 query);
# "fast": the quick features only; "accurate": always the map's own settings (2× upsampled SIFT, 2–4 s).
LOCALIZE_PRESETS: dict[str, LocalizeConfig] = {
    "default": LocalizeConfig(),
    "fast": LocalizeConfig(fallback=False),
    "accurate": LocalizeConfig(query_first_octave=None, query_peak_threshold=None, fallback=False),
}


@dataclass(frozen=True)
class LocalizationResult:
    """pose: world→camera in the map frame; confidence in [0, 1]."""

    pose: Pose
    num_inliers: int
    num_matches: int
    inlier_ratio: float
    confidence: float
    retrieved: list[str]
    time_s: float
    map_version: str
    stage_s: dict[str, float] = field(default_factory=dict)  # seconds per stage of the last attempt
    passes: int = 1  # 2 when the fallback features were needed
    camera_source: str = "map"  # "map" (the map's camera), "given" (K) or "estimated" (another camera)
    focal_px: float = float("nan")  # the (mean) focal length the pose was computed with

    def to_json(self) -> dict:
        return {
            "success": True,
            "R": self.pose.R.tolist(),
            "t": self.pose.t.tolist(),
            "center": self.pose.center.tolist(),
            "num_inliers": self.num_inliers,
            "num_matches": self.num_matches,
            "inlier_ratio": self.inlier_ratio,
            "confidence": self.confidence,
            "retrieved": self.retrieved,
            "map_version": self.map_version,
            "camera_source": self.camera_source,
            "focal_px": self.focal_px,
        }


def confidence_from(num_inliers: int, inlier_ratio: float) -> float:
    """Heuristic in [0, 1]: saturates with the inlier count (≈0.86 at 100) and scales with the ratio."""
    return float((1.0 - np.exp(-num_inliers / 50.0)) * min(1.0, inlier_ratio / 0.5))


class Localizer:
    """A map version loaded for repeated localization."""

    def __init__(self, map_dir: Path, config: LocalizeConfig | None = None) -> None:
        self.config = config or LocalizeConfig()
        self.version_dir = mapstore.resolve(Path(map_dir))
        self.version = mapstore.version_name(self.version_dir)
        manifest = mapstore.read_manifest(self.version_dir)
        fc = manifest.get("config", {}).get("features")
        self.map_features = FeatureConfig(**fc) if fc else FeatureConfig()
        self.features_config, self.fallback_features = self._query_features()
        self.camera = map_camera(self.version_dir)  # known or self-calibrated (mapping.MapCamera)
        self.map_camera = self.camera.colmap()
        self.map_intrinsics = self.camera.intrinsics
        # every camera of the map by image size, the map's own camera winning for its size
        self._cameras = {**{size: c.colmap() for size, c in map_cameras(self.version_dir).items()},
                         self.camera.size: self.map_camera}
        path = self.version_dir / INDEX_FILE
        try:
            with np.load(path) as z:
                self.names = [str(n) for n in z["names"]]
                obs_image = z["obs_image"]
                self.obs_xy = z["obs_xy"]
                self.obs_point = z["obs_point"]
                self.obs_desc = z["obs_desc"]
                self.points = z["points"]
                self.poses = z["poses"]
        except (OSError, KeyError, ValueError) as e:
            raise InputFileError(f"{path}: unreadable localization index ({e})") from e
        order = np.argsort(obs_image, kind="stable")
        self.obs_xy, self.obs_point, self.obs_desc = self.obs_xy[order], self.obs_point[order], self.obs_desc[order]
        bounds = np.searchsorted(obs_image[order], np.arange(len(self.names) + 1))
        self._slices = {n: slice(int(bounds[i]), int(bounds[i + 1])) for i, n in enumerate(self.names)}
        self.retrieval = RetrievalIndex.load(self.version_dir / RETRIEVAL_FILE)
        centres = np.array([-P[:3, :3].T @ P[:3, 3] for P in self.poses])
        allp = np.concatenate([centres, self.points])
        self._centre = np.median(allp, axis=0)
        self._radius = float(np.percentile(np.linalg.norm(allp - self._centre, axis=1), 95))
        logger.info("localizer: map %s, %d images, %d points", self.version_dir, len(self.names), len(self.points))

    def _camera_for(self, image_rgb: np.ndarray, K: Intrinsics | None) -> tuple[pycolmap.Camera, str]:
        """(camera, "given" | "map" | "estimated"); an "estimated" camera is only the starting guess."""
        h, w = image_rgb.shape[:2]
        if K is not None:
            if (K.width, K.height) != (w, h):
                raise InputFileError(f"query intrinsics are {K.width}×{K.height} but the image is {w}×{h}")
            return colmap_camera(K), "given"
        cam = self._cameras.get((w, h))
        if cam is not None:
            return cam, "map"
        if self.config.other_camera == "estimate":
            return pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 1.2 * max(w, h), w, h), "estimated"
        raise InputFileError(
            f"query image is {w}×{h} but the map camera is {self.map_camera.width}×{self.map_camera.height}: "
            "a different camera; pass its intrinsics"
        )

    def _query_features(self) -> tuple[FeatureConfig, FeatureConfig | None]:
        """(first-pass query features, fallback features or None)."""
        c = self.config
        if c.features is not None:
            self._own_features = c.features
            return c.features, None
        own = self._own_features = replace(self.map_features, num_threads=c.num_threads)
        quick = own
        if c.query_first_octave is not None:
            quick = replace(quick, first_octave=c.query_first_octave)
        if c.query_peak_threshold is not None:
            quick = replace(quick, peak_threshold=c.query_peak_threshold)
        # the fallback: the map's settings with the 2× upsampling (more, finer features for a hard query)
        full = replace(own, first_octave=min(own.first_octave, -1))
        return quick, (full if c.fallback and quick != full else None)

    def localize(self, image_rgb: np.ndarray, K: Intrinsics | None = None) -> LocalizationResult:
        """Pose of an H×W×3 uint8 RGB photo in the map. ``K`` None: the map's own camera."""
        t0 = time.monotonic()
        camera = self._camera_for(image_rgb, K)
        if min(image_rgb.shape[:2]) < self.config.quick_min_side_px:
            return self._attempt(image_rgb, camera, self._own_features, t0, 1)
        try:
            return self._attempt(image_rgb, camera, self.features_config, t0, 1)
        except LocalizationFailed as first:
            if self.fallback_features is None:
                raise
            logger.debug("quick features failed (%s); trying the map's own", first)
            try:
                return self._attempt(image_rgb, camera, self.fallback_features, t0, 2)
            except LocalizationFailed as e:
                raise LocalizationFailed(f"{e} (first pass with quicker features: {first})") from e

    def _attempt(self, image_rgb: np.ndarray, camera: tuple[pycolmap.Camera, str], features: FeatureConfig,
                 t0: float, passes: int) -> LocalizationResult:
        c = self.config
        stage: dict[str, float] = {}
        t = time.monotonic()
        f = extract(image_rgb, features)
        stage["extract"] = time.monotonic() - t
        if len(f) < c.min_inliers:
            raise LocalizationFailed(f"only {len(f)} features in the query image")
        t = time.monotonic()
        retrieved = [n for n, _ in self.retrieval.query(f.descriptors, c.top_k)]
        stage["retrieve"] = time.monotonic() - t
        t = time.monotonic()
        qd = unit_descriptors(f.descriptors)
        pairs = []
        for n in retrieved:
            sl = self._slices.get(n)
            if sl is None or sl.stop - sl.start < 2:
                continue
            m = match_descriptors(qd, unit_descriptors(self.obs_desc[sl]), c.match)
            if len(m):
                pairs.append(np.stack([m[:, 0], self.obs_point[sl][m[:, 1]]], axis=1))
        stage["match"] = time.monotonic() - t
        if not pairs:
            raise LocalizationFailed(f"no matches to the retrieved map images {retrieved}")
        pm = np.unique(np.concatenate(pairs), axis=0)
        if len(pm) < c.min_inliers:
            raise LocalizationFailed(f"only {len(pm)} 2D–3D matches (< {c.min_inliers})")
        t = time.monotonic()
        p2d = f.keypoints[pm[:, 0], :2].astype(np.float64)
        p3d = self.points[pm[:, 1]]
        ans, cam, source = self._pose(p2d, p3d, camera)
        stage["pose"] = time.monotonic() - t
        if ans is None:
            raise LocalizationFailed(f"RANSAC found no pose from {len(pm)} 2D–3D matches")
        T = ans["cam_from_world"]
        pose = Pose(np.asarray(T.rotation.matrix()), np.asarray(T.translation))
        mask = np.asarray(ans["inlier_mask"], dtype=bool)
        # one query keypoint may match several 3D points: count distinct keypoints
        n_in = len(np.unique(pm[mask, 0]))
        ratio = n_in / max(len(np.unique(pm[:, 0])), 1)
        if n_in < c.min_inliers:
            raise LocalizationFailed(f"only {n_in} inliers (< {c.min_inliers}) of {len(pm)} matches")
        if ratio < c.min_inlier_ratio:
            raise LocalizationFailed(f"inlier ratio {ratio:.2f} (< {c.min_inlier_ratio}) with {n_in} inliers")
        dist = float(np.linalg.norm(pose.center - self._centre))
        if dist > c.max_centre_extent * self._radius:
            raise LocalizationFailed(
                f"implausible pose: centre {dist:.1f} from the map centre, map radius {self._radius:.1f}"
            )
        return LocalizationResult(pose, n_in, len(pm), ratio, confidence_from(n_in, ratio), retrieved,
                                  time.monotonic() - t0, self.version, stage, passes, source,
                                  float(cam.mean_focal_length()))

    def _pose(self, p2d: np.ndarray, p3d: np.ndarray, camera: tuple[pycolmap.Camera, str]):
        """RANSAC PnP + refinement: (pycolmap's answer or None, the camera used, its source). The map's
        camera and a given K stay fixed; an "estimated" one has its focal length estimated and refined."""
        c = self.config
        cam, source = camera
        estimate = source == "estimated"
        if estimate:
            cam = pycolmap.Camera(model=cam.model_name, width=cam.width, height=cam.height, params=cam.params)
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.estimate_focal_length = estimate
        est.ransac.max_error = c.ransac_max_error_px
        est.ransac.confidence = c.ransac_confidence
        est.ransac.random_seed = c.seed
        ref = pycolmap.AbsolutePoseRefinementOptions()
        ref.refine_focal_length = estimate
        ref.refine_extra_params = False
        return pycolmap.estimate_and_refine_absolute_pose(p2d, p3d, cam, est, ref), cam, source

    def localize_path(self, path: Path, K: Intrinsics | None = None) -> LocalizationResult:
        """``localize`` on an image file; errors name the file."""
        return localize_file(self, path, K)


def localize_file(localizer: Any, path: Path, K: Intrinsics | None = None) -> LocalizationResult:
    """``localizer.localize`` on an image file (any localizer with that method); errors name the file."""
    path = Path(path)
    img = read_image_rgb(path)
    try:
        return localizer.localize(img, K)
    except LocalizationFailed as e:
        raise LocalizationFailed(f"{path}: {e}") from e
    except InputFileError as e:
        raise InputFileError(f"{path}: {e}") from e


def localize_files(map_dir: Path, images: list[Path], json_out: Path | None = None,
                   config: LocalizeConfig | None = None) -> list[dict]:
    """Localize image files; write (if ``json_out``) and return one dict per image:
    {"image", "success", "R" (3×3 world→camera), "t" [3], "num_inliers", ...}.

    Unreadable images or ones from a different camera raise InputFileError naming the file before any
    work; an image that does not localize gets ``success: false`` and an ``error`` message.
    """
    images = [Path(p) for p in images]
    if not images:
        raise InputFileError("no query images given")
    loc = Localizer(map_dir, config)
    cam = loc.map_camera
    for p in images:  # fail fast on bad input
        im = read_image_rgb(p)
        if (im.shape[1], im.shape[0]) not in loc._cameras and loc.config.other_camera == "refuse":
            raise InputFileError(
                f"{p}: image is {im.shape[1]}×{im.shape[0]} but the map camera is {cam.width}×{cam.height} "
                "(a query from a different camera)"
            )
    out = []
    for p in images:
        try:
            r = loc.localize_path(p)
            out.append({"image": str(p), **r.to_json()})
        except LocalizationFailed as e:
            logger.warning("%s", e)
            out.append({"image": str(p), "success": False, "R": None, "t": None, "num_inliers": 0, "error": str(e)})
    if json_out is not None:
        json_out = Path(json_out)
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(out, indent=2))
    return out
