"""coopmav.offboard — the vehicle side: virtual-target tracking and the MAVLink link to PX4.

Owns: the VT tracking law (thesis eqs. 5.11/5.12, `control`, its parameters in
`controller_config`, heading policies in `yaw`),
the guarantees its proofs give (Lemmas 2/3, `tracking_bounds`),
all ENU/NED and FLU/FRD conversions (`frames`), the MAVLink vehicle link (`link`,
pymavlink), mission clocks (`clock`), the per-vehicle agent loop (`agent`) and its cycle log
(`cycle_log`) — everything a companion computer runs for one vehicle.

Must not hold dynamics models beyond what the controller needs, nor the ground-station
application (`groundstation`).
"""
