"""Map building, quality gate and map updates (register new images); target photos are registered by sitemap.

``build_map(images_dir, out_dir, config) -> Path`` builds a new version of the map rooted at
``out_dir`` (see ``mapstore`` for the layout) and returns the version folder. The pipeline:
read every image (a corrupt one raises InputFileError naming it) -> CLAHE + SIFT (``features``) written
into a COLMAP database -> pairs (exhaustive for small sets, else sequential + retrieval) matched and
verified by pycolmap -> incremental mapping with the known intrinsics held fixed -> final global BA ->
quality gate -> localization and retrieval indices -> publish. A failed build leaves the current
version untouched.

Without known intrinsics the map self-calibrates: one shared camera per image size (``camera_model``,
radial distortion), its focal length seeded from EXIF where the photos carry it (``exif_focal_px``;
else COLMAP's 1.2 × the longer side), focal length and distortion refined by every bundle adjustment,
and the principal point too in the final one (kept at the image centre when it runs off,
``max_principal_offset``). The refined camera is written into the manifest; ``map_camera`` reads
the camera of any map, known or self-calibrated.

The settings and the pycolmap options made from them are ``colmap_options``'s, the map camera
``mapcamera``'s; their public names are importable from here too.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from rephoto.errors import ConfigError, InputFileError, MapNeedsRebuild, MapQualityError
from rephoto.geometry import Intrinsics
from rephoto.imageio import exif_orientation, write_upright
from rephoto.stage1 import mapstore
from rephoto.stage1.colmap import pycolmap
from rephoto.stage1.colmap_options import (
    MAP_PRESETS,
    MapConfig,
    QualityGate,
    ba_options,
    colmap_defaults,
    mapper_options,
    matching_options,
    reader_options,
)
from rephoto.stage1.features import extract, list_images, read_image_rgb
from rephoto.stage1.mapcamera import MapCamera, cameras_json, load_config_intrinsics, map_camera, map_cameras
from rephoto.stage1.retrieval import RetrievalIndex

logger = logging.getLogger(__name__)

INDEX_FILE = "index.npz"
RETRIEVAL_FILE = "retrieval.npz"


# ---- helpers --------------------------------------------------------------------------------


def _check_images(images_dir: Path, names: list[str], config: MapConfig) -> dict[str, tuple[int, int]]:
    if len(names) < config.min_images:
        raise InputFileError(
            f"{images_dir}: found {len(names)} images, a map needs at least {config.min_images}"
        )
    sizes = {}
    for n in names:
        im = read_image_rgb(images_dir / n)
        sizes[n] = (im.shape[1], im.shape[0])
        K = config.intrinsics
        if K is not None and sizes[n] != (K.width, K.height):
            raise InputFileError(
                f"{images_dir / n}: image is {sizes[n][0]}×{sizes[n][1]} but the camera intrinsics are "
                f"{K.width}×{K.height} (a different camera?)"
            )
    return sizes




# ---- self-calibration: EXIF focal prior, one camera per image size ----------------------------

_EXIF_IFD = 0x8769
_TAG_FOCAL_MM, _TAG_FOCAL_35MM = 37386, 41989
_TAG_PLANE_XRES, _TAG_PLANE_UNIT, _TAG_PIXEL_X = 41486, 41488, 40962
_PLANE_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}  # FocalPlaneResolutionUnit: inch, cm, mm, µm
_FULL_FRAME_DIAGONAL_MM = 43.27  # 36 × 24 mm: the 35 mm equivalent is defined on the diagonal (CIPA)


def _exif_number(v) -> float | None:
    try:
        x = float(v[0]) / float(v[1]) if isinstance(v, tuple) else float(v)
    except (TypeError, ValueError, ZeroDivisionError, IndexError):
        return None
    return x if np.isfinite(x) and x > 0 else None


def exif_focal_px(path: Path) -> float | None:
    """Focal length in pixels from a photo's EXIF, or None where it carries none (or an implausible one).

    FocalLength (mm) × FocalPlaneXResolution (pixels per unit; rescaled when PixelXDimension says the
    photo was resized) first, else FocalLengthIn35mmFilm on the frame diagonal."""
    try:
        with Image.open(path) as im:
            w, h = im.size
            exif = im.getexif()
            tags = {**dict(exif), **dict(exif.get_ifd(_EXIF_IFD))}
    except (OSError, ValueError, SyntaxError) as e:
        raise InputFileError(f"{path}: corrupt or unreadable image ({e})") from e
    f_mm, xres = _exif_number(tags.get(_TAG_FOCAL_MM)), _exif_number(tags.get(_TAG_PLANE_XRES))
    unit_mm = _PLANE_UNIT_MM.get(int(_exif_number(tags.get(_TAG_PLANE_UNIT)) or 2))
    f35 = _exif_number(tags.get(_TAG_FOCAL_35MM))
    f = None
    if f_mm and xres and unit_mm:
        f = f_mm * xres / unit_mm
        full_w = _exif_number(tags.get(_TAG_PIXEL_X))
        if full_w and abs(full_w - w) > 1:
            f *= w / full_w
    elif f35:
        f = f35 / _FULL_FRAME_DIAGONAL_MM * float(np.hypot(w, h))
    return f if f and 0.2 * max(w, h) < f < 20.0 * max(w, h) else None


def _focal_prior(images_dir: Path, names: list[str]) -> float | None:
    """The median EXIF focal length (pixels) of photos of one size; None where none carries one."""
    fs = [f for f in (exif_focal_px(images_dir / n) for n in names) if f is not None]
    return float(np.median(fs)) if fs else None


def _size_groups(names: list[str], sizes: dict[str, tuple[int, int]]) -> dict[tuple[int, int], list[str]]:
    groups: dict[tuple[int, int], list[str]] = {}
    for n in names:
        groups.setdefault(sizes[n], []).append(n)
    return groups


def _import_images(db_path: Path, img_dir: Path, names: list[str], sizes: dict[str, tuple[int, int]],
                   config: MapConfig) -> dict[str, dict]:
    """Import the photos into the database, one shared camera per image size; return each size's prior."""
    priors = {}
    for size, group in _size_groups(names, sizes).items():
        f = _focal_prior(img_dir, group) if config.intrinsics is None and config.exif_focal_prior else None
        pycolmap.import_images(str(db_path), str(img_dir), pycolmap.CameraMode.SINGLE, group,
                               reader_options(config, focal_prior_px=f, size=size))
        if config.intrinsics is not None:
            continue
        default = 1.2 * max(size)
        priors[f"{size[0]}x{size[1]}"] = {"focal_px": f or default, "source": "exif" if f else "default",
                                         "images": len(group)}
        logger.info("map build: camera %d×%d for %d images, focal prior %.1f px (%s)", *size, len(group),
                    f or default, "EXIF" if f else "1.2 × longer side")
    return priors


