# Experiment V-A (Fig. 5), with the wall: a fixed UR5 and a Kinova Jaco2 on
# an omnidirectional platform. The wall (0.25 m high, lower than the
# platform's 0.3 m deck) keeps the platform away from the block; the arms
# reach over it. The goal is beside the platform, out of the UR5's reach.
# Expected plan: the UR5 picks the block, hands it over to the Kinova, and
# the Kinova places it.
#
# Geometry: the block 0.55 m from the UR5, the wall 0.75 m. With the wall
# at 1.0 m and 0.5 m high (an earlier version) no handover point was in
# reach of both arms: a point above that wall is about 1 m from the UR5's
# shoulder, beyond its 0.85 m reach, and the solve could not converge.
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
    mount: {position: [1.3, 0.0, 0.0], rpy: [0.0, 0.0, 3.141592653589793]}
objects:
  - name: block
    size: [0.06, 0.06, 0.2]
    start: {position: [0.55, 0.0, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
    goal: {position: [1.3, 0.6, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
obstacles:
  - name: wall
    size: [0.1, 3.0, 0.25]
    pose: {position: [0.75, 0.0, 0.125], rpy: [0.0, 0.0, 0.0]}
solver:
  # The paper's initialization of V-A: the block at its start pose at every
  # node but the last, which is at the goal; joints and platform at rest.
  object_init: hold_then_goal
  # Damped first steps: with collisions, undamped early Gauss-Newton steps
  # throw the weights into a poor local minimum. The outcome is sensitive to
  # this value (docs/experiments.md lists the variants measured); 3 is the
  # one value tried that gives both V-A plans.
  initial_damping: 3.0
