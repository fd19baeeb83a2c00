# Experiment V-E (Fig. 12): two UR5s hand a block over with the rate of the
# association weights limited to +-1/2 per second. With 1 s segments every
# pick, handover and place takes two steps (0 -> 1/2 -> 1), and the block
# stays still whenever its weights sum to less than one.
name: slow_handover
horizon: 9.0
nodes: 10
robots:
  - name: ur5_1
    model: ur5
    mount: {position: [0.0, 0.0, 0.0], rpy: [0.0, 0.0, 1.5707963267948966]}
  - name: ur5_2
    model: ur5
    mount: {position: [1.0, 0.0, 0.0], rpy: [0.0, 0.0, 1.5707963267948966]}
objects:
  - name: block
    size: [0.06, 0.06, 0.2]
    start: {position: [-0.4, 0.45, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
    goal: {position: [1.4, 0.45, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
surfaces:
  - {name: floor, height: 0.0}
weight_rate: {upper: 0.5, lower: -0.5}
