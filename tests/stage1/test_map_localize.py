import json

import numpy as np
import pytest

from rephoto import geometry as g
from rephoto.errors import InputFileError, LocalizationFailed
from rephoto.stage1 import mapstore
from rephoto.stage1.localize import Localizer, localize_files
from rephoto.stage1.mapping import MapQualityError, QualityGate, build_map

from .conftest import make_config
from .synthetic import render, site_a, site_b, survey_poses, write_images


def _alignment(loc: Localizer, truth: dict) -> g.Similarity:
    src = np.array([-P[:3, :3].T @ P[:3, 3] for P in loc.poses])
    dst = np.array([truth[n].center for n in loc.names])
    return g.umeyama(src, dst)


def test_map_passes_gate_and_holds_colmap_model(built_map, survey):
    root, version = built_map
    m = mapstore.read_manifest(version)
    assert mapstore.current_name(root) == "v0001" == m["version"]
    q = m["quality"]
    assert q["registered_ratio"] == 1.0
    assert q["mean_reprojection_px"] < 1.0
    assert q["num_points"] >= 200
    for f in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (version / "sparse" / f).is_file()
    assert (version / "database.db").is_file() and (version / "retrieval.npz").is_file()


def test_localize_novel_views_against_truth(built_map, survey):
    _, truth = survey
    loc = Localizer(built_map[0])
    sim = _alignment(loc, truth)
    assert 0.1 < sim.s < 10
    planes = site_a()
    for pose in survey_poses(6, offset=0.4)[1:5]:  # between the survey views
        for gain in (1.0, 0.35):  # as taken and much darker (CLAHE normalises contrast)
            img = (render(planes, pose).astype(np.float32) * gain).astype(np.uint8)
            r = loc.localize(img)
            est = sim.apply_pose(r.pose)
            dc, dr = g.pose_error(est, pose)
            assert r.num_inliers >= 50 and 0 < r.confidence <= 1
            assert dc < 0.05, f"centre error {dc:.3f} m"
            assert np.degrees(dr) < 0.5


def test_query_of_another_site_fails(built_map):
    loc = Localizer(built_map[0])
    img = render(site_b(), survey_poses(12)[4])
    with pytest.raises(LocalizationFailed):
        loc.localize(img)


def test_localize_files_json_and_bad_inputs(built_map, survey, tmp_path):
    folder, _ = survey
    q = sorted(folder.iterdir())[:2]
    out = tmp_path / "loc.json"
    rows = localize_files(built_map[0], q, out)
    data = json.loads(out.read_text())
    assert data == rows and len(rows) == 2
    for r in rows:
        assert r["success"] and np.asarray(r["R"]).shape == (3, 3) and len(r["t"]) == 3 and r["num_inliers"] > 50
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(q[0].read_bytes()[:3000])  # truncated JPEG
    with pytest.raises(InputFileError, match=r"broken\.jpg"):
        localize_files(built_map[0], [q[0], bad], tmp_path / "x.json")
    small = tmp_path / "other_camera.png"
    import cv2

    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(q[0])), (200, 150)))
    with pytest.raises(InputFileError, match=r"other_camera\.png"):
        localize_files(built_map[0], [small], None)


def test_gate_refuses_and_previous_map_stays_current(map_copy, survey):
    before = mapstore.versions(map_copy)
    strict = make_config(gate=QualityGate(min_points=10**7))
    with pytest.raises(MapQualityError, match="3D points"):
        build_map(survey[0], map_copy, strict)
    assert mapstore.versions(map_copy) == before
    assert mapstore.current_name(map_copy) == before[-1]
    assert not (map_copy / "staging").exists()
    Localizer(map_copy)  # still loads


def test_bad_folders_name_the_file(map_copy, survey, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputFileError, match="empty"):
        build_map(empty, map_copy, make_config())
    folder = tmp_path / "imgs"
    folder.mkdir()
    for p in sorted(survey[0].iterdir())[:4]:
        (folder / p.name).write_bytes(p.read_bytes())
    (folder / "zz_corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0garbage")
    with pytest.raises(InputFileError, match=r"zz_corrupt\.jpg"):
        build_map(folder, map_copy, make_config())
    assert mapstore.current_name(map_copy) == "v0001"


