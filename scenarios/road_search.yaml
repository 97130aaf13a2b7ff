# Road-search-like mission (thesis ch. 7 / 8 motivation): three vehicles leave a launch
# cluster on transition paths to the start of their search lanes (8 s), then search three
# parallel lanes 5 m apart abreast (18 s). Every vehicle reaches its lane start and its
# lane end at the same times, so abreast = coordinated virtual time. Prescribed timed
# polylines (format coopmav-paths), corners rounded by a degree-18 Bernstein fit.
format: coopmav-paths
name: road_search
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
separation: 1.5
order: 18
vehicles:
  - {id: 1, path: {kind: polyline, points: [[-10.0, 2.0, 3.0], [0.0, 0.0, 3.0], [30.0, 0.0, 3.0]],
                   times: [0.0, 8.0, 26.0]}}
  - {id: 2, path: {kind: polyline, points: [[-10.0, 4.0, 3.0], [0.0, 5.0, 3.0], [30.0, 5.0, 3.0]],
                   times: [0.0, 8.0, 26.0]}}
  - {id: 3, path: {kind: polyline, points: [[-10.0, 6.0, 3.0], [0.0, 10.0, 3.0], [30.0, 10.0, 3.0]],
                   times: [0.0, 8.0, 26.0]}}
