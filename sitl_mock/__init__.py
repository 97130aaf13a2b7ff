"""coopmav.sitl_mock — a stand-in for PX4 SITL on loopback.

Owns: quadrotor dynamics (NED/FRD, like PX4), the inner rate/thrust loop, a PX4-like
commander (modes, arming, failsafes), one MAVLink endpoint per vehicle and the fleet
launcher.

Must not import planner, offboard or coordination: it is the other side of the wire.
"""
