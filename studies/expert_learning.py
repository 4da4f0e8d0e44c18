"""Expert learning of the product of mixtures on Task1 (thesis Fig. 17, 18).

The learned product (cholesky and convex M-steps) against its naive initialisation, evaluated with
the best-pair oracle and with its Gaussian gating, and the log-likelihood per EM iteration. Writes
logs/expert-learning/<run-id>/. Same options as `taskmp study expert-learning`.
"""

from taskmp_drake.cli.study import script_main

STUDY = "expert-learning"
main = script_main(STUDY, __doc__, run_if=__name__)  # run as a script: parse, run and exit
