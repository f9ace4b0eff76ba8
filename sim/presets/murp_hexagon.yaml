# MURP-like setup (../shared/data/murp/README.md): three agents with six nodes on a hexagon of
# radius 0.32 m; agent 1 static at 1.75 m, agents 2 and 3 (ground robots, 0.50 m) on random
# waypoints in a 10 m x 9 m area; NodeFrame2 at 25 Hz as in the dataset.
name: murp_hexagon
duration_s: 300
area_m: {x: [-5.0, 5.0], y: [-4.5, 4.5]}
robots:
  - id: agent1
    body_height_m: 1.75
    nodes:
      - {id: 0, offset_m: [0.284, 0.160, 0.0]}
      - {id: 1, offset_m: [0.006, 0.320, 0.0]}
      - {id: 2, offset_m: [-0.271, 0.160, 0.0]}
      - {id: 3, offset_m: [-0.271, -0.160, 0.0]}
      - {id: 4, offset_m: [0.006, -0.320, 0.0]}
      - {id: 5, offset_m: [0.284, -0.160, 0.0]}
  - id: agent2
    body_height_m: 0.50
    nodes:
      - {id: 6, offset_m: [0.284, 0.160, 0.0]}
      - {id: 7, offset_m: [0.006, 0.320, 0.0]}
      - {id: 8, offset_m: [-0.271, 0.160, 0.0]}
      - {id: 9, offset_m: [-0.271, -0.160, 0.0]}
      - {id: 10, offset_m: [0.006, -0.320, 0.0]}
      - {id: 11, offset_m: [0.284, -0.160, 0.0]}
  - id: agent3
    body_height_m: 0.50
    nodes:
      - {id: 12, offset_m: [0.284, 0.160, 0.0]}
      - {id: 13, offset_m: [0.006, 0.320, 0.0]}
      - {id: 14, offset_m: [-0.271, 0.160, 0.0]}
      - {id: 15, offset_m: [-0.271, -0.160, 0.0]}
      - {id: 16, offset_m: [0.006, -0.320, 0.0]}
      - {id: 17, offset_m: [0.284, -0.160, 0.0]}
bodies:
  agent1: {shape: disc, radius_m: 0.20, top_m: 1.90}
  agent2: {shape: box, half_extent_m: [0.22, 0.18], top_m: 0.65}
  agent3: {shape: box, half_extent_m: [0.22, 0.18], top_m: 0.65}
paths:
  agent1: {kind: static, start: [0.0, 0.0, 0.0]}
  agent2: {kind: random_waypoints, count: 30, margin_m: 1.0, max_speed_mps: 0.5}
  agent3: {kind: random_waypoints, count: 30, margin_m: 1.0, max_speed_mps: 0.5}
uwb:
  preset: field
  rate_hz: 25
  frame: node_frame2
odometry:
  format: pose