def _extract_into_db(db_path: Path, images_dir: Path, names: list[str], config: MapConfig) -> dict[str, np.ndarray]:
    """Write keypoints/descriptors of ``names`` (already imported) into the database. Returns descriptors."""
    out: dict[str, np.ndarray] = {}
    db = pycolmap.Database.open(str(db_path))
    try:
        by_name = {im.name: im.image_id for im in db.read_all_images()}
        for n in tqdm(names, desc="features", unit="img", leave=False):
            f = extract(read_image_rgb(images_dir / n), config.features)
            if len(f) < 20:
                raise InputFileError(f"{images_dir / n}: only {len(f)} features (blank or blurred image?)")
            iid = by_name[n]
            db.write_keypoints(iid, f.keypoints)
            db.write_descriptors(iid, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, f.descriptors))
            out[n] = f.descriptors
    finally:
        db.close()
    return out




def _match_pairs(db_path: Path, pairs: list[tuple[str, str]], work: Path, config: MapConfig) -> None:
    pairs_file = work / "pairs.txt"
    pairs_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    m, v = matching_options(config)
    p = pycolmap.ImportedPairingOptions()
    p.match_list_path = str(pairs_file)
    pycolmap.match_image_pairs(str(db_path), m, p, v, device=pycolmap.Device.cpu)


def _pairs_for(names: list[str], descriptors: dict[str, np.ndarray], config: MapConfig) -> list[tuple[str, str]]:
    """Sequential neighbours plus retrieval neighbours (for sets too large to match exhaustively)."""
    pairs: set[tuple[str, str]] = set()
    for i, a in enumerate(names):
        for b in names[i + 1 : i + 1 + config.sequential_overlap]:
            pairs.add((a, b))
    index = RetrievalIndex.build(descriptors, config.retrieval)
    for a in names:
        for b, _ in index.query(descriptors[a], config.retrieval_pairs + 1):
            if b != a:
                pairs.add(tuple(sorted((a, b))))
    return sorted(pairs)




