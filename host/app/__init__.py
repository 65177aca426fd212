"""The application layer: the ``armloop`` command line (`cli`, one module per
subcommand in `commands`), the demo, the benches and the seed check. The top layer:
it may import every other one, and nothing imports it.
"""
