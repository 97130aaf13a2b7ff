# Four multirotors on a 6 m circle cross its centre to the antipodes at 3 m altitude, from
# hover to hover, temporal separation E = 1.5 m (eq. 2.4) as flown — planned 2.0 m apart,
# with a tracking allowance of 0.25 m per vehicle (PX4 SIH tracks within it) — and
# simultaneous arrival (eq. 2.7):
# the real-PX4 crossing of issue 11 (tests/test_px4_sitl.py, bench/bench_px4.py). The origin
# is PX4's default home and each vehicle's PX4 home is its start, so the staging is a climb:
#   PX4_SITL_HOMES_ENU="6,0;0,6;-6,0;0,-6" px4-sitl start 4
#   coopmav fly px4_crossing_4 --connect udpin://127.0.0.1:14540 ... udpin://127.0.0.1:14543
name: px4_crossing_4
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
dynamics: {model: multirotor, fixed_altitude: true}
limits: {v_max: 3.0, a_max: 2.0}
altitude: 3.0
order: 7
separation: {kind: temporal, distance: 1.5, tracking_allowance: 0.25}
timing: {kind: simultaneous}
cost: {time: 1.0}
vehicles:
  - {id: 1, start: [6.0, 0.0], goal: [-6.0, 0.0], start_velocity: [0, 0, 0], goal_velocity: [0, 0, 0]}
  - {id: 2, start: [0.0, 6.0], goal: [0.0, -6.0], start_velocity: [0, 0, 0], goal_velocity: [0, 0, 0]}
  - {id: 3, start: [-6.0, 0.0], goal: [6.0, 0.0], start_velocity: [0, 0, 0], goal_velocity: [0, 0, 0]}
  - {id: 4, start: [0.0, -6.0], goal: [0.0, 6.0], start_velocity: [0, 0, 0], goal_velocity: [0, 0, 0]}
