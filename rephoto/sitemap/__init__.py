"""A mission's patrol map: survey -> SfM -> drone-frame calibration flight -> target photos registered.

One stage in the hloc sense: ``update_map(mission, root)`` writes one artifact (a map version under
``<root>/sites/<site>/map``), returns it as a ``SiteMap`` and skips the work when the current map is
fresh. Layout under the data root (``REPHOTO_DATA``, default ``data/``)::

    sites/<kind>-<site>/targets/<id>-<hash>.png   simulator target photos ("the earlier photo")
    sites/<kind>-<site>/map/                      mapstore root: CURRENT, versions/vNNNN/
    sites/<kind>-<site>/work/                     a build in progress (removed afterwards)
    sites/<kind>-<site>/health.json               what the last patrol measured (localized ratio)

A version is usable by a patrol when it holds ``calibration.json``, ``targets.json`` and
``sitemap.json`` (the hash of the inputs it was built from and where the calibration was flown).
A simulator build happens in a candidate map root beside ``map/`` and is adopted (atomic switch of
CURRENT) only after the survey, SfM, quality gate, target registration and calibration flight all
passed, so a failed build never replaces the last good map.

The map is stale when there is none, when its inputs (site, lighting of the target photos, survey,
features, the targets' viewpoints) changed, when it is older than ``map_policy.max_age_h`` or when
the last patrol localized fewer than ``map_policy.min_localized_ratio`` of the targets. New or changed
target photos alone are registered into the current version (no rebuild).

The site is reached only through its World (``rephoto.world``): the target photos, the site plan
(simulator: survey, calibration spot and transit are planned on it), and the vehicle for the survey
and the calibration flight. Real sites use the mission's map folder (``rephoto map build``, whole,
known or self-calibrated camera), register the target photos of any camera into it, and fly the
calibration where the drone hovers, behind the mission's limits, when it is missing or stale by
``map_policy`` (its age, or the last patrol's localized ratio).
"""

from __future__ import annotations

from rephoto.sitemap.build import (
    calibrate_map,
    target_photos,
    update_map,
)
from rephoto.sitemap.flight import (
    fly_calibration,
    plan_route,
)
from rephoto.sitemap.store import (
    ENV_DATA,
    HEALTH_FILE,
    SITEMAP_FILE,
    TARGETS_FILE,
    MapStatus,
    SiteMap,
    SiteMapConfig,
    TargetEntry,
    data_root,
    load_site_map,
    make_localizer,
    map_inputs,
    map_root,
    map_status,
    record_health,
    site_dir,
    survey_viewpoints,
)

__all__ = [
    "ENV_DATA",
    "HEALTH_FILE",
    "SITEMAP_FILE",
    "TARGETS_FILE",
    "MapStatus",
    "SiteMap",
    "SiteMapConfig",
    "TargetEntry",
    "calibrate_map",
    "data_root",
    "fly_calibration",
    "load_site_map",
    "make_localizer",
    "map_inputs",
    "map_root",
    "map_status",
    "plan_route",
    "record_health",
    "site_dir",
    "survey_viewpoints",
    "target_photos",
    "update_map",
]
