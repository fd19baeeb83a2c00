# Experiment V-F (Table I): 2 UR5s on a line, 1.2 m apart, facing +y.
# The block starts where only the first arm reaches and must end where only
# the last arm reaches; non-neighbours are too far apart to hand over, so the
# plan needs k - 1 handovers between neighbours.
name: chain_2
horizon: 9.0
nodes: 10
robots:
  - name: ur5_1
    model: ur5
    mount: {position: [0.0, 0.0, 0.0], rpy: [0.0, 0.0, 1.5707963267948966]}
  - name: ur5_2
    model: ur5
    mount: {position: [1.2, 0.0, 0.0], rpy: [0.0, 0.0, 1.5707963267948966]}
objects:
  - name: block
    size: [0.06, 0.06, 0.2]
    start: {position: [-0.45, 0.45, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
    goal: {position: [1.65, 0.45, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
surfaces:
  - {name: floor, height: 0.0}
solver:
  # With collision avoidance on, neighbours' grippers must both fit on the
  # block at a handover: they start at alternating halves of it, and the
  # robots-only warm-up (which pulls every arm onto the block's straight
  # initial path) is skipped. With the defaults chain_4 and chain_5 stall at
  # 2.3 mm (docs/method.md, Initialization). benchmarks/table1.py, collisions
  # off as in the paper's Table I, resets both to the defaults.
  grasp_init: alternate
  warmup_iterations: 0
