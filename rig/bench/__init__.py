"""The station's benchmarks: the measurements behind the README's figures, each a module
run as ``python -m rig.bench.NAME`` (or through a ``rig … bench`` command).

This package is the top of the house: a benchmark may use everything below it — the
CLI, the daemon, the procedures and the simulated bench — and nothing imports it but the
CLI commands that run a benchmark and the tests of the benchmarks themselves.

- ``cycle``: the EOL's cycle time on the simulated bench, at several time scales and loads;
- ``probe_stream``: the probe's sample stream over CAN or serial, end to end;
- ``records``: what the central store costs and how fast it takes runs;
- ``daemon``: how fast the daemon answers, served in a real uvicorn;
- ``campaign``: the station's fault campaign against its invariants;
- ``qualify``: seat tilts through qualification and EOL (``rig qualify bench``);
- ``startup``: how long `rig`'s light commands take to start, against a bare Python.

The calibrator's own Monte Carlo and fault campaign are pure math and stay in ``calib``
(``calib.bench``, ``calib.faults``, run by ``rig calib bench``).
"""
