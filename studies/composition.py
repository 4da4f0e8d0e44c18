"""Composition of separately trained TaskMPs (independent) vs split training vs one TaskMP.

Task1 (2 sub-tasks) and Task3 (3 sub-tasks): each factor trained on its own sub-task
demonstrations under a demonstrator model (deterministic, secondary goal, nominal posture), gates
labelled by the test cycle at sampled combined tasks; against the split product and a single
TaskMP at equal total demonstrations, vs demonstrations per primitive. Writes
logs/composition/<run-id>/ (results.csv, figure, run.rrd, run.mcap, summary.md). Same options as
`taskmp study composition`; e.g. `python studies/composition.py --quick`.
"""

from taskmp_drake.cli.study import script_main

STUDY = "composition"
main = script_main(STUDY, __doc__, run_if=__name__)  # run as a script: parse, run and exit