def _final_ba(rec: pycolmap.Reconstruction, config: MapConfig) -> pycolmap.Reconstruction:
    """Global BA; a self-calibrating map also refines the principal point here, undone (then BA again
    without it) where it runs more than ``max_principal_offset`` of the longer side off the centre."""
    if config.intrinsics is not None or not config.refine_principal_point:
        pycolmap.bundle_adjustment(rec, ba_options(config, principal_point=False))
        return rec
    backup = pycolmap.Reconstruction(rec)
    pycolmap.bundle_adjustment(rec, ba_options(config, principal_point=True))
    off = {cid: _principal_offset(cam) for cid, cam in rec.cameras.items()}
    if max(off.values(), default=0.0) <= config.max_principal_offset:
        return rec
    logger.warning("map build: refined principal point %.1f %% of the image off the centre (> %.1f %%): kept "
                   "at the centre", 100 * max(off.values()), 100 * config.max_principal_offset)
    pycolmap.bundle_adjustment(backup, ba_options(config, principal_point=False))
    return backup


def _principal_offset(cam: pycolmap.Camera) -> float:
    """Distance of the principal point from the image centre, as a fraction of the longer side."""
    d = np.hypot(cam.principal_point_x - cam.width / 2.0, cam.principal_point_y - cam.height / 2.0)
    return float(d / max(cam.width, cam.height))


def quality(rec: pycolmap.Reconstruction, num_images: int) -> dict[str, float]:
    return {
        "num_images": num_images,
        "num_registered": rec.num_reg_images(),
        "registered_ratio": rec.num_reg_images() / max(num_images, 1),
        "mean_reprojection_px": float(rec.compute_mean_reprojection_error()),
        "mean_track_length": float(rec.compute_mean_track_length()),
        "num_points": rec.num_points3D(),
    }


def check_quality(stats: dict[str, float], gate: QualityGate, where: Path) -> None:
    """Raise MapQualityError with every failed criterion in one line."""
    bad = []
    if stats["num_registered"] < gate.min_registered:
        bad.append(f"{stats['num_registered']} images registered (< {gate.min_registered})")
    if stats["registered_ratio"] < gate.min_registered_ratio:
        bad.append(f"registered ratio {stats['registered_ratio']:.2f} (< {gate.min_registered_ratio})")
    if stats["mean_reprojection_px"] > gate.max_mean_reprojection_px:
        bad.append(f"mean reprojection error {stats['mean_reprojection_px']:.2f} px "
                   f"(> {gate.max_mean_reprojection_px})")
    if stats["mean_track_length"] < gate.min_mean_track_length:
        bad.append(f"mean track length {stats['mean_track_length']:.2f} (< {gate.min_mean_track_length})")
    if stats["num_points"] < gate.min_points:
        bad.append(f"{stats['num_points']} 3D points (< {gate.min_points})")
    if bad:
        raise MapQualityError(f"{where}: map refused by the quality gate: " + "; ".join(bad))


def _largest(recs: dict[int, pycolmap.Reconstruction], where: Path) -> pycolmap.Reconstruction:
    if not recs:
        raise MapQualityError(
            f"{where}: no reconstruction: too few overlapping images (or images of different sites)"
        )
    return max(recs.values(), key=lambda r: r.num_reg_images())


