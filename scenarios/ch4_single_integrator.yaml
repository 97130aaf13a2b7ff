# Thesis chapter 4 single-integrator case: one vehicle, three point obstacles that must be
# cleared by E = 50 m along the whole path, 15 <= ||u|| <= 32 m/s, minimum time.
# Straight-line bound: 2022 m / 32 m/s = 63.2 s.
name: ch4_single_integrator
dynamics: {model: integrator, dim: 2, order: 1}
limits: {v_min: 15.0, v_max: 32.0}
order: 5
obstacle_clearance: 50.0
obstacles:
  - {center: [0.0, -800.0], radius: 0.0}
  - {center: [450.0, -750.0], radius: 0.0}
  - {center: [850.0, -730.0], radius: 0.0}
timing: {kind: simultaneous}
cost: {time: 1.0}
vehicles:
  - {id: 1, start: [-500.0, -900.0], goal: [1500.0, -600.0]}
