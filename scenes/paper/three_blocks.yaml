# Experiment V-B (Fig. 6, 7): three blocks, four stationary UR5s in a
# rectangle (0.9 m x 1.2 m) between the start area (x = -0.4) and the goal area (x = 1.3),
# 13 segments. Each block's trajectory is initialized inside its own time
# window (object_init: windows, Fig. 6); the first warm-up iterations move
# only the robots (the blocks' trajectories fixed), then the full solve.
name: three_blocks
horizon: 13.0
nodes: 14
robots:
  - name: ur5_1
    model: ur5
    mount: {position: [0.0, -0.6, 0.0], rpy: [0.0, 0.0, 1.5707963267948966]}
  - name: ur5_2
    model: ur5
    mount: {position: [0.0, 0.6, 0.0], rpy: [0.0, 0.0, -1.5707963267948966]}
  - name: ur5_3
    model: ur5
    mount: {position: [0.9, -0.6, 0.0], rpy: [0.0, 0.0, 1.5707963267948966]}
  - name: ur5_4
    model: ur5
    mount: {position: [0.9, 0.6, 0.0], rpy: [0.0, 0.0, -1.5707963267948966]}
objects:
  - name: block_1
    size: [0.06, 0.06, 0.2]
    start: {position: [-0.4, -0.3, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
    goal: {position: [1.3, -0.3, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
  - name: block_2
    size: [0.06, 0.06, 0.2]
    start: {position: [-0.4, 0.0, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
    goal: {position: [1.3, 0.0, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
  - name: block_3
    size: [0.06, 0.06, 0.2]
    start: {position: [-0.4, 0.3, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
    goal: {position: [1.3, 0.3, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
surfaces:
  - {name: floor, height: 0.0}
# The rectangle is 1.2 m wide: the arms face each other across it, and at
# 0.9 m two UR5s at rest come within 1 cm of each other (measured).
solver:
  object_init: windows
  # Each block's weights start with the arms that can reach it in each
  # segment of its window (uniform weights of 1/4 collapse where the arms
  # cannot follow their blocks, and the solve stalls with 2.8 cm violations).
  weight_init: reach
  warmup_iterations: 10
  # The weights may move during the warm-up: frozen at 1/4 they collapse to
  # zero in the full solve (measured).
  warmup_freeze_weights: false
