# Three robots with four nodes on a 0.5 m square each, driving random waypoints in a
# 10 m x 10 m area; default UWB noise with body NLOS; MAVLink ODOMETRY. The benchmark session.
name: random_waypoints
duration_s: 600
area_m: {x: [0.0, 10.0], y: [0.0, 10.0]}
robots:
  - id: r1
    body_height_m: 0.30
    nodes:
      - {id: 0, offset_m: [0.250, 0.250, 0.00]}
      - {id: 1, offset_m: [-0.250, 0.250, 0.00]}
      - {id: 2, offset_m: [-0.250, -0.250, 0.00]}
      - {id: 3, offset_m: [0.250, -0.250, 0.00]}
  - id: r2
    body_height_m: 0.30
    nodes:
      - {id: 4, offset_m: [0.250, 0.250, 0.00]}
      - {id: 5, offset_m: [-0.250, 0.250, 0.00]}
      - {id: 6, offset_m: [-0.250, -0.250, 0.00]}
      - {id: 7, offset_m: [0.250, -0.250, 0.00]}
  - id: r3
    body_height_m: 0.30
    nodes:
      - {id: 8, offset_m: [0.250, 0.250, 0.00]}
      - {id: 9, offset_m: [-0.250, 0.250, 0.00]}
      - {id: 10, offset_m: [-0.250, -0.250, 0.00]}
      - {id: 11, offset_m: [0.250, -0.250, 0.00]}
bodies:
  r1: {shape: disc, radius_m: 0.15, top_m: 0.45}
  r2: {shape: box, half_extent_m: [0.18, 0.12], top_m: 0.45}
  r3: {shape: disc, radius_m: 0.15, top_m: 0.45}
paths:
  r1: {kind: random_waypoints, count: 40, margin_m: 1.0}
  r2: {kind: random_waypoints, count: 40, margin_m: 1.0}
  r3: {kind: random_waypoints, count: 40, margin_m: 1.0}
uwb:
  preset: default
  outlier_rate: 0.005
  dropout_rate: 0.01
odometry:
  format: odometry
