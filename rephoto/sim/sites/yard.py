"""``yard``: an outdoor strip 45 m (east-west) × 10 m along a two-storey building's south façade.

Laid out below along x with the façade at y = +5 facing -y, then turned by -90° so that the façade
stands on the north side facing south (sunlit at noon). The façade has brickwork below and
rendered walls above, windows, two steel doors, a loading bay roller door, drainpipes, signs, a
meter cabinet, floodlights and AC units. The yard is asphalt with a paved strip along the façade,
parking bays, manholes; a hedge with trees and street lamps bounds it on the south (the west
before the turn). Home (0, 0, 0) is the strip's centre.
"""

from __future__ import annotations

import numpy as np

from rephoto.sim.scene import Material, Site, box
from rephoto.sim.sites import props
from rephoto.sim.sites.props import UP, E, N, SiteBuilder

LENGTH_M, WIDTH_M = 45.0, 10.0
FACADE_Y = 5.0
STOREY_M = 3.6
ROOF_M = 8.2


def build() -> Site:
    b = SiteBuilder("yard", seed=2)
    hx, fy = LENGTH_M / 2 + 1.5, FACADE_Y

    # ---- ground: asphalt yard, paved strip along the façade, gravel strip by the hedge
    b.ground("asphalt", -hx, hx, -4.5, 3.5, "asphalt", tile=4.0, size=512)
    b.ground("paving", -hx, hx, 3.5, fy, "paving", tile=4.0, size=256)
    b.ground("gravel", -hx, hx, -6.5, -4.5, "gravel", tile=4.0, size=256)
    kerb = Material("concrete:201", tile_m=2.0, tint=(1.15, 1.15, 1.15))
    b.add(box("kerb", (0.0, 3.5, -0.06), (2 * hx, 0.15, 0.12), kerb))
    for k, x in enumerate(np.arange(11.0, 22.0, 2.6)):  # parking bays (white lines)
        b.add_face(
            f"bay_line_{k + 1}",
            (x, -1.0, -0.004),
            E,
            N,
            (5.0, 0.12),
            Material(b.tex("paint"), tile_m=1.0),
            cast_shadow=False,
        )
    b.add_face(
        "line_edge",
        (0.0, 1.8, -0.004),
        E,
        N,
        (0.12, 2 * hx - 2),
        Material(b.tex("paint"), tile_m=1.0),
        cast_shadow=False,
    )
    b.manholes([(-16.0, 0.5), (-3.0, -2.0), (9.0, 1.0)])

    # ---- the building: body, roof, façade bands cut into panels (each its own texture)
    props.building(
        b, "building", -hx - 1.0, hx + 1.0, fy, fy + 12.0, ROOF_M, body=Material("concrete:202@256", tile_m=6.0)
    )
    start = (hx + 1.0, fy - 0.01, 0.0)
    b.wall("facade_lower", start, -N, UP, 2 * hx + 2.0, STOREY_M, "bricks", panel_m=4.0, size=512)
    b.wall(
        "facade_upper",
        start,
        -N,
        UP,
        2 * hx + 2.0,
        ROOF_M - STOREY_M,
        "plaster",
        panel_m=4.6,
        size=512,
        z_offset=STOREY_M,
        tint=(0.95, 0.9, 0.8),
    )
    band = Material("concrete:203", tile_m=3.0, tint=(1.1, 1.1, 1.1))
    b.add(box("string_course", (0.0, fy - 0.06, -STOREY_M), (2 * hx + 2.0, 0.12, 0.2), band))

    # ---- façade details (x runs north; the façade faces -E)
    west = -E
    props.windows(
        b, "window_upper", (hx + 1.0, fy, 0.0), -N, west, 2 * hx + 2.0, -5.9, (1.5, 1.5), 3.2, movable_every=4
    )
    props.windows(
        b,
        "window_lower",
        (hx + 1.0, fy, 0.0),
        -N,
        west,
        2 * hx + 2.0,
        -1.7,
        (1.3, 1.2),
        3.2,
        skip=(1, 3, 5, 7, 8, 9, 10, 11),
    )
    b.decal("door_1", (-12.0, fy - 0.03, -1.1), west, (1.1, 2.2), b.mat("door"), surface=True)
    b.decal("door_2", (8.0, fy - 0.03, -1.1), west, (1.1, 2.2), b.mat("door"), surface=True)
    canopy = Material("metal:204", tile_m=2.0, tint=(0.6, 0.6, 0.62))
    b.add(box("canopy_door_2", (8.0, fy - 0.6, -2.6), (1.8, 1.2, 0.1), canopy))
    b.decal(
        "roller_door",
        (-2.0, fy - 0.04, -2.0),
        west,
        (4.0, 4.0),
        Material(b.tex("deck"), tile_m=4.0),
        fit=False,
        surface=True,
    )
    b.add(box("roller_door_head", (-2.0, fy - 0.2, -4.2), (4.4, 0.4, 0.4), canopy))
    for k, x in enumerate((-4.2, 0.2)):
        b.add(props.post(f"bollard_{k + 1}", x, fy - 0.5, 1.0, 0.1, Material("hazard:205", tile_m=0.4)))
    b.decal("sign_loading", (-2.0, fy - 0.02, -4.9), west, (2.2, 0.6), b.mat("sign"))
    b.decal("sign_company", (8.0, fy - 0.02, -3.1), west, (2.4, 0.5), Material(b.tex("sign"), emissive=0.3))
    b.decal("sign_no_parking", (-7.0, fy - 0.02, -1.6), west, (0.5, 0.5), b.mat("sign"))
    b.decal("poster_yard", (-9.0, fy - 0.02, -1.6), west, (0.7, 0.95), b.mat("poster"), surface=True, movable=True)
    for k, x in enumerate((-20.5, -6.3, 4.0, 19.5)):
        props.drainpipe(b, f"drainpipe_{k + 1}", x, fy - 0.1, ROOF_M)
    front = props.cabinet(b, "meter", (14.0, fy - 0.25, 0.0), west, size=(0.9, 0.4, 1.6))
    del front
    props.gauge(b, "gauge_meter", (13.3, fy - 0.15, -1.5), west, radius=0.1)
    props.junction_box(b, "jbox_1", (15.2, fy, -2.2), west)
    for k, x in enumerate((18.0, 20.2)):
        b.add(
            props.block(f"ac_unit_{k + 1}", x, fy - 0.45, (1.0, 0.8, 0.9), b.mat("steel", 1.0, tint=(1.2, 1.2, 1.2))),
            movable=k == 1,
        )
        b.decal(
            f"ac_grille_{k + 1}",
            (x, fy - 0.86, -0.5),
            west,
            (0.7, 0.7),
            Material("deck:206", tile_m=0.7, tint=(0.6, 0.6, 0.6)),
        )
    b.add(
        props.block("ac_upper", -15.0, fy - 0.35, (0.9, 0.6, 0.7), b.mat("steel", 1.0, tint=(1.2, 1.2, 1.2)), z0=-4.4),
        movable=True,
    )
    for k, x in enumerate((-15.0, -2.0, 10.5)):
        props.floodlight(b, f"floodlight_{k + 1}", (x, fy, -5.0 if k != 1 else -5.6), west)
    b.add(
        box(
            "gutter",
            (0.0, fy - 0.12, -ROOF_M + 0.1),
            (2 * hx + 2.0, 0.2, 0.15),
            Material("metal:207", tile_m=2.0, tint=(0.5, 0.5, 0.52)),
        )
    )
    b.add(props.block("roof_hvac", 2.0, fy + 3.0, (3.0, 2.0, 1.4), b.mat("metal", 1.5), z0=-ROOF_M))
    b.add(props.post("roof_vent", -8.0, fy + 2.0, 1.2, 0.25, b.mat("metal", 1.0), z0=-ROOF_M))

    # ---- yard furniture and vehicles
    props.dumpster(b, "dumpster_1", -19.0, 3.6)
    for k, (x, y) in enumerate(((-5.6, 3.9), (-5.5, 2.8))):
        props.pallet(b, f"pallet_{k + 1}", x, y, yaw=0.2 * k)
    props.crate(b, "crate_1", -5.6, 3.9, (1.0, 0.7, 0.7), z0=-0.14)
    props.barrel(b, "barrel_1", 1.8, 4.2, color=(0.4, 0.6, 1.4))
    props.barrel(b, "barrel_2", 2.5, 4.3, color=(0.5, 0.5, 0.5))
    props.car(b, "car_1", 13.6, -1.0, yaw=np.pi / 2 + 0.05, color=(0.15, 0.25, 0.6))
    props.car(b, "car_2", 18.8, -1.1, yaw=np.pi / 2 - 0.03, color=(0.75, 0.75, 0.72))
    props.cone(b, "cone_1", -1.0, 1.0)
    props.cone(b, "cone_2", -3.2, 1.2)
    props.bench(b, "bench_1", -9.0, -3.6, yaw=0.0)
    b.add(props.post("hydrant_1", 6.0, 3.2, 0.8, 0.12, b.mat("steel", 0.5, tint=(1.5, 0.3, 0.25)), segments=12))

    # ---- hedge, trees and street lamps on the west side
    props.hedge(b, "hedge", -hx, hx, -5.9, height=2.2)
    for k, x in enumerate((-20.0, -8.5, 3.0, 16.0)):
        props.tree(b, f"tree_{k + 1}", x, -7.5, height=7.0 + (k % 2), crown_r=2.2)
    for k, x in enumerate((-14.0, 0.0, 14.0)):
        props.street_lamp(b, f"street_lamp_{k + 1}", x, -4.9, height=5.5, arm_dir=(0.0, 1.0))

    # ---- inspection viewpoints
    b.view("door_1", "steel door 1 in the façade", (-12.0, 1.6, -1.8), (-12.0, fy, -1.2))
    b.view("door_2", "steel door 2 under its canopy, company sign", (8.0, 1.4, -2.0), (8.0, fy, -1.6))
    b.view("facade_1", "upper-storey windows and render, south part", (-8.5, 0.0, -6.0), (-8.5, fy, -6.0))
    b.view("facade_2", "loading bay roller door and sign", (-2.0, -0.8, -3.2), (-2.0, fy, -2.6))
    b.view("facade_3", "floodlight and windows, north part", (10.5, 1.0, -5.2), (10.5, fy, -5.4))
    b.view("meter_1", "electric meter cabinet and gauge", (13.8, 2.6, -1.5), (13.8, fy - 0.3, -1.1))
    b.view("roof_edge", "gutter, parapet and roof edge", (0.5, 1.2, -9.8), (0.5, fy, -8.0))
    b.view("ac_unit_1", "AC units and drainpipe at the north end", (19.0, 1.2, -2.2), (19.0, fy - 0.4, -0.9))

    return b.build(
        "yard strip 45 m × 10 m along a two-storey façade: doors, loading bay, windows, meter, AC units",
        bounds_min=(-LENGTH_M / 2, -WIDTH_M / 2, -15.0),
        bounds_max=(LENGTH_M / 2, WIDTH_M / 2 - 0.4, 0.0),
        indoor=False,
        geo_origin=(51.339695, 12.373075, 113.0),
        yaw=-np.pi / 2,  # laid out along x above, then turned so the strip runs east-west and the façade faces south
    )
