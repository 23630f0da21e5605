"""``campus``: 50 m (north) × 40 m (east) of a university campus, like the paper's outdoor scenes.

Buildings: ``hall_a`` (three storeys, brick above concrete, its sunlit south façade with the main
entrance faces the site), ``lab_b`` (two storeys, rendered, east façade on a service road),
``tower_c`` (four storeys, brick over concrete, north and west façades in shade at noon) and a
small ``kiosk``. Ground: a service road with parked cars, a central lawn split by a paved path,
plazas with a sculpture, a campus map board, trees, benches, bins, bike racks and street lamps.
Home (0, 0, 0) is the centre of the lawn path.
"""

from __future__ import annotations

import numpy as np

from rephoto.sim.scene import Material, Site, box, cylinder, merge
from rephoto.sim.sites import props
from rephoto.sim.sites.props import UP, E, N, SiteBuilder

HX, HY = 25.0, 20.0  # half extents of the site (north, east)


def _ground(b: SiteBuilder) -> None:
    # a far, coarse base under everything (also the horizon beyond the site)
    b.add_face(
        "ground_base",
        (0.0, 0.0, 0.003),
        E,
        N,
        (160.0, 160.0),
        Material("grass", tile_m=4.0, tint=(0.9, 0.95, 0.9)),
        cast_shadow=False,
    )
    regions = (  # prefix, x0, x1, y0, y1, family, tile (m), texture size
        ("road", -HX, 12.0, -12.0, -6.0, "asphalt", 6.2, 512),
        ("plaza_n", 8.0, 12.0, -12.0, 20.0, "paving", 4.0, 512),
        ("lawn_w", -8.0, 8.0, -6.0, -1.0, "grass", 5.0, 512),
        ("path", -8.0, 8.0, -1.0, 1.0, "paving", 4.0, 256),
        ("lawn_e", -8.0, 8.0, 1.0, 6.0, "grass", 5.0, 512),
        ("plaza_s", -HX, -8.0, -6.0, 6.0, "paving", 6.0, 512),
        ("plaza_e", -HX, 8.0, 6.0, HY, "concrete", 7.0, 256),
        ("verge_w", -HX, 12.0, -HY, -12.0, "gravel", 7.5, 256),
        ("lawn_ne", 12.0, HX, 8.0, HY, "grass", 6.5, 256),
    )
    for prefix, x0, x1, y0, y1, family, tile, size in regions:
        b.ground(prefix, x0, x1, y0, y1, family, tile=tile, size=size)
    kerb = Material("concrete:301", tile_m=2.0, tint=(1.15, 1.15, 1.12))
    kerbs = [
        box("k1", (-6.5, -6.0, -0.06), (37.0, 0.15, 0.12), kerb),
        box("k2", (-6.5, -12.0, -0.06), (37.0, 0.15, 0.12), kerb),
        box("k3", (0.0, -6.0 + 0.0, -0.06), (0.15, 0.15, 0.12), kerb),
    ]
    for x in (-8.0, 8.0):
        kerbs.append(box(f"kl{x}", (x, 0.0, -0.05), (0.12, 12.0, 0.1), kerb))
    b.add(merge("kerbs", kerbs))
    for k, x in enumerate(np.arange(-22.0, 10.0, 4.0)):  # centre line dashes
        b.add_face(
            f"road_dash_{k + 1}",
            (x, -9.0, -0.004),
            E,
            N,
            (0.12, 2.0),
            Material(f"paint:{330 + k % 3}", tile_m=1.0),
            cast_shadow=False,
        )
    for k, x in enumerate(np.arange(-14.0, 4.0, 2.7)):  # parking bays on the west side of the road
        b.add_face(
            f"bay_line_{k + 1}",
            (x, -10.8, -0.004),
            E,
            N,
            (2.4, 0.1),
            Material(f"paint:{333 + k % 3}", tile_m=1.0),
            cast_shadow=False,
        )
    b.manholes([(-18.0, -9.0), (2.0, -8.2), (-16.0, 2.0)])


