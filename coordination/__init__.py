"""coopmav.coordination — distributed virtual-time (gamma) consensus.

Owns: the coordination law (thesis eq. 6.5) with its bounds (2.16)/(2.19), topology and
quality-of-service estimates (Assumption 1), and the UDP gamma transport.

Must not know about MAVLink vehicles or controller internals.
"""
