"""The map build's settings and the pycolmap options made from them: ``MapConfig`` (with its quality gate
and presets), the image reader's, the matcher's and the two-view verifier's, the incremental mapper's and
the bundle adjustment's options."""

from __future__ import annotations

from dataclasses import dataclass, field

from rephoto.errors import check_fields
from rephoto.geometry import Intrinsics
from rephoto.stage1.colmap import pycolmap
from rephoto.stage1.features import FeatureConfig
from rephoto.stage1.retrieval import RetrievalConfig


@dataclass(frozen=True, kw_only=True)
class QualityGate:
    """What a map must reach to be published (``mapping.check_quality``)."""

    min_registered_ratio: float = 0.8
    max_mean_reprojection_px: float = 1.5
    min_mean_track_length: float = 2.3
    min_points: int = 300
    min_registered: int = 3

    def __post_init__(self) -> None:
        check_fields(self, {"min_registered_ratio": 0.0 <= self.min_registered_ratio <= 1.0,
                            "max_mean_reprojection_px": self.max_mean_reprojection_px > 0,
                            "min_mean_track_length": self.min_mean_track_length >= 0,
                            "min_points": self.min_points >= 0, "min_registered": self.min_registered >= 0})


@dataclass(frozen=True, kw_only=True)
class MapConfig:
    """How a map is built from photos (``mapping.build_map``) and how new photos are registered into it."""

    features: FeatureConfig = field(default_factory=FeatureConfig)
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)
    gate: QualityGate = field(default_factory=QualityGate)
    intrinsics: Intrinsics | None = None  # known camera: fixed PINHOLE, not refined
    # self-calibration (used only when intrinsics is None): one camera per image size, refined
    camera_model: str = "SIMPLE_RADIAL"
    exif_focal_prior: bool = True  # seed the focal length from the photos' EXIF where present
    refine_principal_point: bool = True  # in the final BA only
    max_principal_offset: float = 0.05  # of the longer side: a refined principal point farther off is undone
    exhaustive_max_images: int = 60  # above this: sequential + retrieval pairs
    sequential_overlap: int = 8
    retrieval_pairs: int = 12
    min_images: int = 3
    two_view_max_error_px: float = 2.0  # verification RANSAC threshold (COLMAP default 4)
    abs_pose_max_error_px: float = 6.0  # mapper registration threshold (COLMAP default 12)
    filter_max_reproj_error_px: float = 2.0  # mapper observation filter (COLMAP default 4)
    final_ba: bool = True
    final_ba_iterations: int = 200
    num_threads: int = 2
    seed: int = 0
    register_min_ratio: float = 0.5  # map updates: below this fraction of new images -> rebuild

    def __post_init__(self) -> None:
        check_fields(self, {
            "max_principal_offset": self.max_principal_offset >= 0,
            **{name: getattr(self, name) >= 0 for name in (
                "exhaustive_max_images", "sequential_overlap", "retrieval_pairs", "seed")},
            "min_images": self.min_images >= 2,
            **{name: getattr(self, name) > 0 for name in (
                "two_view_max_error_px", "abs_pose_max_error_px", "filter_max_reproj_error_px",
                "final_ba_iterations", "num_threads")},
            "register_min_ratio": 0.0 <= self.register_min_ratio <= 1.0,
        })


def colmap_defaults(intrinsics: Intrinsics | None = None) -> MapConfig:
    """Plain COLMAP defaults, for comparison: no contrast normalization, estimated SIMPLE_RADIAL
    intrinsics, COLMAP's thresholds (4 px verification, 12 px registration, 4 px filter), no extra BA.
    ``intrinsics`` only checks image sizes here; they are not used as a camera."""
    return MapConfig(
        features=FeatureConfig(clahe_clip=0.0),
        intrinsics=None,
        camera_model="SIMPLE_RADIAL",
        two_view_max_error_px=4.0,
        abs_pose_max_error_px=12.0,
        filter_max_reproj_error_px=4.0,
        refine_principal_point=False,
        final_ba=False,
        gate=QualityGate(max_mean_reprojection_px=4.0, min_mean_track_length=2.0),
    )


MAP_PRESETS: dict[str, MapConfig] = {"default": MapConfig(), "colmap_defaults": colmap_defaults()}


def reader_options(config: MapConfig, existing_camera_id: int = -1,
                   focal_prior_px: float | None = None, size: tuple[int, int] | None = None
                   ) -> pycolmap.ImageReaderOptions:
    o = pycolmap.ImageReaderOptions()
    K = config.intrinsics
    if existing_camera_id > 0:
        o.existing_camera_id = existing_camera_id
    elif K is not None:
        o.camera_model = "PINHOLE"
        o.camera_params = f"{K.fx},{K.fy},{K.cx + 0.5},{K.cy + 0.5}"
    else:
        o.camera_model = config.camera_model
        if focal_prior_px is not None and size is not None:  # else COLMAP's default, 1.2 × the longer side
            cam = pycolmap.Camera.create_from_model_name(0, config.camera_model, focal_prior_px, *size)
            o.camera_params = ",".join(repr(float(v)) for v in cam.params)
    return o


def matching_options(config: MapConfig) -> tuple[pycolmap.FeatureMatchingOptions, pycolmap.TwoViewGeometryOptions]:
    m = pycolmap.FeatureMatchingOptions()
    m.num_threads = config.num_threads
    m.use_gpu = False
    v = pycolmap.TwoViewGeometryOptions()
    v.ransac.max_error = config.two_view_max_error_px
    v.ransac.random_seed = config.seed
    return m, v


def mapper_options(config: MapConfig, fixed_camera: bool = False) -> pycolmap.IncrementalPipelineOptions:
    """``fixed_camera``: hold a self-calibrated camera as it is (registering into an existing map)."""
    o = pycolmap.IncrementalPipelineOptions()
    o.num_threads = config.num_threads
    o.random_seed = config.seed
    o.multiple_models = False
    o.min_model_size = config.gate.min_registered
    fixed = config.intrinsics is not None or fixed_camera
    o.ba_refine_focal_length = not fixed
    o.ba_refine_extra_params = not fixed
    o.ba_refine_principal_point = False
    o.mapper.abs_pose_refine_focal_length = not fixed
    o.mapper.abs_pose_refine_extra_params = not fixed
    o.mapper.abs_pose_max_error = config.abs_pose_max_error_px
    o.mapper.filter_max_reproj_error = config.filter_max_reproj_error_px
    o.mapper.random_seed = config.seed
    o.mapper.num_threads = config.num_threads
    o.triangulation.random_seed = config.seed
    o.triangulation.merge_max_reproj_error = config.filter_max_reproj_error_px
    o.triangulation.complete_max_reproj_error = config.filter_max_reproj_error_px
    return o


def ba_options(config: MapConfig, principal_point: bool) -> pycolmap.BundleAdjustmentOptions:
    o = pycolmap.BundleAdjustmentOptions()
    fixed = config.intrinsics is not None
    o.refine_focal_length = not fixed
    o.refine_extra_params = not fixed
    o.refine_principal_point = principal_point and not fixed
    o.print_summary = False
    o.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    o.ceres.solver_options.max_num_iterations = config.final_ba_iterations
    o.ceres.solver_options.num_threads = config.num_threads
    return o
