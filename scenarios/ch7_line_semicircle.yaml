# Thesis chapter 7 flight test: one vehicle flies a 5 m line, the other a 2.5 m-radius
# semicircle over the same 5 m in x, kept abreast along y by time coordination (6.5).
# Prescribed paths (format coopmav-paths), not planned: the planner's mission schema plans
# start-to-goal curves and cannot state a semicircle. The line uses a cosine profile, the
# projection on x of the uniform semicircle, so at equal virtual time both have the same x:
# abreast exactly when their γ agree. E = 1 m (the line is 1.5 m south of the arc's ends).
format: coopmav-paths
name: ch7_line_semicircle
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
separation: 1.0
order: 16
vehicles:
  - {id: 1, path: {kind: line, start: [0.0, 0.0, 2.0], goal: [5.0, 0.0, 2.0], duration: 10.0,
                   profile: cosine}}
  - {id: 2, path: {kind: arc, center: [2.5, 1.5, 2.0], radius: 2.5, start_deg: 180.0,
                   sweep_deg: -180.0, duration: 10.0}}
