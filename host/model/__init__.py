"""The float reference model of the arm and its control loop: the arm description
(`arm`), kinematics, dynamics, trajectories, control, motor and plant, closed loop,
analysis and tuning. The lowest layer: it imports no other armloop layer.

SI units everywhere inside (m, kg, s, rad, N·m); degrees appear only at the
edges (TOML keys ending in ``_deg``, ``--deg`` on the command line, printed tables).
"""
