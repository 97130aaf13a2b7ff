# Thesis chapters 3-4: 11 unicycles (flat output (x, y), eq. 3.15) fly from a line abreast
# into a 'V' formation 2.4 km east (leader at the tip, 100 m steps along each wing),
# 15 <= V <= 32 m/s, |omega| <= 0.3 rad/s, E = 50 m, minimum common arrival time, N = 8.
# Temporal separation here; the tests and the benchmark also plan it with spatial separation.
name: v_formation_11
dynamics: {model: unicycle}
limits: {v_min: 15.0, v_max: 32.0, omega_max: 0.3}
order: 8
separation: {kind: temporal, distance: 50.0}
timing: {kind: simultaneous}
cost: {time: 1.0}
vehicles:
  - {id: 1, start: [0.0, -500.0], goal: [1900.0, -500.0], start_velocity: [20.0, 0.0], goal_velocity: [20.0, 0.0]}
  - {id: 2, start: [0.0, -400.0], goal: [2000.0, -400.0], start_velocity: [20.0, 0.0], goal_velocity: [20.0, 0.0]}
  - {id: 3, start: [0.0, -300.0], goal: [2100.0, -300.0], start_velocity: [20.0, 0.0], goal_velocity: [20.0, 0.0]}
  - {id: 4, start: [0.0, -200.0], goal: [2200.0, -200.0], start_velocity: [20.0, 0.0], goal_velocity: [20.0, 0.0]}
  - {id: 5, start: [0.0, -100.0], goal: [2300.0, -100.0], start_velocity: [20.0, 0.0], goal_velocity: [20.0, 0.0]}
  - {id: 6, start: [0.0, 0.0], goal: [2400.0, 0.0], start_velocity: [20.0, 0.0], goal_velocity: [20.0, 0.0]}
  - {id: 7, start: [0.0, 100.0], goal: [2300.0, 100.0], start_velocity: [20.0, 0.0], goal_velocity: [20.0, 0.0]}
  - {id: 8, start: [0.0, 200.0], goal: [2200.0, 200.0], start_velocity: [20.0, 0.0], goal_velocity: [20.0, 0.0]}
  - {id: 9, start: [0.0, 300.0], goal: [2100.0, 300.0], start_velocity: [20.0, 0.0], goal_velocity: [20.0, 0.0]}
  - {id: 10, start: [0.0, 400.0], goal: [2000.0, 400.0], start_velocity: [20.0, 0.0], goal_velocity: [20.0, 0.0]}
  - {id: 11, start: [0.0, 500.0], goal: [1900.0, 500.0], start_velocity: [20.0, 0.0], goal_velocity: [20.0, 0.0]}
