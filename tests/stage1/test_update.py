import numpy as np
import pycolmap
import pytest

from rephoto.stage1 import mapstore
from rephoto.stage1.localize import Localizer
from rephoto.stage1.mapping import MapNeedsRebuild, register_images
from rephoto.stage1.retrieval import RetrievalIndex

from .conftest import make_config
from .synthetic import site_a, site_b, survey_poses, write_images


@pytest.mark.slow
def test_register_new_images_keeps_old_poses(map_copy, tmp_path):
    old = Localizer(map_copy)
    new = write_images(site_a(), survey_poses(12, offset=0.5)[3:6], tmp_path / "new", "new")
    v2 = register_images(map_copy, new, make_config())
    assert v2.name == "v0002" and mapstore.current_name(map_copy) == "v0002"
    m = mapstore.read_manifest(v2)
    assert m["parent"] == "v0001" and m["kind"] == "register"
    assert not set(m["new_images"]) & set(m["unregistered"])
    loc = Localizer(map_copy)
    assert loc.version == "v0002" and len(loc.names) == len(old.names) + 3
    for n, P in zip(old.names, old.poses, strict=True):
        assert np.allclose(loc.poses[loc.names.index(n)], P, atol=1e-9)  # existing frames fixed
    assert (map_copy / "versions" / "v0001" / "index.npz").is_file()  # old version kept intact


def test_images_of_another_site_need_a_rebuild(map_copy, tmp_path):
    new = write_images(site_b(), survey_poses(12)[2:5], tmp_path / "b", "b")
    with pytest.raises(MapNeedsRebuild, match=r"not registered: b000\.jpg.*rebuild"):
        register_images(map_copy, new, make_config())
    assert mapstore.current_name(map_copy) == "v0001"
    assert mapstore.versions(map_copy) == ["v0001"]


def test_retrieval_ranks_the_same_and_neighbouring_views_first(survey, built_map):
    folder, _ = survey
    paths = sorted(folder.iterdir())
    db = pycolmap.Database.open(str(built_map[1] / "database.db"))
    desc = {im.name: np.asarray(db.read_descriptors(im.image_id).data) for im in db.read_all_images()}
    db.close()
    assert sorted(desc) == [p.name for p in paths]
    index = RetrievalIndex.build(desc)
    saved = RetrievalIndex.load(built_map[1] / "retrieval.npz")
    assert np.allclose(saved.words, index.words)  # deterministic vocabulary
    hits = 0
    for i, p in enumerate(paths):
        top = [n for n, _ in index.query(desc[p.name], 3)]
        assert top[0] == p.name
        neighbours = {paths[j].name for j in (i - 1, i + 1) if 0 <= j < len(paths)}
        hits += bool(neighbours & set(top[1:]))
    assert hits >= len(paths) - 2


@pytest.mark.slow
def test_register_or_rebuild_rebuilds_when_the_site_changed(map_copy, tmp_path):
    from rephoto.stage1.mapping import register_or_rebuild

    resurvey = write_images(site_b(), survey_poses(8), tmp_path / "resurvey", "b")
    version, action = register_or_rebuild(map_copy, resurvey, make_config())
    assert action == "rebuilt" and version.name == "v0002"
    m = mapstore.read_manifest(version)
    assert m["kind"] == "build" and m["parent"] == "v0001" and len(m["images"]) == 8
    assert mapstore.versions(map_copy) == ["v0001", "v0002"]
