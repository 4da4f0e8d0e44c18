"""Sub-tasks that constrain only their own point, and the goal tasks of their demonstrator.

The thesis's Task1 sub-tasks (``tasks.Task1Y11``, ``tasks.Task1Yee``) keep *both* points on the
line x = x_c and prescribe one height; so every demonstration of either already meets the whole of
Task1 at its own heights (the thesis's setting, kept as it is). Reuse of primitives demonstrated
for *separate* sub-tasks needs sub-tasks that say nothing about the other point. This module adds
them (registered into :data:`taskmp_drake.tasks.TASKS` on import):

* ``task1-y11-point``: tip 11 at (x_c, y_11), the end-effector free; ``task1-yee-point``: the
  end-effector at (x_c, y_ee), tip 11 free (20-link arm, x_c = 8, heights in [-4, 4]).
* ``task3-y7-point``, ``task3-y14-point``, ``task3-yee-point``: one of tips 7, 14 or the
  end-effector at (x_c, y), the other two free (x_c = 5, heights in [-2.5, 2.5]).
* The spatial sub-tasks ``spatial-position`` / ``spatial-orientation`` already constrain only
  their own part of the pose; :data:`POINT_SUB_TASKS` lists them as they are.

and, for the *free secondary goal* demonstrator (``taskmp_drake.subtask_demos``), one goal task
per sub-task: the sub-task plus a goal for every point it leaves free, drawn uniformly from a box
fixed by the arm's reach only (``GOAL_BOX``: Task1 x in [6, 10], y in [-4, 4]; Task3 x in [4, 6],
y in [-2.5, 2.5]) -- never from another sub-task's targets. Goal variables are named ``gx_<tip>``,
``gy_<tip>``. Spatial: ``spatial-position+goal`` (the position plus a random orientation, rotation
vector in [-1, 1]^3, wider than the combined box's [-0.4, 0.4]^3) and ``spatial-orientation+goal``
(the orientation plus a random position in a box wider than the combined one). The goal tasks are
only used to *generate* demonstrations; the recorded set keeps the sub-task's variable alone.

Rows of a planar point task, per target in tip order: ``x_tip - x*``, ``y_tip - y*`` (x* = x_c
for a sub-task's own point, ``gx`` for a goal). Reach: consecutive constrained points, base first,
must be within the chain length between them (every chain has at least two links, so every shorter
distance is reachable); the distances are convex in X, so the box corners suffice
(``_check_ranges``).
"""

import numpy as np

from taskmp_drake import tasks as T
from taskmp_drake.kinematics import planar_fk, planar_tip_kinematics

__all__ = ["POINT_SUB_TASKS", "GOAL_TASKS", "GOAL_BOX", "PointTask"]

#: Box (x range, y range) of the free points' random goals per composed task (from reach alone).
GOAL_BOX = {"task1": ((6.0, 10.0), (-4.0, 4.0)), "task3": ((4.0, 6.0), (-2.5, 2.5))}


