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

The per-iteration table runs TaskMP with ``low_rank=False`` (the synthetic W carry 1e-3 noise, so
they are full-rank anyway): the ratio is the EM code's own speed, no projection.

Two more tables fit both on real demonstrations, Task1 then Task2 (500 train / 100 test,
``generate_demos``; cached after the first run), each to its own convergence rule: TaskMP as the
studies use it (``standardize=True, reg_covar=3e-2``, default ``init_params="kmeans"`` on the
standardised [x, w]; its default ``low_rank=True`` fits in the span of the demonstrations,
exactly), beside it with ``init_params="kmeans_x"`` (k-means on x alone, the earlier default) and
with ``low_rank=False``; scikit-learn's ``GaussianMixture(full, reg_covar=3e-2)`` on the joint
[x, w] standardised with the same transform. It prints the fit CPU times, their ratio, the
held-out mean log p(w|x) in original units (for the joint GMM: log p(x, w) - log p(x)) and the
test-cycle MSE (Eq. 33) of each model's best-component prediction (for the GMM its conditional
mean E[w | x, k] of the most probable k). The GMM is run twice: with its own default tol = 1e-3
(it then stops after a few iterations) and with TaskMP's tol = 1e-5; the speed ratio is against
the latter (equal stopping rules). A last line per task says, per K, whether the default TaskMP
is >= 10x faster at equal or better log p and MSE than both GMM runs.

    python benchmarks/bench_taskmp.py            # K in 5 20 50 110, both shapes; Task1/Task2 fits
    python benchmarks/bench_taskmp.py --quick    # K in 5 20, fewer iterations
    python benchmarks/bench_taskmp.py --no-demos # skip the demonstration tables
    python benchmarks/bench_taskmp.py --no-iterations --demo-ks   # only the product-in-span timing
