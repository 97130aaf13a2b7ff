"""coopmav.coordination — distributed virtual-time (gamma) consensus.

Owns: the coordination law (thesis eq. 6.5) with its bounds (2.16)/(2.19) (`law`), the
per-vehicle γ source the agent calls (`coordinator`: protocol, consensus over the transport,
schedules, history), topology and quality-of-service estimates (Assumption 1, `topology`),
the UDP gamma transport (`transport`) and the γ-only fleet simulation (`gamma_sim`).

Must not know about MAVLink vehicles or controller internals.
"""