class PointTask(T._OnVerticalLine):
    """Some link tips of a planar arm at prescribed points; nothing else is constrained.

    Subclasses set ``targets``: a tuple of ``(tip, label, own)`` in tip order, ``tip`` the 0-based
    tip index (``-1`` = the end-effector), ``own`` True for a point on the line x = x_c at a
    prescribed height (variable ``y_<label>``), False for a free goal point (variables
    ``gx_<label>``, ``gy_<label>``).
    """

    targets = ()
    family = None  # "task1" or "task3": the goal box and the combined task this sub-task is of

    # ------------------------------------------------------------------ names
    def _per_target(self, part):
        """One per-target piece, concatenated over the targets in tip order.

        ``part``: ``"variables"`` (``y_<label>`` of an own point, ``gx_<label>``, ``gy_<label>``
        of a goal), ``"units"``, ``"rows"`` (the constraint names) or ``"mirror"`` (the signs of
        the variables under reflection about the x axis: heights and goal y flip, goal x stays).
        """
        out = []
        for _, label, own in self.targets:
            if own:
                pieces = {"variables": (f"y_{label}",), "units": ("m",), "mirror": (-1.0,),
                          "rows": (f"x_{label} - x_c", f"y_{label} - y_{label}*")}
            else:
                pieces = {"variables": (f"gx_{label}", f"gy_{label}"), "units": ("m", "m"),
                          "mirror": (1.0, -1.0),
                          "rows": (f"x_{label} - gx_{label}", f"y_{label} - gy_{label}")}
            out += pieces[part]
        return tuple(out)

    variable_names = property(lambda self: self._per_target("variables"))
    units = property(lambda self: self._per_target("units"))
    constraint_names = property(lambda self: self._per_target("rows"))
    _mirror_signs = property(lambda self: np.array(self._per_target("mirror")))

    @property
    def tips(self):
        return tuple(self.n_links - 1 if t < 0 else t for t, _, _ in self.targets)

    def _rows(self):
        return tuple((tip, c) for tip in self.tips for c in (0, 1))

    # ------------------------------------------------------------------ targets
    def _target_xy(self, X):
        """Target points (..., k, 2) of the targets from X (..., dim)."""
        cols, j = [], 0
        for _, _, own in self.targets:
            if own:
                cols.append(np.stack(np.broadcast_arrays(self.x_c, X[..., j]), axis=-1))
                j += 1
            else:
                cols.append(X[..., j:j + 2])
                j += 2
        return np.stack(cols, axis=-2)

    def _evaluate(self, q, X, jacobian):
        P, J, _ = planar_tip_kinematics(q, self.link_length, list(self.tips))
        r = P - self._target_xy(X)
        r = r.reshape(r.shape[:-2] + (2 * len(self.targets),))
        return r, (J.reshape(J.shape[:-3] + (2 * len(self.targets), self.n_links))
                   if jacobian else None)

    def _achieved(self, q):
        points, _ = planar_fk(q, self.link_length)
        out = []
        for tip, (_, _, own) in zip(self.tips, self.targets):
            p = points[..., tip + 1, :]
            out += [p[..., 1:2]] if own else [p]
        return np.concatenate(out, axis=-1)

    def target_points(self, x):
        return self._target_xy(self._check_x(x))

    # ------------------------------------------------------------------ reach
    def _reachable(self, X):
        P = self._target_xy(X)  # (..., k, 2), tips in increasing order
        base = np.zeros(P.shape[:-2] + (1, 2))
        gaps = np.linalg.norm(np.diff(np.concatenate([base, P], axis=-2), axis=-2), axis=-1)
        chains = np.diff(np.concatenate([[-1], self.tips])) * self.link_length
        return np.all(gaps <= chains + T.base.REACH_TOL, axis=-1)

    def _check_ranges(self):
        tips = np.array(self.tips)
        if np.any(np.diff(tips) <= 0):
            raise ValueError(f"{self.name}: targets must be in increasing tip order")
        if np.any(np.diff(np.concatenate([[-1], tips])) < 2):
            raise ValueError(f"{self.name} needs at least two links before every constrained tip")
        corners = self._corners()
        ok = self._reachable(corners)
        if not np.all(ok):
            self._raise_unreachable(corners, ok, f"points of tips {[t + 1 for t in tips]}")


