# Experiment V-D (Fig. 10, 11): two UR5s turn a block so that the face that
# is up at the start is down at the end (a half turn about the long axis).
# Each robot-block pair may grasp in four orientations about the long axis,
# theta + k 90 deg, chosen per segment by the weights gamma_ijk.
name: reorient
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
    # Long axis (local z) along world y; local x up at the start, down at the goal.
    start: {position: [0.5, 0.45, 0.03], rpy: [1.5707963267948966, -1.5707963267948966, 0.0]}
    goal: {position: [0.5, 0.45, 0.03], rpy: [1.5707963267948966, 1.5707963267948966, 0.0]}
surfaces:
  - {name: floor, height: 0.0}
grasp_orientations: 4
solver:
  object_init: linear
