"""Combination of two TaskMPs on Task1 (thesis Fig. 15, 16) and the "fewer components, less data" check.

Product of a y_11 and a y_ee TaskMP vs components per factor for every gate (product of gatings,
re-learned Gaussian, KNN, discriminative, best-pair oracle), with a single TaskMP of the same number
of trained components and gmr as baselines; decision surfaces; error vs training-set size in two
range settings. Writes logs/combination/<run-id>/. Same options as `taskmp study combination`.
"""

from taskmp_drake.cli.study import script_main

STUDY = "combination"
main = script_main(STUDY, __doc__, run_if=__name__)  # run as a script: parse, run and exit
