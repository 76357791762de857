"""The command line: ``python -m jaxbreak <scene> [options]`` and ``python -m jaxbreak.calibrate``.

The top layer: it may import everything, nothing imports it.  Each failure is one line on
stderr and a non-zero exit.
"""
