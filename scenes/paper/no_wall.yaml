# Experiment V-A (Fig. 5), without the wall: the same scene as wall.yaml with
# the wall removed. The platform can now drive up to the block, so the
# Kinova is expected to pick and place it alone.
name: no_wall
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
solver:
  object_init: hold_then_goal
  # As in wall.yaml.
  initial_damping: 3.0
