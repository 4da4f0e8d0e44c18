"""Time per EM iteration of TaskMP against scikit-learn's GaussianMixture(full) on the joint [x, w].

Both run in this one process with BLAS pinned to one thread (printed below), on the same
*synthetic* data shaped like the thesis's tasks: N = 500 training points, Task2-like dx = 3,
dw = 70 (7 joints x 10 basis functions, D = 73) and Task1-like dx = 2, dw = 200 (20 x 10, D = 202).
W is built like a min-norm demonstration: a smooth nonlinear posture q_v(x) with a branch jump,
times a fixed basis profile per joint (so W spans only d_q of dw dimensions), plus 1e-3 noise.

Time per iteration is (min t(m2 iterations) - min t(m1 iterations)) / (m2 - m1) over ``--repeats``
interleaved runs, for each estimator, where t is the process CPU time of a fit (robust on a shared
machine, since BLAS runs on one thread); the difference cancels k-means initialisation and set-up.
Both use tol = 0 so they run exactly that many iterations.

It also reports held-out prediction MSE in w-space (100 test points) beside ours, for models fitted
with the same m2 iterations: Gaussian mixture regression (the conditional mean E[w|x]) of the
scikit-learn joint GMM, evaluated with ``gmr`` (a peer users would pick), and gmr's own EM
(``gmr.GMM.from_samples``, k-means++ init) for K <= --gmr-max-k (its EM is slower). The task-space
test-cycle MSE (Eq. 33) needs the arms/demos pipeline and is not measured here.

    python benchmarks/bench_taskmp.py            # K in 5 20 50 110, both shapes
    python benchmarks/bench_taskmp.py --quick    # K in 5 20, fewer iterations
"""

import argparse
import time
import warnings

import numpy as np

import taskmp_drake  # noqa: F401  (pins BLAS to one thread on import)
from taskmp_drake._threads import blas_info, pin_blas_threads
from taskmp_drake.taskmp import TaskMP


def make_data(n, dx, n_joints, n_basis=10, noise=1e-3, seed=0):
    """Synthetic min-norm-like demonstrations.

    Returns
    -------
    X : ndarray, shape (n, dx)
    W : ndarray, shape (n, n_joints * n_basis)
    """
    rng = np.random.RandomState(seed)
    X = rng.uniform(-1.0, 1.0, size=(n, dx))
    A = rng.normal(size=(dx, n_joints))
    B = rng.normal(size=(dx, n_joints))
    branch = np.sign(X[:, :1] - 0.4 * X[:, 1:2] + 0.1)  # a jump along a line in x
    Q = np.tanh(X @ A) + 0.5 * np.sin(2.0 * X @ B) + 0.3 * branch  # (n, n_joints)
    profile = np.exp(-0.5 * ((np.arange(n_basis) - n_basis / 2) / 2.0) ** 2)  # (n_basis,)
    # per joint j: w_j = q_vj * profile (stacked joint-major, as the ProMP weights are)
    W = (Q[:, :, None] * profile[None, None, :]).reshape(n, n_joints * n_basis)
    return X, W + noise * rng.normal(size=W.shape)


def per_iteration(makers, fit_args, m1, m2, repeats):
    """CPU seconds per iteration for several estimators, and their m2-iteration models.

    Per estimator: (min t(m2) - min t(m1)) / (m2 - m1), with t the *process CPU time* of one fit
    (``time.process_time``; with BLAS on one thread it is unaffected by other processes waiting
    for the same cores, unlike wall-clock time). The estimators are interleaved in every repeat
    so that they share the machine's state.

    Parameters
    ----------
    makers : list of callable
        ``make(max_iter) -> unfitted estimator``.
    fit_args : list of tuple
        Positional fit arguments of each estimator.

    Returns
    -------
    seconds : list of float
    models : list
    """
    t_m1 = [np.inf] * len(makers)
    t_m2 = [np.inf] * len(makers)
    models = [None] * len(makers)
    for _ in range(repeats):
        for i, (make, args) in enumerate(zip(makers, fit_args)):
            t0 = time.process_time()
            make(m1).fit(*args)
            t1 = time.process_time()
            models[i] = make(m2).fit(*args)
            t2 = time.process_time()
            t_m1[i], t_m2[i] = min(t_m1[i], t1 - t0), min(t_m2[i], t2 - t1)
    return [(b - a) / (m2 - m1) for a, b in zip(t_m1, t_m2)], models


