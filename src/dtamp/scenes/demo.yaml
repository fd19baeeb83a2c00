name: demo_handover
horizon: 9.0
nodes: 10
robots:
  - name: left
    model: ur5
    mount: {position: [0.0, 0.0, 0.0], rpy: [0.0, 0.0, 1.5707963267948966]}
  - name: right
    model: ur5
    mount: {position: [1.0, 0.0, 0.0], rpy: [0.0, 0.0, 1.5707963267948966]}
objects:
  - name: block
    size: [0.06, 0.06, 0.2]
    start: {position: [-0.4, 0.45, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
    goal: {position: [1.4, 0.45, 0.03], rpy: [1.5707963267948966, 0.0, 0.0]}
