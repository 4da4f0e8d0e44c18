"""``taskmp demo``: fit a ProMP to sampled 7-joint trajectories (no Drake), condition it, print it.

The numbers come from :func:`taskmp_drake.quickdemo.summarise`; this module only parses the
options and prints, and loads numpy and the estimators only when the demo runs (not for
``--help``).
"""


def _row(label, values):
    return f"  {label:<22}" + " ".join(f"{v:+7.3f}" for v in values)


def add_arguments(parser):
    """Options of ``taskmp demo``."""
    parser.add_argument("--n-demos", type=int, default=50, help="number of demonstrations (>= 2)")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the demonstrations")
    parser.add_argument("--n-basis", type=int, default=12, help="Gaussian basis functions per joint")


def run(args):
    """Run the demo and print its report; returns 0."""
    import numpy as np

    from taskmp_drake.quickdemo import N_JOINTS, T_VIA, summarise

    r = summarise(args.n_demos, args.seed, args.n_basis)
    k_via = int(np.argmin(np.abs(r["t_probe"] - T_VIA)))
    print(f"ProMP on {args.n_demos} demonstrations of a {N_JOINTS}-joint arm, q(t) = s(t) q_v")
    print(f"  {r['basis']}, {N_JOINTS * r['basis'].n_basis} weights")
    print(f"  fit residual: rms {r['fit_rms']:.2e} rad, max {r['fit_max']:.2e} rad")
    print("learned marginal, mean +- std of q per joint (rad):")
    for k, tk in enumerate(r["t_probe"]):
        print(f"  t={tk:4.2f} " + " ".join(f"{m:+.3f}+-{s:.3f}" for m, s in zip(r["mean"][k], r["std"][k])))
    print(f"at t={T_VIA} against the sampled via postures:")
    print(_row("ProMP mean", r["mean"][k_via]))
    print(_row("sample mean of q_v", r["qv_sample_mean"]))
    print(_row("ProMP std", r["std"][k_via]))
    print(_row("sample std of q_v", r["qv_sample_std"]))
    print(f"conditioned on q({T_VIA}) = mean + 1.5 std (exact via-point):")
    print(_row("target", r["q_new"]))
    print(_row("conditioned mean", r["cond_mean"][k_via]))
    for k, tk in enumerate(r["t_probe"]):
        if k != k_via:
            print(_row(f"t={tk:4.2f} std after", r["cond_std"][k]))
    print(f"  max |conditioned mean - s(t) q_new| over t in {', '.join(f'{x:g}' for x in r['t_probe'])}: {r['cond_err_max']:.2e} rad")
    return 0
