"""calib: the pure mathematics of probe calibration (numpy/scipy only; no I/O, no clocks)."""