def _hall_a(b: SiteBuilder) -> None:
    """Three storeys over x∈[12, 22], y∈[-18, 8]; south façade at x = 12 faces -N (the site)."""
    x0, H = 12.0, 11.0
    props.building(b, "hall_a", x0, 22.0, -18.0, 8.0, H, body=Material("concrete:302@256", tile_m=6.0))
    start = (x0 - 0.01, -18.0, 0.0)
    b.wall("hall_a_facade_g", start, E, UP, 26.0, 3.6, "concrete", panel_m=4.4, size=512)
    b.wall("hall_a_facade_1", start, E, UP, 26.0, 3.7, "bricks", panel_m=4.4, size=512, z_offset=3.6)
    b.wall("hall_a_facade_2", start, E, UP, 26.0, 3.7, "bricks", panel_m=4.4, size=512, z_offset=7.3)
    south = -N
    props.windows(b, "hall_a_win_g", (x0, -18.0, 0.0), E, south, 26.0, -1.8, (1.8, 1.6), 3.0, skip=(4, 5))
    props.windows(b, "hall_a_win_1", (x0, -18.0, 0.0), E, south, 26.0, -5.4, (1.6, 1.6), 3.0, movable_every=3)
    props.windows(b, "hall_a_win_2", (x0, -18.0, 0.0), E, south, 26.0, -9.1, (1.6, 1.6), 3.0)
    b.decal("door_main", (x0 - 0.04, -4.0, -1.35), south, (2.4, 2.7), b.mat("door"), surface=True)
    canopy = Material("metal:303", tile_m=2.0, tint=(0.55, 0.55, 0.6))
    b.add(box("hall_a_canopy", (x0 - 1.0, -4.0, -3.0), (2.0, 4.0, 0.15), canopy))
    for y in (-5.8, -2.2):
        b.add(props.post(f"hall_a_column_{y:+.0f}", x0 - 1.8, y, 3.0, 0.1, canopy))
    b.decal("sign_hall_a", (x0 - 0.02, -4.0, -3.5), south, (3.0, 0.6), Material(b.tex("sign"), emissive=0.3))
    for k, y in enumerate((-15.0, 6.0)):
        props.drainpipe(b, f"hall_a_drainpipe_{k + 1}", x0 - 0.1, y, H)
    for k, y in enumerate((-10.0, 2.5)):
        props.floodlight(b, f"hall_a_flood_{k + 1}", (x0, y, -4.2), south)
    b.decal("poster_hall_a", (x0 - 0.02, 0.2, -1.6), south, (0.8, 1.1), b.mat("poster"), surface=True, movable=True)
    b.add(props.block("hall_a_roof_hvac", 17.0, -8.0, (3.0, 4.0, 1.6), b.mat("metal", 1.5), z0=-H))


def _lab_b(b: SiteBuilder) -> None:
    """Two storeys over x∈[-14, 8], y∈[-20, -12]; east façade at y = -12 faces +E (the road)."""
    y0, H = -12.0, 7.2
    props.building(b, "lab_b", -14.0, 8.0, -20.0, y0, H, body=Material("concrete:304@256", tile_m=6.0))
    start = (-14.0, y0 + 0.01, 0.0)
    b.wall("lab_b_facade_g", start, N, UP, 22.0, 3.6, "plaster", panel_m=4.4, size=256, tint=(0.9, 0.92, 1.0))
    b.wall(
        "lab_b_facade_1",
        start,
        N,
        UP,
        22.0,
        3.6,
        "plaster",
        panel_m=4.4,
        size=256,
        z_offset=3.6,
        tint=(1.0, 0.88, 0.75),
    )
    east = E
    props.windows(b, "lab_b_win_g", (-14.0, y0, 0.0), N, east, 22.0, -1.8, (1.6, 1.3), 2.75, skip=(5,))
    props.windows(b, "lab_b_win_1", (-14.0, y0, 0.0), N, east, 22.0, -5.4, (1.6, 1.3), 2.75, movable_every=3)
    b.decal("door_lab", (1.2, y0 + 0.03, -1.1), east, (1.2, 2.2), b.mat("door"), surface=True)
    b.decal("sign_lab", (1.2, y0 + 0.02, -2.7), east, (1.4, 0.5), b.mat("sign"))
    b.add(
        box(
            "gutter_lab_b",
            (-3.0, y0 + 0.12, -H + 0.1),
            (22.0, 0.2, 0.15),
            Material("metal:305", tile_m=2.0, tint=(0.5, 0.5, 0.52)),
        )
    )
    for k, x in enumerate((-13.0, -3.0, 7.0)):
        props.drainpipe(b, f"lab_b_drainpipe_{k + 1}", x, y0 + 0.1, H)
    props.floodlight(b, "lab_b_flood_1", (-6.0, y0, -4.0), east)
    front = props.cabinet(b, "lab_b_meter", (4.0, y0 + 0.25, 0.0), east, size=(0.8, 0.4, 1.4))
    del front


