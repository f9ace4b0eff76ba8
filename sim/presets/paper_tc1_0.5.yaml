# The paper's test case 1 (Cao et al., Sec. IV-A): robot2 static, robot1 drives a
# 7 m x 6 m rectangle several times at up to 0.2 m/s; four UWB nodes per robot on a square of
# side 0.5 m; 50 Hz UWB, 20 Hz odometry; the "paper" UWB noise preset (docs/sim.md).
name: paper_tc1_0.5
duration_s: 600
area_m: {x: [-1.0, 8.0], y: [-1.0, 7.0]}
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
bodies:
  robot1: {shape: disc, radius_m: 0.120, top_m: 0.50}
  robot2: {shape: disc, radius_m: 0.120, top_m: 0.50}
paths:
  robot1:
    kind: waypoints
    start: [0.0, 0.0, 0.0]
    waypoints: [[7.0, 0.0], [7.0, 6.0], [0.0, 6.0], [0.0, 0.0]]
    loop: true
    max_speed_mps: 0.2
  robot2: {kind: static, start: [3.5, 3.0, 0.0]}
uwb:
  preset: paper
  rate_hz: 50
odometry:
  rate_hz: 20
  format: odometry
