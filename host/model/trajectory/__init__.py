"""Trajectory generation: profiles, synchronisation, waypoints, task-space paths.

Every profile samples vectorised over times and exports polynomial pieces
(:mod:`armloop.host.model.trajectory.pieces`), the only form the firmware evaluates.
"""