def _tower_c(b: SiteBuilder) -> None:
    """Four storeys (concrete ground floor, brick above) over x∈[-22, -10], y∈[6, 18]: north façade
    (x = -10) and west façade (y = 6), both in shade at noon."""
    x1, y0, H = -10.0, 6.0, 15.0
    props.building(b, "tower_c", -22.0, x1, y0, 18.0, H, body=Material("concrete:306@256", tile_m=6.0))
    for k in range(4):
        z = 3.75 * k
        family = "concrete" if k == 0 else "bricks"
        b.wall(
            f"tower_c_north_{k}",
            (x1 + 0.01, 18.0, 0.0),
            -E,
            UP,
            12.0,
            3.75,
            family,
            panel_m=4.0,
            size=512 if k == 2 else 256,
            z_offset=z,
        )
        b.wall(f"tower_c_west_{k}", (x1, y0 - 0.01, 0.0), -N, UP, 12.0, 3.75, family, panel_m=4.0, size=256, z_offset=z)
        zc = -(z + 2.0)
        props.windows(
            b, f"tower_c_nwin_{k}", (x1, 18.0, 0.0), -E, N, 12.0, zc, (2.2, 1.8), 3.0, skip=(1, 2) if k == 0 else ()
        )
        props.windows(b, f"tower_c_wwin_{k}", (x1, y0, 0.0), -N, -E, 12.0, zc, (2.2, 1.8), 3.0)
    b.decal("door_tower", (x1 + 0.04, 12.0, -1.2), N, (2.0, 2.4), b.mat("door"), surface=True)
    b.decal("sign_tower", (x1 + 0.02, 12.0, -2.8), N, (1.6, 0.5), b.mat("sign"))
    props.drainpipe(b, "tower_c_drainpipe", x1 + 0.1, 7.0, H)
    for k, (y, z0) in enumerate(((10.5, -7.7), (13.5, -7.7), (7.5, -11.45))):  # AC units under the windows
        b.add(
            props.block(f"tower_c_ac_{k + 1}", x1 + 0.35, y, (0.6, 0.9, 0.7), b.mat("steel", 1.0), z0=z0),
            movable=k == 1,
        )
        b.decal(
            f"tower_c_ac_grille_{k + 1}", (x1 + 0.66, y, z0 - 0.35), N, (0.6, 0.5), Material("deck:321", tile_m=0.5)
        )
    b.add(
        cylinder(
            "tower_c_cable",
            (x1 + 0.05, 9.2, -1.0),
            (x1 + 0.05, 9.2, -13.0),
            0.03,
            Material("metal:322", tile_m=1.0),
            segments=8,
        )
    )
    for k, z in enumerate((-4.7, -8.45, -12.2)):
        b.decal(
            f"tower_c_vent_{k + 1}",
            (x1 + 0.02, 16.6, z),
            N,
            (0.5, 0.5),
            Material("deck:323", tile_m=0.4, tint=(0.7, 0.7, 0.7)),
            fit=False,
        )
    b.decal("tower_c_banner", (x1 + 0.02, 12.0, -6.2), N, (1.2, 0.4), b.mat("sign"))