def gmr_mse(priors, means, covs, X_test, W_test):
    """Held-out w-space MSE of the conditional mean E[w|x] of a joint GMM, evaluated by gmr."""
    import gmr

    g = gmr.GMM(n_components=len(priors), priors=priors, means=means, covariances=covs)
    pred = g.predict(np.arange(X_test.shape[1]), X_test)
    return float(np.mean((pred - W_test) ** 2))


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="K in 5 20 only and fewer iterations")
    parser.add_argument("--ks", type=int, nargs="*", default=None, help="override the K list")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--gmr-max-k", type=int, default=20, help="largest K for gmr's own EM")
    args = parser.parse_args()
    pin_blas_threads(1)
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    warnings.simplefilter("ignore", ConvergenceWarning)
    ks = args.ks or ([5, 20] if args.quick else [5, 20, 50, 110])
    m1, m2 = (2, 10) if args.quick else (5, 20)
    print(blas_info())
    print(f"N = 500 train / 100 test, synthetic min-norm-like data; iterations m1={m1}, m2={m2}")
    header = (
        f"{'shape':>12} {'K':>4} {'TaskMP cpu-ms/it':>16} {'sklearn cpu-ms/it':>17} {'ratio':>6} | "
        f"{'MSE best-exp':>12} {'MSE mix-mean':>12} {'MSE GMR(skl)':>12} {'MSE gmr-EM':>12} "
        f"{'gmr ms/it':>9}"
    )
    print(header)
    print("-" * len(header))
    for name, dx, n_joints in (("Task2 D=73", 3, 7), ("Task1 D=202", 2, 20)):
        X_all, W_all = make_data(600, dx, n_joints)
        X, W, Xt, Wt = X_all[:500], W_all[:500], X_all[500:], W_all[500:]
        Z = np.hstack([X, W])
        for K in ks:
            (ours_t, skl_t), (ours, skl) = per_iteration(
                [
                    lambda m: TaskMP(n_components=K, tol=0.0, max_iter=m, random_state=0),
                    lambda m: GaussianMixture(
                        n_components=K, covariance_type="full", tol=0.0, max_iter=m, reg_covar=1e-6,
                        random_state=0,
                    ),
                ],
                [(X, W), (Z,)],
                m1,
                m2,
                args.repeats,
            )
            mse_best = float(np.mean((ours.predict(Xt) - Wt) ** 2))
            mse_mix = float(np.mean((ours.predict_mixture_mean(Xt) - Wt) ** 2))
            mse_gmr_skl = gmr_mse(skl.weights_, skl.means_, skl.covariances_, Xt, Wt)
            mse_gmr_own, gmr_t = float("nan"), float("nan")
            if K <= args.gmr_max_k:
                import gmr

                try:
                    t0 = time.process_time()
                    g = gmr.GMM(n_components=K, random_state=0).from_samples(
                        Z, R_diff=0.0, n_iter=m2, init_params="kmeans++"
                    )
                    gmr_t = (time.process_time() - t0) / m2  # includes its k-means++ init
                    mse_gmr_own = gmr_mse(g.priors, g.means, g.covariances, Xt, Wt)
                except (np.linalg.LinAlgError, ValueError) as exc:  # singular joint covariances
                    print(f"  gmr EM failed at K={K}: {type(exc).__name__}: {exc}")
            print(
                f"{name:>12} {K:>4} {ours_t * 1e3:16.1f} {skl_t * 1e3:17.1f} "
                f"{ours_t / skl_t:6.2f} | "
                f"{mse_best:12.3e} {mse_mix:12.3e} {mse_gmr_skl:12.3e} {mse_gmr_own:12.3e} "
                f"{gmr_t * 1e3:9.1f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
