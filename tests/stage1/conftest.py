import shutil

import pycolmap
import pytest

from rephoto.stage1.features import FeatureConfig
from rephoto.stage1.mapping import MapConfig, QualityGate, build_map

from .synthetic import K_TEST, site_a, survey_poses, write_images

# small synthetic images: fewer points than a real map, so a gate scaled to them
TEST_GATE = QualityGate(min_points=200, max_mean_reprojection_px=1.5, min_mean_track_length=2.3)


def make_config(**kw) -> MapConfig:
    kw = {"intrinsics": K_TEST, "features": FeatureConfig(max_num_features=4096), "gate": TEST_GATE, **kw}
    return MapConfig(**kw)


@pytest.fixture(scope="session")
def survey(tmp_path_factory):
    """12 survey photos of site A and their true poses."""
    folder = tmp_path_factory.mktemp("survey")
    poses = survey_poses(12)
    paths = write_images(site_a(), poses, folder)
    return folder, dict(zip([p.name for p in paths], poses, strict=True))


@pytest.fixture(scope="session")
def built_map(survey, tmp_path_factory):
    pycolmap.set_random_seed(0)
    root = tmp_path_factory.mktemp("map")
    version = build_map(survey[0], root, make_config())
    return root, version


@pytest.fixture
def map_copy(built_map, tmp_path):
    """A private copy of the session map, for tests that change it."""
    dst = tmp_path / "map"
    shutil.copytree(built_map[0], dst)
    return dst
