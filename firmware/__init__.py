"""The firmware: C sources, board files and platformio.ini, shipped as package data.

Nothing here is Python; this file only makes the folder findable with
importlib.resources (see armloop.host.model.resources).
"""
