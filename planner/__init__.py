"""coopmav.planner — Bernstein-polynomial trajectory planning for multi-vehicle missions.

Owns: the Bernstein (Bezier) algebra (`bernstein`, `bernstein_ops`), extrema and
minimum-distance algorithms (GJK on control-point hulls) with their numba kernels
(`_search_kernels`; cached and compiled ahead of time by `jit`), the mission schema, the
CasADi/IPOPT transcription, whole-curve certification, the pseudospectral baseline and
Plan I/O. Frames: local ENU metres, time in seconds.

Must not touch sockets or MAVLink.
"""
