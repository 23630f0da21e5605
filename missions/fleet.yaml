# The demo fleet (`make serve-fleet`): one dock per simulator site, each with its own simulated drone.
# A dock is a Prefect work pool with one worker (--limit 1); times are UTC.
schema_version: 1
name: demo-fleet
docks:
  - id: dock-indoor
    vehicle: sim
    patrols:
      - {mission: demo-indoor.yaml, cron: "0 6 * * *", map_cron: "0 2 * * 0"}
  - id: dock-yard
    vehicle: sim
    patrols:
      - {mission: demo-yard.yaml, cron: "30 6 * * *", map_cron: "0 3 * * 0"}
  - id: dock-campus
    vehicle: sim
    patrols:
      - {mission: demo-campus.yaml, cron: "0 7 * * *", map_cron: "0 4 * * 0"}
