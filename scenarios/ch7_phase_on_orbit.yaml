# Thesis chapter 7 flight test: two vehicles on one 2 m circle (period 10 s, 3 turns),
# phase-on-orbit. Vehicle 2's nominal phase is 180° ahead of vehicle 1; the relative phase
# is then commanded on line 180° -> 90° -> 180° -> 270° by changing vehicle 2's schedule
# offset (Remark 15: ξ = γ − offset agree, so γ_2 − γ_1 = offset = Δφ·P/360°).
# Prescribed paths (format coopmav-paths): the planner cannot state an orbit, and the
# mission schema has no on-line phase offsets (phase_changes below).
format: coopmav-paths
name: ch7_phase_on_orbit
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
separation: 1.0
order: 30
vehicles:
  - {id: 1, path: {kind: circle, center: [0.0, 0.0, 2.5], radius: 2.0, period: 10.0,
                   turns: 3, phase_deg: 0.0}}
  - {id: 2, path: {kind: circle, center: [0.0, 0.0, 2.5], radius: 2.0, period: 10.0,
                   turns: 3, phase_deg: 180.0}}
phase_changes:            # t: seconds after tracking starts; phase_deg: shift from nominal
  - {t: 6.0, phase_deg: {2: -90.0}}    # relative phase 90°
  - {t: 13.0, phase_deg: {2: 0.0}}     # back to 180°
  - {t: 20.0, phase_deg: {2: 90.0}}    # 270°
