# Thesis chapters 3-4 multi-vehicle case: 5 unicycles (flat output (x, y), eq. 3.15) fly
# east through a funnel around two obstacles, 15 <= V <= 32 m/s, |omega| <= 0.3 rad/s,
# temporal separation E = 50 m (eq. 2.4), minimum common arrival time (eq. 2.7), N = 5.
# The spatial twin (five_unicycles_spatial.yaml) differs only in separation.kind.
name: five_unicycles_temporal
dynamics: {model: unicycle}
limits: {v_min: 15.0, v_max: 32.0, omega_max: 0.3}
order: 5
separation: {kind: temporal, distance: 50.0}
timing: {kind: simultaneous}
cost: {time: 1.0}
obstacles:
  - {center: [600.0, 400.0], radius: 100.0}
  - {center: [900.0, 120.0], radius: 60.0}
vehicles:
  - {id: 1, start: [0.0, 0.0], goal: [1200.0, 250.0], start_velocity: [20.0, 0.0], goal_velocity: [20.0, 0.0]}
  - {id: 2, start: [0.0, 200.0], goal: [1200.0, 325.0], start_velocity: [20.0, 0.0], goal_velocity: [20.0, 0.0]}
  - {id: 3, start: [0.0, 400.0], goal: [1200.0, 400.0], start_velocity: [20.0, 0.0], goal_velocity: [20.0, 0.0]}
  - {id: 4, start: [0.0, 600.0], goal: [1200.0, 475.0], start_velocity: [20.0, 0.0], goal_velocity: [20.0, 0.0]}
  - {id: 5, start: [0.0, 800.0], goal: [1200.0, 550.0], start_velocity: [20.0, 0.0], goal_velocity: [20.0, 0.0]}