def _kiosk(b: SiteBuilder) -> None:
    """A timber kiosk over x∈[0, 4], y∈[10, 15]; its door and menu face south (the lawn)."""
    x0, x1, y0, y1, H = 0.0, 4.0, 10.0, 15.0, 3.2
    props.building(b, "kiosk", x0, x1, y0, y1, H, body=Material(b.tex("wood"), tile_m=2.5), parapet=0.3)
    b.decal("door_kiosk", (x0 - 0.02, 11.2, -1.05), -N, (1.0, 2.1), b.mat("door"), surface=True)
    b.decal("kiosk_menu", (x0 - 0.02, 12.6, -1.5), -N, (0.9, 1.1), b.mat("notice"), surface=True)
    b.decal("kiosk_poster", (x0 - 0.02, 13.9, -1.5), -N, (0.7, 0.9), b.mat("poster"), movable=True)
    b.decal("kiosk_sign", (x0 - 0.02, 12.5, -2.65), -N, (3.0, 0.6), Material(b.tex("sign"), emissive=0.4))
    b.decal("kiosk_window", (2.0, y0 - 0.02, -1.6), -E, (2.5, 1.2), b.mat("window", size=256))
    b.decal("kiosk_window_2", (2.0, y1 + 0.02, -1.6), E, (2.5, 1.2), b.mat("window", size=256))
    b.add(
        box(
            "kiosk_awning",
            (x0 - 0.6, 12.5, -2.25),
            (1.2, 4.6, 0.08),
            Material("hazard:320", tile_m=1.0, tint=(1.0, 0.5, 0.5)),
        )
    )
    b.lamp("kiosk_lamp", (x0 - 0.3, 12.5, -3.0), size=(0.2, 0.6, 0.08), intensity=0.6, radius_m=2.0)


