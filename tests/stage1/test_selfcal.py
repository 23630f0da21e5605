"""Self-calibrated maps: focal length recovered, the map camera read back, used by localization; EXIF priors."""

import json
import shutil

import cv2
import numpy as np
import pycolmap
import pytest
from PIL import Image

from rephoto import geometry as g
from rephoto.errors import InputFileError
from rephoto.stage1 import localize as localize_mod
from rephoto.stage1 import mapstore
from rephoto.stage1.localize import LocalizeConfig, Localizer
from rephoto.stage1.mapping import MapCamera, build_map, exif_focal_px, map_camera, map_cameras

from .conftest import make_config
from .synthetic import K_TEST, render, site_a, survey_poses

EXIF_IFD = 0x8769


@pytest.fixture(scope="module")
def selfcal_map(survey, tmp_path_factory):
    """The session's 12 survey photos mapped without their intrinsics (prior: 1.2 × 320 px, 68 % off)."""
    pycolmap.set_random_seed(0)
    root = tmp_path_factory.mktemp("selfcal")
    return root, build_map(survey[0], root, make_config(intrinsics=None))


def _centre_error(loc: Localizer, truth: dict, pose: g.Pose, est: g.Pose) -> float:
    src = np.array([-P[:3, :3].T @ P[:3, 3] for P in loc.poses])
    dst = np.array([truth[n].center for n in loc.names])
    return float(np.linalg.norm(g.umeyama(src, dst).apply_pose(est).center - pose.center))


def test_selfcal_recovers_the_focal_length(selfcal_map):
    _, version = selfcal_map
    cam = map_camera(version)
    assert cam.self_calibrated and cam.model == "SIMPLE_RADIAL" and len(cam.distortion) == 1
    assert abs(cam.intrinsics.fx / K_TEST.fx - 1) < 0.02, cam
    assert abs(cam.intrinsics.cx - K_TEST.cx) < 0.05 * K_TEST.width and abs(cam.intrinsics.cy - K_TEST.cy) < 0.05 * 240
    m = mapstore.read_manifest(version)
    assert m["camera_priors"]["320x240"] == {"focal_px": 1.2 * 320, "source": "default", "images": 12}
    assert m["quality"]["registered_ratio"] == 1.0
    # the manifest camera is the reconstruction's
    rec_cam = next(iter(pycolmap.Reconstruction(str(version / "sparse")).cameras.values()))
    assert np.allclose(cam.params, rec_cam.params, rtol=0, atol=1e-9)


def test_map_camera_of_a_known_intrinsics_map_is_exact(built_map, tmp_path):
    root, version = built_map
    for where in (root, version):
        cam = map_camera(where)
        assert cam.intrinsics == K_TEST and not cam.self_calibrated
        assert cam.model == "PINHOLE" and cam.distortion == ()
        assert cam.params == (K_TEST.fx, K_TEST.fy, K_TEST.cx + 0.5, K_TEST.cy + 0.5)
    assert map_cameras(root) == {(320, 240): map_camera(root)}
    # a map written before the manifest held its camera: read from its config
    old = tmp_path / "old"
    shutil.copytree(version, old)
    m = json.loads((old / mapstore.MANIFEST).read_text())
    del m["camera"], m["cameras"]
    (old / mapstore.MANIFEST).write_text(json.dumps(m))
    assert map_camera(old) == map_camera(version)


def test_map_camera_of_an_old_selfcal_map_comes_from_the_reconstruction(selfcal_map, tmp_path):
    old = tmp_path / "old"
    shutil.copytree(selfcal_map[1], old)
    m = json.loads((old / mapstore.MANIFEST).read_text())
    del m["camera"], m["cameras"]
    (old / mapstore.MANIFEST).write_text(json.dumps(m))
    assert map_camera(old) == map_camera(selfcal_map[1])
    assert MapCamera.from_json(map_camera(old).to_json()) == map_camera(old)


def test_same_size_query_uses_the_refined_map_camera(selfcal_map, survey, monkeypatch):
    root, version = selfcal_map
    cam = map_camera(version)
    seen = []
    real = pycolmap.estimate_and_refine_absolute_pose

    def spy(p2d, p3d, camera, est, ref):
        seen.append((camera.model.name, tuple(camera.params), est.estimate_focal_length, ref.refine_focal_length,
                     ref.refine_extra_params))
        return real(p2d, p3d, camera, est, ref)

    monkeypatch.setattr(localize_mod.pycolmap, "estimate_and_refine_absolute_pose", spy)
    loc = Localizer(root)
    pose = survey_poses(6, offset=0.4)[2]
    r = loc.localize(render(site_a(), pose))
    assert seen and all(s == (cam.model, cam.params, False, False, False) for s in seen)
    assert r.camera_source == "map" and r.focal_px == pytest.approx(cam.intrinsics.fx)
    assert _centre_error(loc, survey[1], pose, r.pose) < 0.05


def test_query_from_another_camera_refused_or_its_focal_estimated(selfcal_map, survey):
    root, _ = selfcal_map
    pose = survey_poses(6, offset=0.4)[3]
    K_other = g.Intrinsics.from_hfov(400, 300, np.radians(60.0))
    img = render(site_a(), pose, K_other)
    with pytest.raises(InputFileError, match="different camera"):
        Localizer(root).localize(img)
    loc = Localizer(root, LocalizeConfig(other_camera="estimate"))
    r = loc.localize(img)
    assert r.camera_source == "estimated"
    assert abs(r.focal_px / K_other.fx - 1) < 0.03, (r.focal_px, K_other.fx)
    assert _centre_error(loc, survey[1], pose, r.pose) < 0.1
    given = Localizer(root).localize(img, K_other)  # an explicit K still works, held fixed
    assert given.camera_source == "given" and given.focal_px == pytest.approx(K_other.fx)


