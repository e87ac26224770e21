"""Shared library of the hydraulic HIL stack.

Everything more than one node needs lives here: errors, clock, the hydraulic model, the
control law, the design method, wire format, transports, recording. It never imports the node
packages (`plant_node`, `controller_node`, `netem`); `tests/test_layout.py` checks that.
"""

__version__ = "0.1.0"
