"""The example arm descriptions (TOML), shipped as package data.

Nothing here is Python; this file only makes the folder findable with
importlib.resources (see armloop.host.model.resources).
"""
