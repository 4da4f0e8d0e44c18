"""Single TaskMP: train and test error vs number of components on Task1 and Task2 (thesis Fig. 13, 14).

Fits one TaskMP per (task, number of components, trial) and evaluates it with the thesis's own
Gaussian gating, a KNN gate over best-expert labels and the best-expert oracle; writes
logs/single/<run-id>/ (results.csv, figures, run.rrd, run.mcap, summary.md). Same options as
`taskmp study single`; e.g. `python studies/single.py --quick`.
"""

from taskmp_drake.cli.study import script_main

STUDY = "single"
main = script_main(STUDY, __doc__, run_if=__name__)  # run as a script: parse, run and exit
