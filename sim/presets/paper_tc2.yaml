# The paper's test case 2 (Cao et al., Sec. IV-B): three robots moving together, one on a
# T-shaped path within 6 m x 12 m, two on different 5 m x 5 m squares; four nodes on a 0.5 m
# square per robot; "paper" UWB noise preset.
name: paper_tc2
duration_s: 600
area_m: {x: [-4.0, 10.0], y: [-1.0, 13.0]}
robots:
  - id: robot1
    body_height_m: 0.30
    nodes:
      - {id: 0, offset_m: [0.250, 0.250, 0.00]}
      - {id: 1, offset_m: [-0.250, 0.250, 0.00]}
      - {id: 2, offset_m: [-0.250, -0.250, 0.00]}
      - {id: 3, offset_m: [0.250, -0.250, 0.00]}
  - id: robot2
    body_height_m: 0.30
    nodes:
      - {id: 4, offset_m: [0.250, 0.250, 0.00]}
      - {id: 5, offset_m: [-0.250, 0.250, 0.00]}
      - {id: 6, offset_m: [-0.250, -0.250, 0.00]}
      - {id: 7, offset_m: [0.250, -0.250, 0.00]}
  - id: robot3
    body_height_m: 0.30
    nodes:
      - {id: 8, offset_m: [0.250, 0.250, 0.00]}
      - {id: 9, offset_m: [-0.250, 0.250, 0.00]}
      - {id: 10, offset_m: [-0.250, -0.250, 0.00]}
      - {id: 11, offset_m: [0.250, -0.250, 0.00]}
bodies:
  robot1: {shape: disc, radius_m: 0.12, top_m: 0.50}
  robot2: {shape: disc, radius_m: 0.12, top_m: 0.50}
  robot3: {shape: disc, radius_m: 0.12, top_m: 0.50}
paths:
  robot1:
    kind: waypoints
    start: [3.0, 0.0, 1.5708]
    waypoints: [[3.0, 12.0], [0.0, 12.0], [6.0, 12.0], [3.0, 12.0], [3.0, 0.0]]
    max_speed_mps: 0.2
  robot2:
    kind: waypoints
    start: [-3.0, 1.0, 0.0]
    waypoints: [[2.0, 1.0], [2.0, 6.0], [-3.0, 6.0], [-3.0, 1.0]]
    max_speed_mps: 0.2
  robot3:
    kind: waypoints
    start: [4.0, 5.0, 0.0]
    waypoints: [[9.0, 5.0], [9.0, 10.0], [4.0, 10.0], [4.0, 5.0]]
    max_speed_mps: 0.2
uwb:
  preset: paper
odometry:
  format: odometry
