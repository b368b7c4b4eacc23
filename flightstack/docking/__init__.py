"""Mid-air docking and separation: the interface's capture geometry and tolerances, docking
missions (dock, fly, separate steps), the leader's pilot (one controller per body, detectors),
and the figures and recordings of a docking flight judged on the simulator's truth.

May import `model`, `wire`, `mission`, `magnets`, `control` and `records`.
"""
