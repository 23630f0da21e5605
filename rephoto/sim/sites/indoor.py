"""``indoor``: a machine hall of 16 m (north) × 8 m (east) × 5 m, like the paper's indoor experiment.

Walls of painted block below and cast concrete above, pallet racking along the west wall, a pump
skid and an air receiver with gauges, a valve station on the east wall's pipe run, electrical
cabinets and a personnel door on the north wall, a roller door on the south wall, posters, signs,
ceiling lamps. The home point (0, 0, 0) is the hall's centre on the floor.
"""

from __future__ import annotations

from rephoto.sim.scene import Material, Site, box, cylinder, merge
from rephoto.sim.sites import props
from rephoto.sim.sites.props import UP, E, N, SiteBuilder

LENGTH_M, WIDTH_M, HEIGHT_M = 16.0, 8.0, 5.0


def build() -> Site:
    b = SiteBuilder("indoor", seed=1)
    hx, hy, H = LENGTH_M / 2, WIDTH_M / 2, HEIGHT_M

    # ---- shell: floor, ceiling, walls (lower painted band + upper concrete), one texture per panel
    b.ground("floor", -hx, hx, -hy, hy, "concrete", tile=4.0, size=512)
    ceiling = Material(b.tex("deck"), tile_m=4.0)
    b.add_face("ceiling", (0, 0, -H), E, -N, (2 * hy, 2 * hx), ceiling, cast_shadow=False)
    walls = {  # name: (start, along, paint of the lower band)
        "wall_north": ((hx, -hy, 0), E, (0.7, 0.85, 0.95)),
        "wall_south": ((-hx, hy, 0), -E, (0.7, 0.85, 0.95)),
        "wall_east": ((hx, hy, 0), -N, (0.75, 0.92, 0.8)),
        "wall_west": ((-hx, -hy, 0), N, (0.95, 0.9, 0.75)),
    }
    for name, (start, along, paint) in walls.items():
        length = 2 * hy if name in ("wall_north", "wall_south") else 2 * hx
        b.wall(f"{name}_lower", start, along, UP, length, 1.5, "plaster", size=512, tint=paint)
        b.wall(f"{name}_upper", start, along, UP, length, H - 1.5, "concrete", z_offset=1.5)
    skirting = Material("hazard:3", tile_m=0.5)
    b.decal("skirting_north", (hx - 0.01, 2.0, -0.1), -N, (3.6, 0.2), skirting, fit=False)

    # ---- north wall: personnel door, cabinets, notice board, exit sign
    b.decal("door_north", (hx - 0.03, -1.5, -1.05), -N, (1.0, 2.1), b.mat("door"), surface=True)
    b.add(
        box(
            "door_north_frame",
            (hx - 0.02, -1.5, -1.1),
            (0.04, 1.2, 2.2),
            Material("metal:11", tile_m=1.0, tint=(0.5, 0.5, 0.5)),
        )
    )
    props.cabinet(b, "cabinet_1", (hx - 0.3, 1.0, 0.0), -N, size=(1.0, 0.5, 2.0))
    props.cabinet(b, "cabinet_2", (hx - 0.3, 2.3, 0.0), -N, size=(1.2, 0.5, 1.8))
    for hidden in ("wall_north_lower_2", "wall_south_lower_1"):  # behind cabinets / the roller door
        del b.surfaces[hidden]
    b.decal("notice_north", (hx - 0.01, -3.0, -1.6), -N, (1.4, 1.0), b.mat("notice"))
    b.decal("sign_exit", (hx - 0.01, -1.5, -2.5), -N, (0.6, 0.3), Material("sign:6", emissive=0.5))
    b.decal("sign_cabinets", (hx - 0.01, 1.6, -2.6), -N, (0.8, 0.4), b.mat("sign"))

    # ---- south wall: roller door and a poster
    b.decal(
        "roller_door",
        (-hx + 0.05, 1.0, -1.75),
        N,
        (3.5, 3.5),
        Material(b.tex("deck"), tile_m=3.5),
        fit=False,
        surface=True,
    )
    b.add(box("roller_door_box", (-hx + 0.2, 1.0, -3.7), (0.4, 3.9, 0.4), Material("metal:12", tile_m=2.0)))
    b.decal("hazard_roller", (-hx + 0.02, 1.0, -3.58), N, (3.9, 0.15), Material("hazard:4", tile_m=0.6), fit=False)
    b.decal("poster_south", (-hx + 0.01, -2.2, -1.7), N, (0.7, 0.95), b.mat("poster"), surface=True)
    b.decal("sign_south", (-hx + 0.01, -1.0, -1.8), N, (0.5, 0.5), b.mat("sign"))

    # ---- east wall: overhead pipe run, valve station, posters
    steel = Material(b.tex("steel"), tile_m=1.0, tint=(0.9, 1.1, 0.9))
    red = Material(b.tex("steel"), tile_m=1.0, tint=(1.4, 0.5, 0.4))
    props.pipe(b, "pipe_upper", (hx - 0.3, hy - 0.3, -3.4), (-hx + 0.3, hy - 0.3, -3.4), 0.08, steel)
    props.pipe(b, "pipe_lower", (hx - 0.3, hy - 0.35, -3.0), (-hx + 0.3, hy - 0.35, -3.0), 0.06, red)
    brackets = [box(f"br{k}", (x, hy - 0.2, -3.2), (0.06, 0.4, 0.06), steel) for k, x in enumerate(range(-6, 8, 2))]
    b.add(merge("pipe_brackets", brackets))
    b.add(cylinder("pipe_drop", (2.0, hy - 0.35, -3.0), (2.0, hy - 0.35, -0.4), 0.06, red, segments=16))
    props.valve(b, "valve_1", (2.0, hy - 0.35, -1.5), -E)
    props.gauge(b, "gauge_3", (2.5, hy - 0.35 - 0.15, -1.9), -E, radius=0.12, stem_to=(2.0, hy - 0.35, -1.9))
    b.add(cylinder("gauge_3_tee", (2.0, hy - 0.35, -1.9), (2.5, hy - 0.35, -1.9), 0.02, steel, segments=8))
    b.decal("label_valve_1", (2.0, hy - 0.01, -2.4), -E, (0.5, 0.25), b.mat("sign"))
    b.decal("poster_east_1", (-3.0, hy - 0.01, -1.7), -E, (0.7, 0.95), b.mat("poster"), surface=True)
    b.decal("poster_east_2", (-5.2, hy - 0.01, -1.6), -E, (0.6, 0.8), b.mat("poster"), surface=True, movable=True)

    tray = Material(b.tex("steel"), tile_m=1.0, tint=(0.8, 0.8, 0.8))
    b.add(box("cable_tray_east", (0.0, hy - 0.25, -4.0), (15.2, 0.4, 0.08), tray))
    b.add(
        cylinder(
            "conduit_east",
            (-7.6, hy - 0.04, -2.6),
            (7.6, hy - 0.04, -2.6),
            0.02,
            Material("metal:43", tile_m=1.0),
            segments=8,
        )
    )
    for k, (x, z) in enumerate(((-6.5, -2.2), (-1.8, -2.2), (0.5, -1.4), (5.5, -2.2))):
        props.junction_box(b, f"jbox_east_{k + 1}", (x, hy, z), -E)
    for k, (y, z) in enumerate(((-3.5, -1.4), (3.2, -2.3))):
        props.junction_box(b, f"jbox_north_{k + 1}", (hx, y, z), -N)
    for k, x in enumerate((-6.0, -2.0, 2.0)):
        props.junction_box(b, f"jbox_west_{k + 1}", (x, -hy, -4.2), E, size=(0.4, 0.25, 0.1))
    b.add(
        cylinder(
            "conduit_west",
            (-7.6, -hy + 0.04, -4.5),
            (7.6, -hy + 0.04, -4.5),
            0.025,
            Material("metal:44", tile_m=1.0),
            segments=8,
        )
    )
    b.decal("clock_south", (-hx + 0.02, -3.0, -3.2), N, (0.4, 0.4), Material("gauge:77"))
    b.decal("notice_west", (3.0, -hy + 0.01, -1.7), E, (1.2, 0.9), b.mat("notice"))
    b.decal("poster_west", (5.0, -hy + 0.01, -1.7), E, (0.6, 0.8), b.mat("poster"), surface=True)

    # ---- pump skid with a discharge gauge
    b.add(
        props.block("pump_base", 4.1, 1.5, (2.2, 1.0, 0.25), Material(b.tex("steel"), tile_m=1.0, tint=(0.6, 0.6, 0.6)))
    )
    b.add(
        cylinder(
            "pump_motor",
            (3.2, 1.5, -0.65),
            (4.2, 1.5, -0.65),
            0.32,
            Material(b.tex("steel"), tile_m=1.0, tint=(0.5, 1.2, 0.6)),
            segments=24,
        )
    )
    b.add(
        cylinder(
            "pump_casing",
            (4.35, 1.5, -0.6),
            (4.95, 1.5, -0.6),
            0.36,
            Material(b.tex("steel"), tile_m=1.0, tint=(0.5, 0.7, 1.4)),
            segments=24,
        )
    )
    b.add(box("pump_guard", (4.27, 1.5, -0.62), (0.16, 0.4, 0.4), Material("hazard:5", tile_m=0.4)))
    b.add(cylinder("pump_discharge", (4.65, 1.5, -0.95), (4.65, 1.5, -2.0), 0.08, steel, segments=16))
    b.add(cylinder("pump_header", (4.65, 1.5, -2.0), (4.65, hy - 0.3, -2.0), 0.08, steel, segments=16))
    props.gauge(b, "gauge_1", (4.65, 1.5 - 0.2, -1.55), -E, stem_to=(4.65, 1.5, -1.55))
    b.decal("label_pump", (3.8, 1.5 - 0.33, -0.65), -E, (0.35, 0.18), b.mat("sign", 128))

    # ---- air receiver tank with gauge, north-east corner
    b.add(
        cylinder(
            "tank",
            (6.6, 2.8, -0.2),
            (6.6, 2.8, -2.4),
            0.55,
            Material(b.tex("steel"), tile_m=1.5, tint=(1.1, 1.1, 1.1)),
            segments=32,
        )
    )
    b.add(cylinder("tank_stand", (6.6, 2.8, 0.0), (6.6, 2.8, -0.2), 0.4, steel, segments=16))
    props.gauge(b, "gauge_2", (6.6 - 0.55 - 0.12, 2.8, -1.5), -N, radius=0.13, stem_to=(6.6 - 0.5, 2.8, -1.5))
    b.decal("sign_tank", (6.6 - 0.56, 2.8, -2.0), -N, (0.4, 0.3), b.mat("sign", 128))

    # ---- racking along the west wall, boxes, pallets and barrels
    tops = props.rack(b, "rack", -7.0, 0.2, -hy + 0.55, 0.9)
    for k, (x, y, z) in enumerate(tops):
        for j, dx in enumerate((-0.6, 0.35)):
            if (k + j) % 3 == 2:
                continue
            s = 0.45 + 0.12 * ((k * 7 + j * 3) % 4)
            props.crate(
                b,
                f"box_{k}_{j}",
                x + dx,
                y + 0.05 * (j - 0.5),
                (s, 0.7, s * 0.8),
                z0=z,
                yaw=0.1 * (j - 0.5),
                movable=(k + j) % 2 == 0,
            )
    props.pallet(b, "pallet_1", -4.5, 1.0)
    props.crate(b, "crate_1", -4.5, 1.0, (1.0, 0.7, 0.8), z0=-0.14)
    props.crate(b, "crate_2", -4.4, 0.95, (0.6, 0.5, 0.4), z0=-0.94, yaw=0.3)
    props.barrel(b, "barrel_1", -6.6, 3.2, color=(0.4, 0.6, 1.4))
    props.barrel(b, "barrel_2", -6.0, 3.35, color=(1.4, 0.5, 0.4))
    props.barrel(b, "barrel_3", -6.4, 2.6, color=(0.5, 0.5, 0.5))
    b.add(
        props.post(
            "extinguisher_1",
            -hx + 0.25,
            -1.0,
            0.6,
            0.09,
            Material(b.tex("steel"), tile_m=0.5, tint=(1.5, 0.3, 0.3)),
            z0=-0.7,
        ),
        movable=True,
    )
    props.cone(b, "cone_1", 0.5, -0.8)
    b.add(props.block("workbench", 0.0, 3.4, (2.0, 0.8, 0.9), Material(b.tex("wood"), tile_m=2.0)), movable=True)
    props.crate(b, "toolbox_1", -0.4, 3.4, (0.5, 0.3, 0.25), z0=-0.9)

    # ---- floor markings (walkway lines) and lamps
    for k, y in enumerate((-2.7, 0.2)):
        b.add_face(
            f"floor_line_{k + 1}",
            (-1.0, y, -0.003),
            E,
            N,
            (0.1, 13.0),
            Material(b.tex("paint"), tile_m=1.0),
            cast_shadow=False,
        )
    for i, x in enumerate((-4.0, 4.0)):  # four luminaires: each lit fixture costs render time
        for j, y in enumerate((-2.0, 2.0)):
            b.lamp(f"lamp_{i}{j}", (x, y, -H + 0.5), intensity=0.4, radius_m=4.0)

    # ---- inspection viewpoints
    b.view("gauge_1", "discharge pressure gauge on the pump skid", (4.65, -0.6, -1.6), (4.65, 1.3, -1.55))
    b.view("gauge_2", "air receiver pressure gauge", (3.9, 2.8, -1.5), (5.93, 2.8, -1.5))
    b.view("valve_1", "gate valve and gauge on the east pipe drop", (2.2, 1.0, -1.7), (2.2, hy - 0.35, -1.7))
    b.view("panel_1", "electrical cabinet front, north wall", (5.6, 1.0, -1.3), (hx - 0.05, 1.0, -1.1))
    b.view("door_north", "personnel door in the north wall", (4.5, -1.5, -1.6), (hx, -1.5, -1.2))
    b.view("poster_1", "safety poster on the east wall", (-3.0, 1.5, -1.7), (-3.0, hy, -1.7))
    b.view("shelf_1", "pallet racking bay, west wall", (-2.4, 0.4, -2.2), (-2.4, -hy + 0.5, -1.4))
    b.view("pipes_1", "overhead pipe run and brackets, east wall", (-1.0, 1.6, -2.4), (-1.0, hy - 0.3, -3.2))

    return b.build(
        "machine hall 16 m × 8 m × 5 m: racking, pump skid, air receiver, pipe run, cabinets, doors",
        bounds_min=(-hx + 0.4, -hy + 0.4, -H + 0.4),
        bounds_max=(hx - 0.4, hy - 0.4, 0.0),
        indoor=True,
        geo_origin=(48.137154, 11.576124, 519.0),  # a machine hall: its floor
    )
