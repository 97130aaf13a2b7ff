# Three planar multirotors (double integrators, flat output (x, y)) of degree 7 cross a
# 30 m x 30 m yard of convex polytope obstacles (two boxes, a pallet row, a triangle),
# rest to rest, temporal separation E = 1.5 m, 0.5 m clearance from every obstacle's hull,
# minimum common arrival time. Clearance holds for all t by one separating hyperplane per
# (vehicle, obstacle, curve piece) on the control points (planner.polytopes).
name: warehouse_3
dynamics: {model: integrator, dim: 2, order: 2}
limits: {v_max: 5.0, a_max: 2.0}
order: 7
separation: {kind: temporal, distance: 1.5}
timing: {kind: simultaneous}
cost: {time: 1.0}
obstacle_clearance: 0.5
obstacles:
  - box: {min: [6.0, 8.0], max: [9.0, 12.0]}
  - box: {min: [6.0, 18.0], max: [9.0, 22.0]}
  - box: {min: [14.0, 13.0], max: [16.0, 17.0]}
  - vertices: [[20.0, 4.0], [25.0, 6.0], [21.0, 9.0]]
  - vertices: [[20.0, 21.0], [24.0, 20.0], [25.0, 25.0], [21.0, 26.0]]
vehicles:
  - {id: 1, start: [0.0, 0.0], goal: [30.0, 30.0], start_velocity: [0, 0], goal_velocity: [0, 0]}
  - {id: 2, start: [0.0, 30.0], goal: [30.0, 0.0], start_velocity: [0, 0], goal_velocity: [0, 0]}
  - {id: 3, start: [0.0, 15.0], goal: [30.0, 15.0], start_velocity: [0, 0], goal_velocity: [0, 0]}
