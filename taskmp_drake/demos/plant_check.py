"""The Drake plant check: every via constraint rebuilt from the ``MultibodyPlant``'s kinematics.

An independent check of the demonstrations: neither the solver's numpy kinematics nor its residual
code is used (stage 4 of the package docstring of :mod:`taskmp_drake.demos`).
"""

import numpy as np
from numpy.typing import ArrayLike

from taskmp_drake._checks import as_float_array
from taskmp_drake.arms import PlanarArm
from taskmp_drake.demos.profile import profile_range, rest_posture
from taskmp_drake.tasks import PLANT_QUANTITIES, Task

#: Drake check: a demo is verified when the via-constraint residual rebuilt from Drake's
#: ``MultibodyPlant`` (:func:`drake_residual_error`) is at most this
DRAKE_TOL = 1e-9
#: The whole motion may exceed the plant's own joint limits by at most this (rad)
PLANT_LIMIT_TOL = 1e-10


def _plant_rows(task):
    """The task's :meth:`~taskmp_drake.tasks.Task.plant_constraints`, checked: one row per
    residual row, each one this check can rebuild (``TypeError`` naming the row otherwise)."""
    rows = tuple(task.plant_constraints())
    names = task.constraint_names
    if len(rows) != len(names):
        raise TypeError(f"{task.name} declares {len(rows)} plant rows for its {len(names)} "
                        "constraint rows")
    for name, (quantity, point, target) in zip(names, rows):
        point_ok = point == "ee" or (isinstance(point, int) and point >= 1)
        target_ok = target == "x_c" or (isinstance(target, int) and 0 <= target < task.dim)
        if quantity not in PLANT_QUANTITIES or not point_ok or not target_ok:
            raise TypeError(f"no Drake residual for the row {name!r} of {task.name}")
    return rows


def drake_residual_error(task: Task, Q: ArrayLike, X: ArrayLike) -> np.ndarray:
    """Largest via-constraint residual of every posture, rebuilt from Drake's plant.

    The independent check of the demonstrations. The solver's residual is numpy code (each
    task's residual on :func:`~taskmp_drake.arms.planar_tip_kinematics` or the spatial arm's
    ``KinematicChain``); here neither is used: every posture is set in a context of the task's
    ``MultibodyPlant``, the points and frames its rows name (the task's own declaration,
    :meth:`~taskmp_drake.tasks.Task.plant_constraints`) come from Drake's forward kinematics,
    and each row is rebuilt as
    plant value minus target (the line ``task.x_c`` or a column of X). A link tip is the body
    pose applied to ``(L, 0, 0)``; a planar angle is the body x axis' angle, unwrapped by the
    whole turns of the summed joint angles (a pose cannot show them); rotation-vector rows are
    Drake's ``RotationMatrix.ToAngleAxis`` of ``R_nom^T R_ee`` (angle times axis).

    Parameters
    ----------
    task : Task
        Its :meth:`~taskmp_drake.tasks.Task.plant_constraints` name the rows to rebuild.
    Q : array_like, shape (N, n_links)
        Via postures; rows with non-finite entries are allowed (reported as ``inf``).
    X : array_like, shape (N, dim)
        Task variables, the targets of the rows that name a column.

    Returns
    -------
    err : ndarray, shape (N,)
        ``max |r|`` per posture; ``inf`` where a posture is not finite.
    """
    Q = as_float_array("Q", Q, ndim=2, shape=(None, task.n_links), allow_nonfinite=True)
    X = as_float_array("X", X, ndim=2, shape=(len(Q), task.dim))
    rows = _plant_rows(task)
    finite = np.all(np.isfinite(Q), axis=1)
    Q = np.where(finite[:, None], Q, 0.0)  # evaluated at 0, reported as inf below
    arm = task.arm
    plant = arm.plant
    context = plant.CreateDefaultContext()
    N, n = Q.shape
    planar = isinstance(arm, PlanarArm)
    points = sorted({n if p == "ee" else p for _, p, _ in rows}) if planar else ["ee"]
    if planar:
        bodies = [plant.GetBodyByName(f"link_{k}") for k in points]
        M = np.empty((N, len(bodies), 4, 4))  # world poses of the named link bodies
        for i, q in enumerate(Q):
            plant.SetPositions(context, q)
            for j, body in enumerate(bodies):
                M[i, j] = plant.EvalBodyPoseInWorld(context, body).GetAsMatrix4()
        tip = M[..., :3, 3] + arm.link_length * M[..., :3, 0]  # (N, points, 3)
        angle = np.arctan2(M[..., 1, 0], M[..., 0, 0])
        turns = np.round((np.cumsum(Q, axis=1)[:, np.array(points) - 1] - angle) / (2 * np.pi))
        values = {"x": tip[..., 0], "y": tip[..., 1], "phi": angle + 2 * np.pi * turns}
    else:
        from pydrake.math import RotationMatrix

        frame = plant.GetFrameByName(arm.ee_frame_name)
        R_nom_T = RotationMatrix(np.asarray(task.nominal_rotation).T)
        pose = np.empty((N, 1, 6))
        for i, q in enumerate(Q):
            plant.SetPositions(context, q)
            X_WE = frame.CalcPoseInWorld(context)
            aa = R_nom_T.multiply(X_WE.rotation()).ToAngleAxis()
            pose[i, 0, :3] = X_WE.translation()
            pose[i, 0, 3:] = aa.angle() * aa.axis()
        values = dict(zip(("x", "y", "z", "rx", "ry", "rz"), np.moveaxis(pose, -1, 0)))
    r = np.empty((N, len(rows)))
    for c, (quantity, point, target) in enumerate(rows):
        if quantity not in values or (not planar and point != "ee"):
            raise TypeError(f"no Drake residual for the row {task.constraint_names[c]!r} of "
                            f"{task.name}")
        at = points.index(n if point == "ee" else point) if planar else 0
        r[:, c] = values[quantity][:, at] - (task.x_c if target == "x_c" else X[:, target])
    err = np.abs(r).max(axis=1)
    return np.where(np.isfinite(err) & finite, err, np.inf)


def motion_within_plant_limits(task, Q, tol=PLANT_LIMIT_TOL):
    """Whether each whole motion ``q_rest + s(t) (q_v - q_rest)`` stays within the limits the
    plant itself reports (``GetPositionLowerLimits`` / ``Upper``), to ``tol``; shape (N,).

    The motion is affine in s, so its extremes are at ``s_min`` and ``s_max``
    (:func:`profile_range`) and the rest posture (s = 0).
    """
    plant = task.arm.plant
    lower = np.asarray(plant.GetPositionLowerLimits()) - tol
    upper = np.asarray(plant.GetPositionUpperLimits()) + tol
    q0 = rest_posture(task)
    q0 = np.zeros(task.n_links) if q0 is None else q0
    ok = np.all((q0 >= lower) & (q0 <= upper)) & np.ones(len(Q), dtype=bool)
    for s in profile_range(task.via_time):
        q = q0 + s * (Q - q0)
        ok &= np.all((q >= lower) & (q <= upper), axis=1)
    return ok
