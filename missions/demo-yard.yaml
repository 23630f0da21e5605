# Along the façade: doors and wall sections, targets at noon, patrol at overcast.
schema_version: 1
name: demo-yard
site: {kind: sim, name: yard}
targets:
  - {id: door_1, name: Loading door, viewpoint: door_1}
  - {id: facade_1, name: Façade section 1, viewpoint: facade_1}
  - {id: meter_1, name: Electricity meter, viewpoint: meter_1, theta_px: 8}
sim:
  target_lighting: noon
  lighting: overcast
  changes: [damage:facade_lower_1:crack]
