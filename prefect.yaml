# Prefect deployments of the rephoto flows (`make serve` deploys them and starts a local worker).
# Flow runs execute in the repository folder ($REPHOTO_REPO, set by `make serve`) on the process work
# pool `rephoto-local`: one work queue per drone, so two patrols never share a drone (see docs/DEPLOY.md).
name: rephoto
prefect-version: 3.9.4

build: null
push: null
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $REPHOTO_REPO }}"

deployments:
  # daily patrols of the demo missions on the simulator
  - name: demo-indoor
    entrypoint: flows/patrol.py:patrol
    parameters: {mission: missions/demo-indoor.yaml}
    tags: [patrol, sim, indoor]
    work_pool: {name: rephoto-local, work_queue_name: drone-sim-indoor}
    concurrency_limit: 1
    schedules:
      - {cron: "0 6 * * *", timezone: UTC, active: true}
  - name: demo-yard
    entrypoint: flows/patrol.py:patrol
    parameters: {mission: missions/demo-yard.yaml}
    tags: [patrol, sim, yard]
    work_pool: {name: rephoto-local, work_queue_name: drone-sim-yard}
    concurrency_limit: 1
    schedules:
      - {cron: "30 6 * * *", timezone: UTC, active: true}
  - name: demo-campus
    entrypoint: flows/patrol.py:patrol
    parameters: {mission: missions/demo-campus.yaml}
    tags: [patrol, sim, campus]
    work_pool: {name: rephoto-local, work_queue_name: drone-sim-campus}
    concurrency_limit: 1
    schedules:
      - {cron: "0 7 * * *", timezone: UTC, active: true}
  # weekly map updates ahead of the patrols (skipped while the map is fresh)
  - name: demo-indoor
    entrypoint: flows/update_map.py:update_map
    parameters: {mission: missions/demo-indoor.yaml}
    tags: [map, sim, indoor]
    work_pool: {name: rephoto-local, work_queue_name: maps}
    schedules:
      - {cron: "0 2 * * 0", timezone: UTC, active: true}
  - name: demo-yard
    entrypoint: flows/update_map.py:update_map
    parameters: {mission: missions/demo-yard.yaml}
    tags: [map, sim, yard]
    work_pool: {name: rephoto-local, work_queue_name: maps}
    schedules:
      - {cron: "0 3 * * 0", timezone: UTC, active: true}
  - name: demo-campus
    entrypoint: flows/update_map.py:update_map
    parameters: {mission: missions/demo-campus.yaml}
    tags: [map, sim, campus]
    work_pool: {name: rephoto-local, work_queue_name: maps}
    schedules:
      - {cron: "0 4 * * 0", timezone: UTC, active: true}
  # the latest patrol's report, rebuilt on demand
  - name: latest
    entrypoint: flows/report.py:report
    parameters: {patrol_id: latest}
    tags: [report]
    work_pool: {name: rephoto-local, work_queue_name: reports}
  # an archived patrol analysed anew with other settings (run on demand), one task per target on Dask
  - name: reanalyse
    entrypoint: flows/reanalyse.py:reanalyse
    parameters: {patrol_id: latest, method: dis}
    tags: [reanalyse, dask]
    work_pool: {name: rephoto-local, work_queue_name: reports}
