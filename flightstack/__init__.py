"""MARS flight stack core: the pure library every process is wired from.

Its subpackages, bottom to top (each may import only those below it, checked by
``tests/test_layers.py``):

* `model` and `wire`: what the system is (configurations, geometry, the virtual quadrotor, the
  controller's dynamics, docking topology) and what travels between processes (MAVLink framing
  and signing, PX4's DDS types, ports, the link model, telemetry logs);
* `mission` and `magnets`: what to fly (trajectories, missions, faults to inject) and the
  docking interface's magnet design;
* `control` and `records`: how to fly it (estimator, APC, allocation, failsafes, rotor health,
  reconfiguration) and what a flight leaves behind (Rerun recordings, tables, drawings);
* `docking`: mid-air docking and separation (capture geometry, docking missions, the leader's
  pilot, the figures judged on the truth);
* `runtime`: plumbing shared by every process (exit codes, configuration and key loading,
  the real-time pacer, thread limits);
* `cli`: the `mars` command, the composition root; the only part that reaches the processes.
"""