def _with_exif(src, dst, **ifd_tags) -> None:
    ex = Image.Exif()
    sub = ex.get_ifd(EXIF_IFD)
    for tag, v in ifd_tags.items():
        sub[int(tag[1:])] = v
    with Image.open(src) as im:
        im.save(dst, exif=ex, quality=95)


def test_exif_focal_length_in_pixels(survey, tmp_path):
    src = sorted(survey[0].iterdir())[0]
    a = tmp_path / "plane.jpg"
    _with_exif(src, a, t37386=4.0, t41486=57.0, t41488=4)  # 4 mm lens, 57 px per mm
    assert exif_focal_px(a) == pytest.approx(228.0)
    b = tmp_path / "inch.jpg"
    _with_exif(src, b, t37386=4.0, t41486=57.0 * 25.4, t41488=2, t40962=640)  # resized from 640 px wide
    assert exif_focal_px(b) == pytest.approx(114.0)
    c = tmp_path / "f35.jpg"
    _with_exif(src, c, t41989=28)
    assert exif_focal_px(c) == pytest.approx(28 / 43.27 * 400.0)
    assert exif_focal_px(src) is None
    d = tmp_path / "absurd.jpg"
    _with_exif(src, d, t41989=5000)
    assert exif_focal_px(d) is None


def test_exif_focal_length_seeds_the_map_camera(survey, tmp_path):
    folder = tmp_path / "exif"
    folder.mkdir()
    f_true = K_TEST.fx
    for p in sorted(survey[0].iterdir()):
        _with_exif(p, folder / p.name, t37386=4.0, t41486=f_true * 1.05 / 4.0, t41488=4)  # 5 % off
    version = build_map(folder, tmp_path / "map", make_config(intrinsics=None))
    prior = mapstore.read_manifest(version)["camera_priors"]["320x240"]
    assert prior["source"] == "exif" and prior["focal_px"] == pytest.approx(f_true * 1.05)
    db = pycolmap.Database.open(str(version / "database.db"))
    try:
        (db_cam,) = db.read_all_cameras()
    finally:
        db.close()
    assert db_cam.has_prior_focal_length and db_cam.params[0] == pytest.approx(f_true * 1.05)
    assert abs(map_camera(version).intrinsics.fx / f_true - 1) < 0.02


def test_one_camera_per_image_size(survey, tmp_path):
    folder = tmp_path / "two_sizes"
    folder.mkdir()
    paths = sorted(survey[0].iterdir())
    for p in paths:
        shutil.copy(p, folder / p.name)
    K_big = K_TEST.scaled(1.25)  # the same lens on a 400×300 sensor crop-free: another camera
    for i, pose in enumerate(survey_poses(6, offset=0.5)[:5]):
        cv2.imwrite(str(folder / f"big{i}.png"), cv2.cvtColor(render(site_a(), pose, K_big), cv2.COLOR_RGB2BGR))
    version = build_map(folder, tmp_path / "map", make_config(intrinsics=None))
    cams = map_cameras(version)
    assert set(cams) == {(320, 240), (400, 300)}
    assert map_camera(version).size == (320, 240)  # most photos
    assert abs(cams[(400, 300)].intrinsics.fx / K_big.fx - 1) < 0.03
    assert Localizer(version).localize(render(site_a(), survey_poses(6, offset=0.3)[2], K_big)).camera_source == "map"


def test_principal_point_guard_keeps_it_at_the_centre(survey, tmp_path, caplog):
    version = build_map(survey[0], tmp_path / "map", make_config(intrinsics=None, max_principal_offset=0.0))
    cam = map_camera(version)
    assert cam.params[1:3] == (160.0, 120.0)  # COLMAP's centre, where the import put it: not refined
    assert "kept at the centre" in caplog.text
    assert abs(cam.intrinsics.fx / K_TEST.fx - 1) < 0.03


def test_register_into_a_selfcal_map_keeps_its_camera(selfcal_map, tmp_path):
    from rephoto.stage1.mapping import register_images

    root = tmp_path / "map"
    shutil.copytree(selfcal_map[0], root)
    before = map_camera(root)
    new = []
    for i, pose in enumerate(survey_poses(6, offset=0.5)[1:4]):
        p = tmp_path / f"new{i}.jpg"
        cv2.imwrite(str(p), cv2.cvtColor(render(site_a(), pose), cv2.COLOR_RGB2BGR))
        new.append(p)
    version = register_images(root, new, make_config(intrinsics=None))
    assert version.name == "v0002" and map_camera(version) == before
    rec_cam = next(iter(pycolmap.Reconstruction(str(version / "sparse")).cameras.values()))
    assert tuple(float(v) for v in rec_cam.params) == before.params
    small = tmp_path / "small.jpg"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(new[0])), (160, 120)))
    with pytest.raises(InputFileError, match=r"small\.jpg.*different camera"):
        register_images(root, [small], make_config(intrinsics=None))
