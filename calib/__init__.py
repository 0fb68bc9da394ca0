"""calib: the pure mathematics of probe calibration (numpy/scipy only; no I/O, no clocks).

- ``frames``: pose ↔ vectors, INC/TF/AZ; ``model``: coefficients, JSON, decomposition of S
- ``fit.fit``: captures in, ``ProbeCoefficients`` out (two-stage or the seed's method)
  - ``ellipsoid`` (stage 1), ``align`` (stage 2), ``refine`` (the joint model: all
    coefficients, the field's direction and the stand's zero offsets; its Fisher
    information), ``consistency`` (every inconsistent pose, change points, the χ² gate),
    ``paper`` (the seed's small-angle method), ``inputs`` (validation of the arrays)
- ``qc.check``: coefficients against captured poses and limits, with a verdict;
  ``uncertainty``: expanded uncertainties, decision rules, exceedance anywhere
- ``bench``: Monte Carlo benchmark and Cramér–Rao bound; ``faults``: the fault campaign;
  ``synthetic``: probes with known errors
- ``design``: pose sets for information (Fisher information, Cramér–Rao bound over the
  orientation space, I/D-optimal exchange, blind directions of a validation set);
  ``tour``: the stand's kinematics, tour times and least-time visiting orders
- ``seat``: the seat's tilt by roll reversal (the station's qualification), the master
  probe against its certificate, the stand's repeatability from revisits; ``gauge``:
  repeatability against a tolerance (%GRR)
- ``errors``: why data are refused (all ``ValueError``)
"""
