"""Robustness campaigns: the nonlinear loop over a design's uncertainty set (`hil campaign`)."""