def write_index(rec: pycolmap.Reconstruction, db_path: Path, out_dir: Path, config: MapConfig) -> None:
    """Write ``index.npz`` (2D–3D observations with descriptors) and ``retrieval.npz``."""
    db = pycolmap.Database.open(str(db_path))
    try:
        reg = sorted(rec.reg_image_ids())
        names, poses = [], []
        obs_img, obs_xy, obs_pid, obs_desc = [], [], [], []
        all_desc: dict[str, np.ndarray] = {}
        for k, iid in enumerate(reg):
            im = rec.image(iid)
            desc = np.asarray(db.read_descriptors(iid).data, dtype=np.uint8)
            all_desc[im.name] = desc
            idx = np.asarray(im.get_observation_point2D_idxs(), dtype=np.int64)
            pts = im.get_observation_points2D()
            xy = np.array([p.xy for p in pts], dtype=np.float64).reshape(-1, 2)
            pid = np.array([p.point3D_id for p in pts], dtype=np.int64)
            names.append(im.name)
            poses.append(np.asarray(im.cam_from_world().matrix()))
            obs_img.append(np.full(len(idx), k, dtype=np.int32))
            obs_xy.append(xy)
            obs_pid.append(pid)
            obs_desc.append(desc[idx])
    finally:
        db.close()
    pids = np.array(sorted(rec.point3D_ids()), dtype=np.int64)
    xyz = np.array([rec.point3D(int(p)).xyz for p in pids], dtype=np.float64).reshape(-1, 3)
    pid_all = np.concatenate(obs_pid)
    np.savez(
        out_dir / INDEX_FILE,
        names=np.array(names),
        poses=np.stack(poses),
        obs_image=np.concatenate(obs_img),
        obs_xy=np.concatenate(obs_xy),
        obs_point=np.searchsorted(pids, pid_all),
        obs_desc=np.concatenate(obs_desc),
        point_ids=pids,
        points=xyz,
    )
    RetrievalIndex.build(all_desc, config.retrieval).save(out_dir / RETRIEVAL_FILE)


def _config_json(config: MapConfig) -> dict:
    d = asdict(config)
    return d


def _write_model(rec: pycolmap.Reconstruction, version: Path) -> None:
    sparse = version / "sparse"
    sparse.mkdir(parents=True, exist_ok=True)
    rec.write(str(sparse))




# ---- public API -----------------------------------------------------------------------------


def _stage_image(src: Path, dst: Path) -> None:
    """A map photo into the version's images/: linked, or rotated upright when it carries an EXIF
    orientation (COLMAP reads files raw, while the features and sizes come from ``read_image_rgb``)."""
    if exif_orientation(src) == 1:
        mapstore.link_or_copy(src, dst)
    else:
        write_upright(src, dst)


# Flight records beside a folder of photos that give the vehicle's position at each: ``rephoto map capture``'s
# and the survey flight's (``stage1.survey``); both list ``images`` with ``image`` and ``telemetry_ned``.
FLIGHT_RECORDS = ("capture.json", "survey.json")


def capture_positions(images_dir: Path, names: set[str]) -> dict[str, list[float]]:
    """image name → the vehicle's local-NED position when it was taken, from the flight record that
    ``rephoto map capture`` or the survey writes beside its ``images/``; {} for photos without one."""
    record = next((p for p in (Path(images_dir).parent / n for n in FLIGHT_RECORDS) if p.is_file()), None)
    if record is None:
        return {}
    try:
        images = json.loads(record.read_text()).get("images", [])
        return {r["image"]: [float(x) for x in r["telemetry_ned"]] for r in images if r["image"] in names}
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise InputFileError(f"{record}: not a capture record ({e})") from None