"""

import argparse
import time
import warnings

import numpy as np
from scipy.special import logsumexp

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
    parser.add_argument("--no-demos", action="store_true", help="skip the Task1 demonstration fits")
    parser.add_argument("--no-iterations", action="store_true", help="skip the per-iteration table")
    parser.add_argument("--demo-ks", type=int, nargs="*", default=[5, 20, 50],
                        help="K list of the Task1 demonstration fits")
    args = parser.parse_args()
    pin_blas_threads(1)
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    warnings.simplefilter("ignore", ConvergenceWarning)
    warnings.filterwarnings("ignore", message=".*lost all responsibility")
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
    for name, dx, n_joints in () if args.no_iterations else (("Task2 D=73", 3, 7), ("Task1 D=202", 2, 20)):
        X_all, W_all = make_data(600, dx, n_joints)
        X, W, Xt, Wt = X_all[:500], W_all[:500], X_all[500:], W_all[500:]
        Z = np.hstack([X, W])
        for K in ks:
            (ours_t, skl_t), (ours, skl) = per_iteration(
                [
                    lambda m: TaskMP(n_components=K, tol=0.0, max_iter=m, random_state=0, low_rank=False),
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

    if not args.no_demos:
        d = demo_fits("task1", args.demo_ks, args.repeats)
        demo_fits("task2", args.demo_ks, args.repeats)
        product_span(d, args.repeats)


def gmm_conditional(gmm, X, dx):
    """log p(x) of the x-marginal and every component's E[w | x, k] of a joint GaussianMixture.

    Returns
    -------
    log_px : ndarray, shape (n,)
    log_post : ndarray, shape (n, K)
        log p(k | x).
    cond_means : ndarray, shape (n, K, dw)
    """
    from scipy.stats import multivariate_normal

    K = gmm.n_components
    lj = np.column_stack([
        np.log(gmm.weights_[k]) + multivariate_normal(gmm.means_[k, :dx], gmm.covariances_[k, :dx, :dx]).logpdf(X)
        for k in range(K)
    ]).reshape(X.shape[0], K)
    log_px = logsumexp(lj, axis=1)
    cm = np.empty((X.shape[0], K, gmm.means_.shape[1] - dx))
    for k in range(K):
        S = gmm.covariances_[k]
        gain = np.linalg.solve(S[:dx, :dx], S[:dx, dx:])  # (dx, dw) = Sxx^-1 Sxw
        cm[:, k] = gmm.means_[k, dx:] + (X - gmm.means_[k, :dx]) @ gain
    return log_px, lj - log_px[:, None], cm


def demo_fits(task, ks, repeats):
    """TaskMP vs sklearn GaussianMixture fitted on one task's demonstrations (module docstring).

    Returns the demonstration set (for :func:`product_span`).
    """
    from sklearn.mixture import GaussianMixture

    from taskmp_drake import demos, evaluation

    d = demos.generate_demos(task, 600, seed=0, progress=False)
    X, W, Xt, Wt = d.X[:500], d.W[:500], d.X[500:], d.W[500:]
    dx, dw = X.shape[1], W.shape[1]
    # TaskMP's standardize transform, applied by hand for the joint GMM
    mx, sx = X.mean(0), X.std(0)
    mw, s = W.mean(0), float(np.sqrt(np.mean(W.var(0))))
    Z = np.hstack([(X - mx) / sx, (W - mw) / s])
    Xts = (Xt - mx) / sx
    log_jac_w = -dw * np.log(s)  # log p(w|x) = log p(w'|x') + this
    print()
    print(f"{task} demonstrations: 500 train / 100 test, dx = {dx}, dw = {dw}, numerical rank "
          f"{np.linalg.matrix_rank(W - W.mean(0))}; fit CPU seconds (min of {repeats}), each to its "
          "own convergence rule")
    header = (f"{'K':>4} {'model':>25} {'fit cpu-s':>9} {'iters':>5} {'skl(1e-5)/this':>14} "
              f"{'test log p(w|x)':>15} {'test-cycle MSE':>14}")
    print(header)
    print("-" * len(header))
    verdicts = []
    for K in ks:
        rows = []
        for label, kw in (
            ("TaskMP (default)", {}),
            ("TaskMP init=kmeans_x", dict(init_params="kmeans_x")),
            ("TaskMP low_rank=False", dict(low_rank=False)),
        ):
            t, m = _best_time(lambda: TaskMP(K, reg_covar=3e-2, standardize=True, random_state=0,
                                             **kw).fit(X, W), repeats)
            ll = float(np.mean(m.log_likelihood(Xt, Wt)))
            err = float(evaluation.mse(d.task, d.basis, m.predict(Xt), Xt))
            rows.append((label, t, m.n_iter_, ll, err))
        for label, tol in (("sklearn tol=1e-3 (its)", 1e-3), ("sklearn tol=1e-5 (ours)", 1e-5)):
            t, g = _best_time(lambda: GaussianMixture(K, covariance_type="full", reg_covar=3e-2, tol=tol,
                                                        max_iter=200, random_state=0).fit(Z), repeats)
            log_px, log_post, cm = gmm_conditional(g, Xts, dx)
            ll = float(np.mean(g.score_samples(np.hstack([Xts, (Wt - mw) / s])) - log_px)) + log_jac_w
            best = np.argmax(log_post, axis=1)
            Wp = cm[np.arange(len(Xt)), best] * s + mw
            err = float(evaluation.mse(d.task, d.basis, Wp, Xt))
            rows.append((label, t, g.n_iter_, ll, err))
        t_skl = rows[-1][1]
        for label, t, it, ll, err in rows:
            print(f"{K:>4} {label:>25} {t:9.3f} {it:>5} {t_skl / t:14.1f} {ll:15.2f} {err:14.3e}", flush=True)
        ours, gmm = rows[0], rows[-1]
        # the target: >= 10x faster at equal or better held-out log p and test-cycle MSE
        # (against both stopping rules of the GMM)
        met = (gmm[1] / ours[1] >= 10 and ours[3] >= max(rows[3][3], gmm[3])
               and ours[4] <= min(rows[3][4], gmm[4]))
        verdicts.append(f"K={K}: {gmm[1] / ours[1]:.1f}x, log p {ours[3]:.2f} vs "
                        f"{max(rows[3][3], gmm[3]):.2f}, MSE {ours[4]:.2e} vs {min(rows[3][4], gmm[4]):.2e} "
                        f"{'met' if met else 'MISSED'}")
    scope = "issue 14's target" if task == "task1" else "Task1's target, shown for comparison"
    print(f"{task} against {scope} (default TaskMP >= 10x faster than GaussianMixture(tol=1e-5), "
          "log p and MSE equal or better than either GMM run): " + "; ".join(verdicts))
    return d


def product_span(d, repeats):
    """A 9 x 9 split product on the Task1 demonstrations: pair Gaussians in the factors' common
    span (TaskMP's low_rank) against the same factors with the span structure hidden."""
    from taskmp_drake.product import ProductTaskMP

    X, W = d.X[:500], d.W[:500]
    prod = ProductTaskMP(n_components=[9, 9], random_state=0,
                         taskmp_params=dict(reg_covar=3e-2, standardize=True)).fit(X, W)
    bases = [f.weight_basis_ for f in prod.factors_]
    for f in prod.factors_:
        f.weight_basis_ = None
    t_full, full = _best_time(lambda: ProductTaskMP(prod.factors_, split=[[0], [1]]).fit(), repeats)
    for f, V in zip(prod.factors_, bases):
        f.weight_basis_ = V
    t_span, span = _best_time(lambda: ProductTaskMP(prod.factors_, split=[[0], [1]]).fit(), repeats)
    e_full, lf = _best_time(lambda: full.expert_log_prob(X, W), repeats)
    e_span, ls = _best_time(lambda: span.expert_log_prob(X, W), repeats)
    rel = float(np.max(np.abs(ls - lf) / np.maximum(1.0, np.abs(lf))))
    print(f"\nProduct 9 x 9 (81 pairs) on the Task1 demonstrations, span p = {bases[0].shape[1]} of "
          f"dw = {bases[0].shape[0]}: build {t_span * 1e3:.1f} ms vs {t_full * 1e3:.1f} ms full "
          f"({t_full / t_span:.0f}x), expert_log_prob(500 points) {e_span * 1e3:.1f} ms vs "
          f"{e_full * 1e3:.1f} ms ({e_full / e_span:.0f}x); max relative difference {rel:.1e}")


def _best_time(fn, repeats):
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t0)
    return best, out


if __name__ == "__main__":
    main()
