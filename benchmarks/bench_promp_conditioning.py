"""ProMP via-point conditioning: ``taskmp_drake.ProMP.condition`` against movement_primitives.

Run: ``pip install -e '.[bench]' && python benchmarks/bench_promp_conditioning.py``.

Both libraries get the same weight distribution (fitted by us to random smooth demonstrations on
the same normalised Gaussian basis: movement_primitives' centres and width), in one process with
BLAS pinned to one thread, timed in paired rounds (ours, then theirs) so shared-machine load hits
both alike; the ratio printed is the median of the per-round ratios. Single
via-point: one ``condition`` call against one ``condition_position`` call. K via-points:
movement_primitives conditions on one position at a time, so K chained ``condition_position`` calls
against one ``condition`` call with all K stacked. Before timing, the conditioned means and
covariances of both are compared (they must agree). The printed ratio is ours / theirs (< 1: we
are faster); our call still validates every user argument (times in range, shapes, finite values,
a symmetric PSD via-point covariance).
"""

import argparse
import time

import numpy as np

from taskmp_drake import pin_blas_threads
from taskmp_drake._threads import blas_info
from taskmp_drake.promp import Basis, ProMP


def _paired_rounds(fa, fb, repeats, number):
    """Per round, the mean time of ``number`` calls of A then of B.

    Returns the best (minimum) time of each side and the MEDIAN of the per-round ratios A/B:
    pairing A and B in every round keeps the ratio meaningful when the machine's speed drifts
    (shared cores), and the median is not moved by one lucky or unlucky round.
    """
    ta, tb = [], []
    for _ in range(repeats):
        for out, fn in ((ta, fa), (tb, fb)):
            t0 = time.perf_counter()
            for _ in range(number):
                fn()
            out.append((time.perf_counter() - t0) / number)
    ta, tb = np.array(ta), np.array(tb)
    return ta.min(), tb.min(), float(np.median(ta / tb))


def _case(n_dofs, n_basis, n_via, rng, repeats, number):
    from movement_primitives.promp import ProMP as MPProMP

    theirs = MPProMP(n_dofs, n_basis)
    width = -1.0 / (8.0 * n_basis**2 * np.log(0.7))  # movement_primitives' RBF width (overlap 0.7)
    basis = Basis(n_basis, width=width)
    t = np.linspace(0.0, 1.0, 100)
    # smooth random demos: random weights through the basis plus a little noise
    W = rng.standard_normal((50, n_dofs * n_basis)) @ np.diag(np.linspace(1.0, 0.2, n_dofs * n_basis))
    Y = basis.trajectories(t, W, n_dofs) + 1e-3 * rng.standard_normal((50, 100, n_dofs))
    ours = ProMP.fit(basis, t, Y, reg_covar=1e-6)
    theirs.from_weight_distribution(np.array(ours.mean), np.array(ours.cov))

    times = np.linspace(0.2, 0.8, n_via)
    targets = rng.standard_normal((n_via, n_dofs))
    via_cov = 1e-6 * np.eye(n_dofs)

    def run_ours():
        return ours.condition(times, targets, cov=via_cov)

    def run_theirs():
        p = theirs
        for k in range(n_via):
            p = p.condition_position(targets[k], y_cov=via_cov, t=times[k])
        return p

    a, b = run_ours(), run_theirs()
    scale = max(1.0, float(np.max(np.abs(a.cov))))
    dmean = float(np.max(np.abs(a.mean - b.weight_mean)))
    dcov = float(np.max(np.abs(a.cov - b.weight_cov))) / scale
    t_ours, t_theirs, ratio = _paired_rounds(run_ours, run_theirs, repeats, number)
    return t_ours, t_theirs, ratio, dmean, dcov


def main():
    parser = argparse.ArgumentParser(description="ProMP conditioning against movement_primitives.")
    parser.add_argument("--repeats", type=int, default=31, help="paired timing rounds (A then B)")
    parser.add_argument("--number", type=int, default=100, help="calls per side and round")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random demonstrations")
    args = parser.parse_args()
    pin_blas_threads(1)
    print(blas_info())
    rng = np.random.default_rng(args.seed)
    print(f"{'D':>3} {'B':>3} {'via':>4} {'ours [us]':>10} {'mp [us]':>10} {'ours/mp':>8} "
          f"{'max|dmean|':>11} {'max|dcov|/s':>12}")
    worst = 0.0
    for n_dofs, n_basis in ((7, 10), (20, 10)):
        for n_via in (1, 3):
            to, tt, ratio, dm, dc = _case(n_dofs, n_basis, n_via, rng, args.repeats, args.number)
            worst = max(worst, ratio)
            print(f"{n_dofs:>3} {n_basis:>3} {n_via:>4} {1e6 * to:>10.1f} {1e6 * tt:>10.1f} "
                  f"{ratio:>8.2f} {dm:>11.1e} {dc:>12.1e}")
    print(f"worst median ratio ours/movement_primitives: {worst:.2f} (times: best round of each)")


if __name__ == "__main__":
    main()
