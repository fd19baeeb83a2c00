# Fig. 4 (section IV-F): one UR5 moves two blocks on the floor in 9 segments.
# Solve it, then continue from that solution with the blocks' accelerations
# added to the objective, and compare the time windows of the two blocks:
#   dtamp solve scenes/paper/two_blocks.yaml --out out/two_blocks
#   dtamp solve scenes/paper/two_blocks.yaml --warm-start out/two_blocks \
#       --set objective.object_acceleration=1.0 --out out/two_blocks_fa
# block_2's window grows from 7-9 s to 6-9 s, as in Fig. 4. The geometry
# matters: with block_1 at y = 0.25 m (this scene until 2026-12-18) the
# continuation keeps the first windows, a local minimum; docs/experiments.md
# and `python benchmarks/robustness.py fig4` give how often either happens.
name: two_blocks
horizon: 9.0
nodes: 10
robots:
  - name: ur5
    model: ur5
    mount: {position: [0.0, 0.0, 0.0], rpy: [0.0, 0.0, 1.5707963267948966]}
objects:
  - name: block_1
    size: [0.06, 0.06, 0.2]
    start: {position: [-0.5, 0.2, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
    goal: {position: [0.5, 0.2, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
  - name: block_2
    size: [0.06, 0.06, 0.2]
    start: {position: [-0.4, 0.6, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
    goal: {position: [0.4, 0.6, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
surfaces:
  - {name: floor, height: 0.0}
solver:
  object_init: windows
  # The weights may move during the warm-up: frozen at 1/2 they keep the
  # arm between the two blocks and the solve stalls (measured).
  warmup_freeze_weights: false