def _furniture(b: SiteBuilder) -> None:
    # sculpture on the south plaza: a plinth and a weathered bronze/steel form
    b.add(props.block("statue_plinth", -14.0, -1.0, (1.4, 1.4, 1.0), Material(b.tex("concrete", 256), tile_m=1.4)))
    bronze = Material(b.tex("rust"), tile_m=1.0, tint=(0.9, 1.0, 0.9), specular=0.3)
    form = [
        cylinder("s1", (-14.0, -1.0, -1.0), (-14.2, -0.8, -2.6), 0.25, bronze, segments=16),
        box("s2", (-14.1, -0.9, -2.9), (0.9, 0.3, 0.6), bronze, yaw=0.6),
        cylinder("s3", (-14.0, -1.3, -2.6), (-13.6, -1.6, -3.2), 0.12, bronze, segments=12),
    ]
    b.add(merge("statue", form))
    b.decal("statue_plaque", (-14.0 + 0.71, -1.0, -0.6), N, (0.5, 0.3), b.mat("sign", 128), surface=True)
    # campus map board at the east end of the path
    b.add(props.post("map_post_1", 9.0, -0.4, 2.2, 0.05, Material("metal:310", tile_m=1.0)))
    b.add(props.post("map_post_2", 9.0, 1.4, 2.2, 0.05, Material("metal:310", tile_m=1.0)))
    b.add(box("map_board", (9.05, 0.5, -1.5), (0.08, 2.0, 1.3), Material("metal:311", tile_m=2.0)))
    b.decal("map_face", (9.0, 0.5, -1.5), -N, (1.9, 1.2), b.mat("notice"), surface=True)
    # benches, bins, bike racks, planters, cones, cars
    for k, (x, y, yaw) in enumerate(((-4.0, 1.6, np.pi / 2), (3.0, 1.6, np.pi / 2), (-11.0, 3.5, 0.0))):
        props.bench(b, f"bench_{k + 1}", x, y, yaw=yaw)
    bin_mat = Material(b.tex("steel"), tile_m=1.0, tint=(0.4, 0.5, 0.4))
    for k, (x, y) in enumerate(((-6.0, 1.5), (5.0, 1.5), (10.0, -5.0))):
        b.add(props.post(f"bin_{k + 1}", x, y, 0.9, 0.25, bin_mat, segments=14), movable=True)
    rack = Material("metal:312", tile_m=1.0, tint=(0.7, 0.7, 0.7))
    hoops = [
        cylinder(f"h{k}", (6.2, y, 0.0), (6.2, y, -0.8), 0.03, rack, segments=8)
        for k, y in enumerate(np.arange(10.4, 14.5, 0.8))
    ]
    b.add(merge("bike_rack", hoops), movable=True)
    for k, y in enumerate((10.8, 12.4)):
        b.add(
            box(f"bike_{k + 1}", (6.2, y, -0.55), (1.7, 0.06, 0.9), b.mat("steel", 1.0, tint=(1.3, 0.4, 0.4))),
            movable=True,
        )
    for k, (x, y) in enumerate(((10.5, -10.0), (10.5, 14.0))):
        b.add(props.block(f"planter_{k + 1}", x, y, (1.2, 1.2, 0.6), b.mat("concrete", 1.2, size=256)), movable=True)
        b.add(props.block(f"planter_{k + 1}_shrub", x, y, (1.0, 1.0, 0.6), b.mat("foliage", 1.0, size=256), z0=-0.6))
    props.car(b, "car_1", -10.0, -10.8, yaw=0.0, color=(0.7, 0.1, 0.1))
    props.car(b, "car_2", 1.0, -10.8, yaw=0.02, color=(0.2, 0.2, 0.22))
    props.car(b, "car_3", -19.0, -7.2, yaw=np.pi, color=(0.8, 0.8, 0.78))
    props.cone(b, "cone_1", -15.0, -6.6)
    # trees and lamps
    for k, (x, y) in enumerate(((-6.0, -4.0), (5.5, 4.2), (-20.0, 4.0), (-4.0, 16.5), (18.0, 14.0), (6.0, -4.5))):
        props.tree(b, f"tree_{k + 1}", x, y, height=6.0 + (k % 3), crown_r=1.8 + 0.3 * (k % 2), movable=k == 1)
    for k, x in enumerate((-6.5, 0.5, 6.5)):
        props.street_lamp(b, f"path_lamp_{k + 1}", x, 1.3, height=4.0, arm_dir=(0.0, -1.0))
    for k, x in enumerate((-20.0, -6.0, 6.0)):
        props.street_lamp(b, f"road_lamp_{k + 1}", x, -5.6, height=6.0, arm_dir=(0.0, -1.0))


def build() -> Site:
    b = SiteBuilder("campus", seed=3)
    _ground(b)
    _hall_a(b)
    _lab_b(b)
    _tower_c(b)
    _kiosk(b)
    _furniture(b)

    b.view("door_main", "hall A main entrance under its canopy", (6.8, -4.0, -2.2), (12.0, -4.0, -1.8))
    b.view("facade_1", "hall A brick façade, first and second floor windows", (6.5, 0.0, -7.5), (12.0, 0.0, -7.3))
    b.view(
        "roof_edge_1", "hall A roof edge, parapet and second-floor windows", (7.2, -12.0, -9.8), (12.0, -12.0, -10.4)
    )
    b.view("facade_2", "tower C north façade, third storey with AC units", (-5.4, 12.0, -9.3), (-10.0, 12.0, -9.3))
    b.view("statue", "sculpture on the south plaza", (-10.6, 1.4, -2.6), (-14.0, -1.0, -1.8))
    b.view("sign_1", "campus map board at the end of the path", (5.6, 0.5, -1.8), (9.0, 0.5, -1.5))
    b.view("kiosk_door", "kiosk door and menu board", (-3.8, 11.9, -1.8), (0.0, 11.9, -1.4))
    b.view("manhole_1", "manhole cover in the service road", (-20.8, -9.0, -4.2), (-18.0, -9.0, 0.0))

    return b.build(
        "campus 50 m × 40 m: three buildings and a kiosk around a lawn, road, plazas, sculpture, trees",
        bounds_min=(-HX, -HY, -20.0),
        bounds_max=(HX, HY, 0.0),
        indoor=False,
        geo_origin=(47.376887, 8.541694, 408.0),
    )
