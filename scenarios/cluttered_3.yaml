# Three planar multirotors (double integrators, flat output (x, y)) of degree 7 cross a
# 30 m x 30 m field of 6 circular obstacles, rest to rest, temporal separation E = 1.5 m,
# minimum common arrival time. (A public Python Bernstein toolkit with SLSQP and finite
# differences needs about 10 s on such a problem on this machine.)
name: cluttered_3
dynamics: {model: integrator, dim: 2, order: 2}
limits: {v_max: 5.0, a_max: 2.0}
order: 7
separation: {kind: temporal, distance: 1.5}
timing: {kind: simultaneous}
cost: {time: 1.0}
obstacles:
  - {center: [7.0, 10.0], radius: 2.0}
  - {center: [7.0, 20.0], radius: 2.0}
  - {center: [15.0, 6.0], radius: 2.5}
  - {center: [15.0, 24.0], radius: 2.5}
  - {center: [22.0, 12.0], radius: 2.0}
  - {center: [22.0, 19.0], radius: 2.0}
vehicles:
  - {id: 1, start: [0.0, 0.0], goal: [30.0, 30.0], start_velocity: [0, 0], goal_velocity: [0, 0]}
  - {id: 2, start: [0.0, 30.0], goal: [30.0, 0.0], start_velocity: [0, 0], goal_velocity: [0, 0]}
  - {id: 3, start: [0.0, 15.0], goal: [30.0, 15.0], start_velocity: [0, 0], goal_velocity: [0, 0]}
