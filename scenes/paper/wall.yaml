# Experiment V-A (Fig. 5), with the wall: a fixed UR5 and a Kinova Jaco2 on
# an omnidirectional platform. The wall keeps the platform away from the
# block, which only the UR5 can reach; the goal is beside the platform, out
# of the UR5's reach. Expected plan: the UR5 picks the block, hands it over
# above the wall to the Kinova, and the Kinova places it.
name: wall
horizon: 9.0
nodes: 10
robots:
  - name: ur5
    model: ur5
    mount: {position: [0.0, 0.0, 0.0], rpy: [0.0, 0.0, 0.0]}
  - name: kinova
    model: kinova_mobile
    # The platform faces the UR5 (yaw pi); its base joints move it in its own frame.
    mount: {position: [1.35, 0.0, 0.0], rpy: [0.0, 0.0, 3.141592653589793]}
objects:
  - name: block
    size: [0.06, 0.06, 0.2]
    start: {position: [0.8, 0.0, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
    goal: {position: [1.3, 0.6, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
obstacles:
  - name: wall
    size: [0.1, 3.0, 0.5]
    pose: {position: [1.0, 0.0, 0.25], rpy: [0.0, 0.0, 0.0]}
solver:
  object_init: hold_then_goal
  # Conservative first steps: with collisions, undamped early Gauss-Newton
  # steps throw the weights into a poor local minimum.
  initial_damping: 100.0
