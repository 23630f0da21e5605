# The indoor demo patrol: three targets photographed at noon, re-captured at dusk after two changes.
schema_version: 1
name: demo-indoor
site: {kind: sim, name: indoor}
link:
  mavlink: udpout:127.0.0.1:14550
targets:
  - id: gauge_1
    name: Pressure gauge on the pump skid
    viewpoint: gauge_1
  - id: gauge_2
    name: Gauge on the pipe run
    viewpoint: gauge_2
  - id: valve_1
    name: Isolation valve and workbench
    viewpoint: valve_1
    change_sensitivity: 0.6
sim:
  target_lighting: noon
  lighting: dusk
  changes:
    - damage:wall_east_lower_1:graffiti
    - remove:workbench
safety:
  max_speed_m_s: 1.0
  max_altitude_m: 4.5
  link_loss_action: RTL
  battery_floor_pct: 25
