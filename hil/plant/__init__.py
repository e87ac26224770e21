"""The hydraulic drive: parameters, the reduced-order nonlinear model, its linearisation.

The controller process must never import this package (docs/architecture.md); the plant node and the
design tool do.
"""