def test_too_few_overlapping_images_refused(map_copy, tmp_path):
    planes_a, planes_b = site_a(), site_b()
    poses = survey_poses(12)
    folder = tmp_path / "mixed"
    write_images(planes_a, [poses[0]], folder, "a")
    write_images(planes_b, [poses[6]], folder, "b")
    write_images(planes_a, [poses[11]], folder, "c")
    with pytest.raises(MapQualityError, match=r"mixed"):
        build_map(folder, tmp_path / "fresh", make_config())
    assert mapstore.current_name(tmp_path / "fresh") is None
    with pytest.raises(MapQualityError, match=r"mixed"):  # over an existing map: the good version stays
        build_map(folder, map_copy, make_config())
    assert mapstore.versions(map_copy) == ["v0001"] and mapstore.current_name(map_copy) == "v0001"


def test_images_of_another_site_fail_per_file(built_map, tmp_path):
    other = write_images(site_b(), [survey_poses(12)[4]], tmp_path / "b", "other_site")
    ours = sorted(p for p in built_map[1].joinpath("images").iterdir())[:1]
    rows = localize_files(built_map[0], ours + other, None)
    assert rows[0]["success"] and not rows[1]["success"]
    assert "other_site000.jpg" in rows[1]["error"] and rows[1]["R"] is None
    with pytest.raises(LocalizationFailed, match=r"other_site000\.jpg"):
        Localizer(built_map[0]).localize_path(other[0])


def test_register_refuses_corrupt_and_other_camera_images_naming_them(map_copy, survey, tmp_path):
    from rephoto.stage1.mapping import register_images

    good = sorted(survey[0].iterdir())[0]
    bad = tmp_path / "new_corrupt.jpg"
    bad.write_bytes(good.read_bytes()[:2000])
    with pytest.raises(InputFileError, match=r"new_corrupt\.jpg"):
        register_images(map_copy, [bad], make_config())
    import cv2

    small = tmp_path / "new_other_camera.jpg"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(good)), (160, 120)))
    with pytest.raises(InputFileError, match=r"new_other_camera\.jpg.*different camera"):
        register_images(map_copy, [small], make_config())
    with pytest.raises(InputFileError, match="no new images"):
        register_images(map_copy, [], make_config())
    assert mapstore.versions(map_copy) == ["v0001"]


def test_localize_with_intrinsics_of_another_size_names_the_file(built_map, survey):
    p = sorted(survey[0].iterdir())[0]
    K_other = g.Intrinsics.from_hfov(640, 480, np.radians(70.0))
    with pytest.raises(InputFileError, match=rf"{p.name}.*640×480"):
        Localizer(built_map[0]).localize_path(p, K_other)


def test_quick_features_fall_back_to_the_maps_own(built_map):
    from rephoto.errors import ConfigError
    from rephoto.stage1.localize import LOCALIZE_PRESETS, LocalizeConfig

    img = render(site_a(), survey_poses(6, offset=0.4)[2])
    quick = Localizer(built_map[0], LocalizeConfig(quick_min_side_px=0))  # (these test images are small)
    assert quick.features_config.first_octave == 0 and quick.fallback_features.first_octave == -1
    r = quick.localize(img)
    assert r.passes == 1 and set(r.stage_s) == {"extract", "retrieve", "match", "pose"}
    assert r.num_inliers >= 30
    # a first pass that cannot work (no features survive the peak threshold): the fallback localizes
    starved = Localizer(built_map[0], LocalizeConfig(query_peak_threshold=0.5, quick_min_side_px=0))
    r2 = starved.localize(img)
    assert r2.passes == 2 and np.allclose(r2.pose.center, r.pose.center, atol=0.05 * quick._radius)
    with pytest.raises(LocalizationFailed, match="features"):
        Localizer(built_map[0], LocalizeConfig(query_peak_threshold=0.5, fallback=False,
                                               quick_min_side_px=0)).localize(img)
    assert Localizer(built_map[0], LOCALIZE_PRESETS["accurate"]).fallback_features is None
    with pytest.raises(ConfigError, match="top_k"):
        LocalizeConfig(top_k=0)
