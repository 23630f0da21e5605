# Campus round at night against daytime targets.
schema_version: 1
name: demo-campus
site: {kind: sim, name: campus}
targets:
  - {id: door_main, name: Main entrance, viewpoint: door_main}
  - {id: statue, name: Sculpture, viewpoint: statue}
  - {id: sign_1, name: Site map board, viewpoint: sign_1}
sim:
  target_lighting: morning
  lighting: night