def _point_class(name, family, targets, n_links, min_links, x_c, heights):
    """A registered PointTask subclass (``heights``: the own points' range)."""
    (gx, gy) = GOAL_BOX[family]
    ranges = {}
    for _, label, own in targets:
        if own:
            ranges[f"y_{label}"] = heights
        else:
            ranges[f"gx_{label}"], ranges[f"gy_{label}"] = gx, gy
    doc = (f"{family} point sub-task ``{name}``: " + ", ".join(
        (f"tip {label} at (x_c, y_{label})" if own else f"tip {label} at a goal (gx_{label}, gy_{label})")
        for _, label, own in targets) + "; every other point free.")
    cls_name = "".join(part.capitalize() for part in name.replace("+", "-").split("-"))
    return type(cls_name, (PointTask,), {
        "name": name, "family": family, "targets": tuple(targets), "default_n_links": n_links,
        "min_links": min_links, "default_x_c": x_c, "default_ranges": ranges, "__doc__": doc,
        "__module__": __name__})


_FAMILIES = {
    # family: (tips as (index, label), n_links, min_links, x_c, height range)
    "task1": (((T.LINK_11, "11"), (-1, "ee")), 20, T.LINK_11 + 3, 8.0, (-4.0, 4.0)),
    "task3": (((6, "7"), (13, "14"), (-1, "ee")), 20, 16, 5.0, (-2.5, 2.5)),
}

#: Per composed task: the point sub-tasks in the column order of its task variable.
POINT_SUB_TASKS = {}
#: Per point sub-task: the goal task its free-secondary-goal demonstrator solves.
GOAL_TASKS = {}
_CLASSES = {}
for _family, (_tips, _n, _min, _xc, _h) in _FAMILIES.items():
    _subs = []
    for _i, (_tip, _label) in enumerate(_tips):
        _sub = f"{_family}-y{_label}-point"
        _CLASSES[_sub] = _point_class(_sub, _family, [(_tip, _label, True)], _n, _min, _xc, _h)
        _goal = f"{_sub}+goal"
        _CLASSES[_goal] = _point_class(_goal, _family, [(t, lab, t == _tip) for t, lab in _tips],
                                       _n, _min, _xc, _h)
        GOAL_TASKS[_sub] = _goal
        _subs.append(_sub)
    POINT_SUB_TASKS[_family] = tuple(_subs)


class SpatialPositionGoal(T.SpatialPose):
    """Goal task of ``spatial-position``'s free-secondary-goal demonstrator: the position of the
    sub-task's box plus a random orientation from a wide range (rotation vector in [-1, 1]^3)."""

    name = "spatial-position+goal"

    @property
    def default_ranges(self):
        box = T.spatial_task_space(self.arm)[1]
        return {**{k: box[k] for k in ("x", "y", "z")},
                "rx": (-1.0, 1.0), "ry": (-1.0, 1.0), "rz": (-1.0, 1.0)}


class SpatialOrientationGoal(T.SpatialPose):
    """Goal task of ``spatial-orientation``'s free-secondary-goal demonstrator: the orientation of
    the sub-task's box plus a random position from a box wider than the combined task's."""

    name = "spatial-orientation+goal"
    #: the iiwa14's wider position box (other arms: their derived workspace box)
    _IIWA_POSITION = {"x": (0.55, 0.75), "y": (-0.25, 0.25), "z": (0.3, 0.6)}

    @property
    def default_ranges(self):
        box = T.spatial_task_space(self.arm)[1]
        position = self._IIWA_POSITION if self.model == "iiwa14" else \
            {k: box[k] for k in ("x", "y", "z")}
        return {**position, **{k: box[k] for k in ("rx", "ry", "rz")}}


POINT_SUB_TASKS["spatial-pose"] = T.SUB_TASKS["spatial-pose"]
GOAL_TASKS.update({"spatial-position": SpatialPositionGoal.name,
                   "spatial-orientation": SpatialOrientationGoal.name})
_CLASSES.update({c.name: c for c in (SpatialPositionGoal, SpatialOrientationGoal)})
for _name, _cls in _CLASSES.items():
    if _name in T.TASKS and T.TASKS[_name] is not _cls:
        raise RuntimeError(f"task name {_name!r} is registered twice")
    T.TASKS[_name] = _cls
    globals()[_cls.__name__] = _cls  # module attributes: the classes pickle (worker processes)
