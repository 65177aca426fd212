"""armloop host side: the float reference model of the arm and its control loop.

SI units everywhere inside (m, kg, s, rad, N·m); degrees appear only at the
edges (TOML keys ending in ``_deg``, ``--deg`` on the command line, printed tables).
"""

__version__ = "0.1.0"
