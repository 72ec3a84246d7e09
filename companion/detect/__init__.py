"""Residuals, the per-motor detector and its calibration (shared/DESIGN.md floor 2).

Nothing here does I/O or reads a clock: time comes with the samples.
"""
