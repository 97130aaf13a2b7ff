"""coopmav.sitl_mock — a stand-in for PX4 SITL on loopback.

Owns: quadrotor dynamics (NED/FRD, like PX4), the inner rate/thrust loop, a PX4-like
commander (modes, arming, failsafes), one MAVLink endpoint per vehicle and the fleet
launcher.

Must not import planner, offboard or coordination: it is the other side of the wire.

Modules (numeric cores first, I/O last):

- ``dynamics`` — ``QuadrotorParams``, ``VehicleState``, ``QuadrotorSim(n, ...)``: thesis
  eq. 5.1 plus first-order rate/thrust loops, drag, wind, delay, noise; fixed-step RK4 at
  ≥ 250 Hz, vectorised over vehicles; ``ideal_inner_loop=True`` for controller proofs.
- ``geo`` — ``GeoOrigin``: PX4's azimuthal-equidistant lat/lon/alt ↔ local NED.
- ``autopilot`` — ``Commander`` (PX4 modes, arming and offboard rules, COM_OF_LOSS_T
  failsafe, takeoff/hold/land/RTL, auto-disarm, ``ParamStore``) and the vectorised
  ``FlightControl`` cascade; pure logic, sim time passed in.
- ``endpoint`` — ``PortPlan`` (PX4 SITL ports), ``MavLink`` (one UDP link, signing,
  counters), ``VehicleEndpoint`` (dispatch, COMMAND_ACKs, message builders),
  ``StreamSchedule`` (telemetry of every link at PX4 rates, fleet-wide).
- ``wire`` — ``UnsignedFrames``: pymavlink-equal decode of unsigned MAVLink 2 frames
  without its byte parser (imports only pymavlink; the bridge's link and γ transport use it
  too, the one module of this package they import).
- ``fleet`` — ``FleetConfig``, ``Fleet`` (start/stop N vehicles from Python),
  ``layout_offsets``.
- ``cli`` — ``register(subparsers)`` for ``coopmav sim`` and ``main`` for
  ``python -m sitl_mock``.
"""
