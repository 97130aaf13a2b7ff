# Thesis chapter 6 scenario (flown by the demo): 8 multirotors on the perimeter of a
# 40 m x 40 m square (corners and edge midpoints) swap to the opposite side at 10 m
# altitude, from hover to hover (zero velocity and, as for every multirotor, zero
# acceleration at both ends), temporal separation E = 1 m (eq. 2.4), simultaneous arrival
# (eq. 2.7), speed and acceleration bounds of the flat output (eq. 2.3). Thesis: ~8.8 s;
# N = 7 leaves 2 free control points per vehicle, so the bounds are refined over 4 pieces
# (P3) to keep the convex-hull conservatism small (t_f ~ 9.3 s).
name: square_swap_8
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
dynamics: {model: multirotor, fixed_altitude: true}
limits: {v_max: 10.0, a_max: 4.0}
altitude: 10.0
order: 7
separation: {kind: temporal, distance: 1.0}
timing: {kind: simultaneous}
cost: {time: 1.0}
solver: {subdivisions: 4}
vehicles:
  - {id: 1, start: [-20.0, -20.0], goal: [20.0, 20.0], start_velocity: [0, 0, 0], goal_velocity: [0, 0, 0]}
  - {id: 2, start: [0.0, -20.0], goal: [0.0, 20.0], start_velocity: [0, 0, 0], goal_velocity: [0, 0, 0]}
  - {id: 3, start: [20.0, -20.0], goal: [-20.0, 20.0], start_velocity: [0, 0, 0], goal_velocity: [0, 0, 0]}
  - {id: 4, start: [20.0, 0.0], goal: [-20.0, 0.0], start_velocity: [0, 0, 0], goal_velocity: [0, 0, 0]}
  - {id: 5, start: [20.0, 20.0], goal: [-20.0, -20.0], start_velocity: [0, 0, 0], goal_velocity: [0, 0, 0]}
  - {id: 6, start: [0.0, 20.0], goal: [0.0, -20.0], start_velocity: [0, 0, 0], goal_velocity: [0, 0, 0]}
  - {id: 7, start: [-20.0, 20.0], goal: [20.0, -20.0], start_velocity: [0, 0, 0], goal_velocity: [0, 0, 0]}
  - {id: 8, start: [-20.0, 0.0], goal: [20.0, 0.0], start_velocity: [0, 0, 0], goal_velocity: [0, 0, 0]}
