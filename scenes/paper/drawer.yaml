# Experiment V-C (Fig. 9): the block starts inside a closed drawer and must
# end on the table beside the UR5. The drawer is a body of the scene (a
# one-joint robot that holds the block, actuated through its handle): the
# plan must open it before the block can come out.
name: drawer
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
    goal: {position: [0.5, 0.1, 0.23], rpy: [0.0, 1.5707963267948966, 0.0]}
obstacles:
  - {name: table, size: [0.3, 0.3, 0.2], pose: {position: [0.5, 0.1, 0.1]}, support: true}
surfaces:
  - {name: floor, height: 0.0}
solver:
  # The drawer opens in a first window, then the block moves (Fig. 6's
  # heuristic extended to drawers); the paper initializes the block linearly
  # and the drawer closed, from which our solve never grasps the handle.
  object_init: windows
penalty:
  # Equalities start 10x stiffer than the default 1e3: from 1e3 the pick out of
  # the tray ends stationary at 1.06 mm (tolerance 1 mm), the drawer keeping a
  # share of the block's weight in the pick segment; from 1e4 it converges
  # (0.73 mm, 121 iterations). See docs/experiments.md.
  equality: 1.0e+4
