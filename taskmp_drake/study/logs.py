"""Rows, curves and example motions of a study -> the run's Rerun / MCAP logs (``RunLog``)."""

import numpy as np
from taskmp_drake import plotting
from taskmp_drake.study import data


def strip_artefacts(rows):
    """Rows without their ``artefacts`` (the arrays kept for logs and figures)."""
    return [{k: v for k, v in r.items() if k != "artefacts"} for r in rows]


def cell(log, rows):
    """Log the rows of one finished cell: MCAP ``/results`` and ``/training/loglik``.

    Called once per finished cell as the sweep goes. A ``RunLog`` with its own ``cell(rows)``
    method (per-cell Rerun writes) gets the rows handed over instead.
    """
    if hasattr(log, "cell"):
        return log.cell(rows)
    for r in rows:
        art = r.get("artefacts") or {}
        msg = {k: v for k, v in strip_artefacts([r])[0].items() if not isinstance(v, (dict, list))}
        log.log_json("/results", msg)
        if "loglik" in art and len(art["loglik"]):
            log.log_json("/training/loglik", {
                "task": r["task"], "method": r["method"], "n_components": r["n_components"],
                "trial": r["trial"], "loglik": np.asarray(art["loglik"], dtype=float)})


def curves(log, entity, curve_list, timeline="n_components"):
    for c in curve_list:
        if c["x"].size:
            name = c["label"].replace(" ", "_").replace("/", "_")
            log.log_scalars(f"{entity}/{name}", c["x"].astype(int), c["mean"], timeline=timeline,
                            names=[c["label"]])


def _motions(task, basis, W_desired, W_achieved, times):
    out = []
    for wd, wa in zip(W_desired, W_achieved):
        qd = basis.trajectories(times, wd, task.n_links)  # (T, n)
        qa = basis.trajectories(times, wa, task.n_links)
        # (T, points, 2) planar, (T, points, 3) spatial: the arm's skeleton (Task.link_points)
        out.append((qd, qa, task.link_points(qd), task.link_points(qa)))
    return out


def _targets(task, x):
    """Task-space target points (m, 2) or (m, 3) to draw for a task variable x (or None)."""
    pts = task.target_points(x)
    return pts if len(pts) else None


def _side(points):
    """Points for the 2-D figure: planar as they are, spatial as the side view (x, z)."""
    return None if points is None else (points[..., [0, 2]] if points.shape[-1] == 3 else points)


def examples(log, run_dir, cfg, rows, method, cache_dir=None, n_times=50):
    """Arm motions (desired vs achieved), per-point task errors and joint trajectories of a few
    test points, for the trial-0 test row of ``method`` at its best K, per task.

    Returns
    -------
    figures : list of Path
    """

    figures = []
    times = np.linspace(0.0, 1.0, n_times)
    for task_name in cfg.tasks:
        cand = [r for r in rows if r["task"] == task_name and r["method"] == method
                and r["split"] == "test" and r["trial"] == 0 and r.get("artefacts")
                and "example_weights" in r["artefacts"]]
        if not cand:
            continue
        best = min(cand, key=lambda r: r["mse"])
        test = data.load_demos(task_name, best["n_test"], best["test_seed"], cfg.demo_options(),
                          cache_dir)
        task, basis = test.task, test.basis
        art = best["artefacts"]
        Wa = np.asarray(art["example_weights"], dtype=float)
        k = Wa.shape[0]
        base = f"{task_name}/{method.replace('/', '_')}/K{best['n_components']}"
        fig_motions = []
        for i, (qd, qa, pd, pa) in enumerate(_motions(task, basis, test.W[:k], Wa, times)):
            log.log_arm_motion(f"arm/{base}/point{i}", times, pd, pa, target=_targets(task, test.X[i]))
            log.log_joint_trajectories(f"/joints/{task_name}/desired", times, qd,
                                       extra=[{"test_index": i, "x": test.X[i], "method": "demonstration"}])
            log.log_joint_trajectories(f"/joints/{task_name}/achieved", times, qa,
                                       extra=[{"test_index": i, "x": test.X[i], "method": method,
                                               "n_components": best["n_components"]}])
            iv = int(np.argmin(np.abs(times - task.via_time)))
            fig_motions.append({"label": f"test point {i}: x = {np.round(test.X[i], 2).tolist()}",
                                "desired": _side(pd[:iv + 1]), "achieved": _side(pa[:iv + 1]),
                                "target": _side(_targets(task, test.X[i]))})
        spatial = task.link_points(np.zeros(task.n_links)).shape[-1] == 3
        # spatial tasks: the first three task coordinates are 3-D (ee position or rotation vector)
        log.log_task_errors(f"errors/{base}", test.X, np.asarray(art["achieved"], dtype=float),
                            dims=3 if spatial and test.X.shape[1] >= 3 else 2)
        figures.append(plotting.figure_arm_motions(
            run_dir / f"arm_{task_name}.png", fig_motions,
            f"{task_name}: {method}, K = {best['n_components']} (posture at t_v; grey demo, blue model"
            f"{'; side view, vertical axis z' if spatial else ''})"))
    return figures
