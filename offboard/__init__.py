"""coopmav.offboard — virtual-target tracking and the MAVLink link to PX4.

Owns: the VT tracking law (thesis eqs. 5.11/5.12), all ENU/NED and FLU/FRD conversions
(`frames`), the MAVLink vehicle link (pymavlink), the per-vehicle agent loop, the ground
station and the `coopmav` command line.

Must not hold dynamics models beyond what the controller needs.
"""
