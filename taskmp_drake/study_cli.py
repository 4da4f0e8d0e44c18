"""Run a study of Sec. 6 and write logs/<study>/<run-id>/ (results.csv, selection, figures,
run.rrd, run.mcap, summary.md).

Studies: single (Fig. 13, 14), combination (Fig. 15, 16 and the training-size check),
expert-learning (Fig. 17, 18), or all (each in turn). Every trial has train, validation and test
sets from disjoint seeds; unfixed hyper-parameters (none) are chosen on validation data; test data
is read only for the final numbers. --quick is a small preset for a first look. Rerunning the
same command resumes: finished cells are skipped. Examples: `taskmp study all --quick`;
`taskmp study single --tasks task2 --components 10 20 50`;
`taskmp study expert-learning --n-train 100 --pca 10`.
"""

# The ``taskmp study`` command lives in ``taskmp_drake.study.cli``; this module keeps the name
# ``taskmp_drake.cli`` and ``studies/*.py`` import.
import sys

from taskmp_drake.study.cli import add_arguments, configs, main, run  # noqa: F401

if __name__ == "__main__":
    sys.exit(main())
