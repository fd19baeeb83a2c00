# One UR5 moves a block past a box standing between the start and the goal:
# the straight path goes through the box, so the plan must lift the block over
# it. The initial path is lifted over the box (solver.lift_over_obstacles;
# straight through it the solve stalled). With collisions switched off (collision: {enabled: false}) the plan
# goes through the box, and `dtamp check` reports the penetration.
name: obstacle
horizon: 6.0
nodes: 7
robots:
  - name: arm
    model: ur5
    mount: {position: [0.0, 0.0, 0.0], rpy: [0.0, 0.0, 0.0]}
objects:
  - name: block
    size: [0.06, 0.06, 0.2]
    start: {position: [0.55, -0.3, 0.03], rpy: [0.0, 1.5707963267948966, 0.0]}
    goal: {position: [0.55, 0.3, 0.03], rpy: [0.0, 1.5707963267948966, 0.0]}
obstacles:
  - name: box
    size: [0.3, 0.1, 0.25]
    pose: {position: [0.55, 0.0, 0.125], rpy: [0.0, 0.0, 0.0]}
