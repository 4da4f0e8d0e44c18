"""The expert-learning study's summary never calls a convex cell global unless every M-step was."""

from types import SimpleNamespace

from taskmp_drake.study.expert_learning import mstep_notes


def _row(K, trial, optimal, steps, split="train", method="convex/best-pair"):
    return {"method": method, "split": split, "n_components": K, "trial": trial,
            "mstep_steps": steps, "mstep_optimal": optimal,
            "mstep_status": "; ".join(["newton: optimal"] * optimal
                                      + ["newton: iteration limit"] * (steps - optimal))}


def test_a_cell_with_a_non_optimal_mstep_is_named_and_not_global():
    cfg = SimpleNamespace(solvers=["convex"])
    rows = [_row(3, 0, 10, 10), _row(3, 1, 9, 10), _row(3, 1, 9, 10, split="test")]
    (line,) = mstep_notes(cfg, rows)
    assert "19 of 20" in line and "NOT the global optimum" in line and "(3, 1)" in line
    assert "(3, 0)" not in line


def test_all_optimal_cells_are_reported_global_and_other_solvers_say_nothing():
    rows = [_row(2, 0, 10, 10), _row(3, 0, 10, 10)]
    (line,) = mstep_notes(SimpleNamespace(solvers=["convex"]), rows)
    assert "20 of 20" in line and "NOT" not in line
    assert mstep_notes(SimpleNamespace(solvers=["cholesky"]), rows) == []
