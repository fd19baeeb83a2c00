# The known failure of section VI: the drawer scene of V-C with the block's
# goal on top of the cabinet, right above where it starts. The paper's
# solver found no reasonable solution (a local minimum of the non-convex
# collision constraints: the straight path up goes through the cabinet's
# top). Kept as a scene with an honest status; not tuned to pass.
name: drawer_goal_on_top
horizon: 9.0
nodes: 10
robots:
  - name: ur5
    model: ur5
    mount: {position: [0.0, 0.0, 0.0], rpy: [0.0, 0.0, 1.5707963267948966]}
drawers:
  # Cabinet 0.95 m in front of the UR5, its front (local +x) facing the robot: the handle is 0.65 m
  # from the UR5 when closed, 0.35 m when fully open (at 0.75 m the arm could not hold it open).
  - name: drawer
    pose: {position: [0.0, 0.95, 0.0], rpy: [0.0, 0.0, -1.5707963267948966]}
    size: [0.4, 0.5, 0.25]
    travel: 0.3
objects:
  - name: block
    size: [0.06, 0.06, 0.2]
    # On the tray's floor, across the drawer (long axis along world x).
    start: {position: [0.0, 0.9325, 0.065], rpy: [0.0, 1.5707963267948966, 0.0]}
    goal: {position: [0.0, 0.95, 0.28], rpy: [0.0, 1.5707963267948966, 0.0]}
obstacles:
  - {name: table, size: [0.3, 0.3, 0.2], pose: {position: [0.5, 0.1, 0.1]}, support: true}
surfaces:
  - {name: floor, height: 0.0}
solver:
  # The drawer opens in a first window, then the block moves (Fig. 6's
  # heuristic extended to drawers); the paper initializes the block linearly
  # and the drawer closed, from which our solve never grasps the handle.
  object_init: windows
