"""The hydraulic drive: parameters, the reduced-order nonlinear model, its linearisation.

The controller process must never import this package (DESIGN.md); the plant node and the
design tool do.
"""