def build_map(images_dir: Path, out_dir: Path, config: MapConfig | None = None) -> Path:
    """Build a new map version from every image in ``images_dir``; return the published version folder.

    Raises InputFileError (empty folder, corrupt image, wrong size) or MapQualityError (too few
    overlapping images, gate failed); the previous current version is untouched in both cases.
    """
    config = config or MapConfig()
    images_dir, out_dir = Path(images_dir), Path(out_dir)
    t0 = time.monotonic()
    names = list_images(images_dir)
    sizes = _check_images(images_dir, names, config)
    pycolmap.set_random_seed(config.seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    with mapstore.staging(out_dir) as st:
        img_dir = st / "images"
        for n in names:
            _stage_image(images_dir / n, img_dir / n)
        db_path = st / "database.db"
        logger.info("map build: %d images from %s", len(names), images_dir)
        pycolmap.Database.open(str(db_path)).close()  # import_images needs the file to exist
        priors = _import_images(db_path, img_dir, names, sizes, config)
        descriptors = _extract_into_db(db_path, img_dir, names, config)
        if len(names) <= config.exhaustive_max_images:
            pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
        else:
            pairs = _pairs_for(names, descriptors, config)
        logger.info("map build: matching %d pairs", len(pairs))
        _match_pairs(db_path, pairs, st, config)
        logger.info("map build: incremental mapping")
        work = st / "mapper"
        work.mkdir()
        recs = pycolmap.incremental_mapping(str(db_path), str(img_dir), str(work), mapper_options(config))
        rec = _largest(recs, images_dir)
        if config.final_ba:
            rec = _final_ba(rec, config)
        shutil.rmtree(work, ignore_errors=True)
        stats = quality(rec, len(names))
        logger.info("map build: %s", stats)
        check_quality(stats, config.gate, images_dir)
        _write_model(rec, st)
        write_index(rec, db_path, st, config)
        registered = {rec.image(i).name for i in rec.reg_image_ids()}
        positions = capture_positions(images_dir, registered)
        if positions:
            mapstore.write_json(st / mapstore.POSITIONS_FILE, positions)
        mapstore.write_json(st / mapstore.MANIFEST, {
            "kind": "build",
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "source": str(images_dir),
            "parent": mapstore.current_name(out_dir),
            "images": names,
            "unregistered": sorted(set(names) - registered),
            "quality": stats,
            "config": _config_json(config),
            **cameras_json(rec, config),
            **({"camera_priors": priors} if priors else {}),
            "build_s": time.monotonic() - t0,
        })
        return mapstore.publish(out_dir, st)


def _check_new_images(root: Path, cur: Path, manifest: dict, images: list[Path], config: MapConfig) -> None:
    """New images must be there, not in the map already, and of the map camera's size."""
    if not images:
        raise InputFileError(f"{root}: no new images given to register")
    existing = set(manifest["images"])
    K = config.intrinsics
    cam_w, cam_h = (K.width, K.height) if K is not None else map_camera(cur).size
    for p in images:
        if p.name in existing:
            raise InputFileError(f"{p}: an image named {p.name} is already in map {cur}")
        im = read_image_rgb(p)
        if (im.shape[1], im.shape[0]) != (cam_w, cam_h):
            raise InputFileError(f"{p}: image is {im.shape[1]}×{im.shape[0]}, the map camera is "
                                 f"{cam_w}×{cam_h} (a different camera?)")


def _map_new_images(st: Path, cur: Path, root: Path, images: list[Path],
                    config: MapConfig) -> tuple[pycolmap.Reconstruction, Path]:
    """Into staging ``st``, a clone of version ``cur``: import, extract and match the new images, then
    register them with the existing frames fixed. Returns the reconstruction and the database path."""
    mapstore.clone_version(cur, st)
    for f in (mapstore.MANIFEST, INDEX_FILE, RETRIEVAL_FILE):
        (st / f).unlink(missing_ok=True)
    img_dir = st / "images"
    new = [p.name for p in images]
    for p in images:
        _stage_image(p, img_dir / p.name)
    db_path = st / "database.db"
    db = pycolmap.Database.open(str(db_path))
    cam_id = next(iter(db.read_all_cameras())).camera_id
    db.close()
    pycolmap.import_images(str(db_path), str(img_dir), pycolmap.CameraMode.SINGLE, new,
                           reader_options(config, existing_camera_id=cam_id))
    descriptors = _extract_into_db(db_path, img_dir, new, config)
    index = RetrievalIndex.load(cur / RETRIEVAL_FILE)
    pairs: set[tuple[str, str]] = {(a, b) for i, a in enumerate(new) for b in new[i + 1 :]}
    for a in new:
        for b, _ in index.query(descriptors[a], config.retrieval_pairs):
            pairs.add((a, b))
    _match_pairs(db_path, sorted(pairs), st, config)
    opts = mapper_options(config, fixed_camera=True)  # a self-calibrated camera stays as the map has it
    opts.fix_existing_frames = True
    opts.mapper.fix_existing_frames = True
    work = st / "mapper"
    work.mkdir()
    recs = pycolmap.incremental_mapping(str(db_path), str(img_dir), str(work), opts,
                                        input_path=str(st / "sparse"))
    rec = _largest(recs, root)
    shutil.rmtree(work, ignore_errors=True)
    return rec, db_path


def register_images(map_dir: Path, images: list[Path], config: MapConfig | None = None) -> Path:
    """Register new images into the current map without a rebuild; publish and return the new version.

    Existing camera poses stay fixed; new images are matched to each other and to their retrieval
    neighbours in the map, then registered and triangulated by pycolmap's incremental mapper seeded
    with the existing model. Raises MapNeedsRebuild when fewer than ``register_min_ratio`` of them
    register (the site changed too much); the current version is untouched then.
    """
    config = config or MapConfig()
    root = Path(map_dir)
    cur = mapstore.resolve(root)
    manifest = mapstore.read_manifest(cur)
    if config.intrinsics is None:
        config = _with_intrinsics(config, load_config_intrinsics(manifest))
    images = [Path(p) for p in images]
    _check_new_images(root, cur, manifest, images, config)
    pycolmap.set_random_seed(config.seed)
    t0 = time.monotonic()
    with mapstore.staging(root) as st:
        new = [p.name for p in images]
        rec, db_path = _map_new_images(st, cur, root, images, config)
        registered = {rec.image(i).name for i in rec.reg_image_ids()}
        ok_new = [n for n in new if n in registered]
        ratio = len(ok_new) / len(new)
        logger.info("map update: registered %d of %d new images", len(ok_new), len(new))
        if ratio < config.register_min_ratio:
            missed = [n for n in new if n not in registered]
            listed = ", ".join(missed[:5]) + (f" and {len(missed) - 5} more" if len(missed) > 5 else "")
            raise MapNeedsRebuild(
                f"{root}: only {len(ok_new)} of {len(new)} new images registered into {cur.name} "
                f"(< {config.register_min_ratio:.0%}; not registered: {listed}); the site changed too much "
                "or the images show another site: rebuild the map"
            )
        all_names = list(manifest["images"]) + new
        stats = quality(rec, len(all_names))
        check_quality(stats, config.gate, root)
        shutil.rmtree(st / "sparse")
        _write_model(rec, st)
        write_index(rec, db_path, st, config)
        mapstore.write_json(st / mapstore.MANIFEST, {
            **manifest,
            "kind": "register",
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "parent": cur.name,
            "images": all_names,
            "new_images": new,
            "unregistered": sorted(set(all_names) - registered),
            "quality": stats,
            "build_s": time.monotonic() - t0,
        })
        return mapstore.publish(root, st)


def register_or_rebuild(
    map_dir: Path, images: list[Path], config: MapConfig | None = None, rebuild_from: str = "new"
) -> tuple[Path, str]:
    """Register ``images`` into the map; when too few register (the site changed), rebuild.

    ``rebuild_from``: "new" rebuilds from ``images`` alone (a fresh survey of the changed site), "all"
    from the current map's images plus ``images``. A failed rebuild raises and leaves the current
    version in place. Returns (published version folder, "registered" | "rebuilt").
    """
    if rebuild_from not in ("new", "all"):
        raise ConfigError(f"rebuild_from must be 'new' or 'all', got {rebuild_from!r}")
    root = Path(map_dir)
    try:
        return register_images(root, images, config), "registered"
    except MapNeedsRebuild as e:
        logger.warning("%s; rebuilding", e)
    cur = mapstore.resolve(root)
    config = config or MapConfig()
    if config.intrinsics is None:
        config = _with_intrinsics(config, load_config_intrinsics(mapstore.read_manifest(cur)))
    src = root / "staging" / f"rebuild-src-{time.time_ns()}"
    try:
        for p in images:
            mapstore.link_or_copy(Path(p), src / Path(p).name)
        if rebuild_from == "all":
            for p in (cur / "images").iterdir():
                if not (src / p.name).exists():
                    mapstore.link_or_copy(p, src / p.name)
        return build_map(src, root, config), "rebuilt"
    finally:
        shutil.rmtree(src, ignore_errors=True)


def _with_intrinsics(config: MapConfig, K: Intrinsics | None) -> MapConfig:
    from dataclasses import replace

    return replace(config, intrinsics=K)


__all__ = [
    "FLIGHT_RECORDS",
    "INDEX_FILE",
    "MAP_PRESETS",
    "RETRIEVAL_FILE",
    "MapCamera",
    "MapConfig",
    "MapNeedsRebuild",
    "MapQualityError",
    "QualityGate",
    "build_map",
    "capture_positions",
    "check_quality",
    "colmap_defaults",
    "exif_focal_px",
    "load_config_intrinsics",
    "map_camera",
    "map_cameras",
    "quality",
    "register_images",
    "register_or_rebuild",
    "write_index",
]
