"""The Task3 family: several link tips of the 20-link arm on the line x = x_c (three sub-tasks)."""

import numpy as np

from taskmp_drake.arms import planar_fk, planar_tip_kinematics
from taskmp_drake.tasks.base import REACH_TOL, TASKS, PlantRow
from taskmp_drake.tasks.planar import _OnVerticalLine

class _LineTipsTask(_OnVerticalLine):
    """Several link tips of a planar arm on the vertical line x = x_c, some heights prescribed.

    Every tip in :attr:`tips` keeps its x coordinate at ``x_c`` (one residual row each); the tips
    listed in ``prescribed`` also get a prescribed height (a task variable, one more row each).
    Rows per tip, in tip order: ``x_a - x_c`` then, if prescribed, ``y_a - y_a*``.

    Reach: all constrained points lie on one vertical line, so consecutive constrained tips are
    ``|y_b - y_a|`` apart. A chain of at least two links reaches every distance from zero to its
    length (every segment here has at least two links, ``min_links``), so a target is reachable
    exactly when the first tip is within ``seg_0`` of the base, ``|(x_c, y_first)| <= seg_0``, and
    every later prescribed height differs from the previous prescribed one by at most the length
    of the chain between them (the free tips in between sit on the line, anywhere in reach; free
    tips after the last prescribed one fold back). For the first prescribed tip this means
    ``|y| <= sqrt(seg_0^2 - x_c^2) + (links between tip 1 and it)``.
    """

    tip_names = ()
    prescribed = ()  # indices into ``tips`` whose heights are the task variables
    _mirror_signs = -1.0
    default_x_c = 5.0

    @property
    def tips(self):
        """0-based indices of the constrained tips (the last is the end-effector)."""
        return self._fixed_tips + (self.n_links - 1,)

    def _segments(self):
        """Chain lengths base -> tip 0 -> tip 1 -> ..., shape (len(tips),)."""
        t = np.array(self.tips)
        return np.diff(np.concatenate([[-1], t])) * self.link_length

    def _rows(self):
        rows = []
        for i, tip in enumerate(self.tips):
            rows.append((tip, 0))
            if i in self.prescribed:
                rows.append((tip, 1))
        return tuple(rows)

    def plant_constraints(self):
        """Per tip (the last is the end-effector) ``x - x_c``, then ``y`` if prescribed."""
        rows = []
        for i, tip in enumerate(self.tips):
            point = "ee" if i == len(self.tips) - 1 else tip + 1
            rows.append(PlantRow("x", point, "x_c"))
            if i in self.prescribed:
                rows.append(PlantRow("y", point, self.prescribed.index(i)))
        return tuple(rows)

    def _row_maps(self):
        """Per row: index into ``tips``, coordinate, and the task variable of a height row (or -1)."""
        tip_of = {tip: i for i, tip in enumerate(self.tips)}
        rows = self._rows()
        t_idx = np.array([tip_of[tip] for tip, _ in rows])
        coord = np.array([c for _, c in rows])
        var = np.array([self.prescribed.index(tip_of[tip]) if c == 1 else -1 for tip, c in rows])
        return t_idx, coord, var

    def _evaluate(self, q, X, jacobian):
        P, J, _ = planar_tip_kinematics(q, self.link_length, list(self.tips))
        t_idx, coord, var = self._row_maps()
        vals = P[..., t_idx, coord]  # (..., m)
        heights = X[..., np.maximum(var, 0)]  # (..., m); x rows get a dummy column
        r = vals - np.where(var >= 0, heights, self.x_c)
        return r, (J[..., t_idx, coord, :] if jacobian else None)

    def _achieved(self, q):
        points, _ = planar_fk(q, self.link_length)
        tips = np.array(self.tips)[list(self.prescribed)]
        return points[..., tips + 1, 1]

    def _conditions(self, X):
        """Reach margins (>= 0 when reachable), one per prescribed tip, shape (..., p)."""
        seg = self._segments()
        h0 = np.sqrt(max(seg[0] ** 2 - self.x_c**2, 0.0))
        out = []
        prev = None
        for j, i in enumerate(self.prescribed):
            y = X[..., j]
            if prev is None:
                # on the line: |y| <= h0 + the chain from tip 0 to tip i
                out.append(h0 + seg[1 : i + 1].sum() - np.abs(y))
                if i == 0:
                    out[-1] = seg[0] - np.hypot(self.x_c, y)
            else:
                out.append(seg[prev[0] + 1 : i + 1].sum() - np.abs(y - prev[1]))
            prev = (i, y)
        return np.stack(out, axis=-1)

    def _reachable(self, X):
        if abs(self.x_c) > self._segments()[0]:
            return np.zeros(X.shape[:-1], dtype=bool)
        return np.all(self._conditions(X) >= -REACH_TOL, axis=-1)

    def _check_ranges(self):
        seg = self._segments()
        if np.any(seg[1:] < 2 * self.link_length) or seg[0] < 2 * self.link_length:
            raise ValueError(f"{self.name} needs at least two links before every constrained tip")
        corners = self._corners()  # every margin is concave in X: corners suffice
        ok = self._reachable(corners)
        if not np.all(ok):
            self._raise_unreachable(
                corners, ok, f"tips {[t + 1 for t in self.tips]} on x = {self.x_c:g} with chain "
                f"lengths {seg.tolist()}"
            )


class _Task3Base(_LineTipsTask):
    """Tips of links 7 and 14 and the end-effector of the 20-link arm on the line x = x_c = 5."""

    _fixed_tips = (6, 13)
    tip_names = ("y_7", "y_14", "y_ee")
    default_n_links = 20
    min_links = 16  # link 14 plus two more links
    #: heights in [-2.5, 2.5]: tip 7 at most |(5, 2.5)| = 5.59 of its reach 7 from the base,
    #: consecutive heights at most 5 apart (chains of 7 and 6 links)
    default_ranges = {"y_7": (-2.5, 2.5), "y_14": (-2.5, 2.5), "y_ee": (-2.5, 2.5)}

    @property
    def variable_names(self):
        return tuple(self.tip_names[i] for i in self.prescribed)

    @property
    def units(self):
        return ("m",) * len(self.prescribed)

    @property
    def constraint_names(self):
        names = []
        for i, t in enumerate(self.tip_names):
            names.append(f"x_{t[2:]} - x_c")
            if i in self.prescribed:
                names.append(f"{t} - {t}*")
        return tuple(names)


class Task3(_Task3Base):
    """Three sub-tasks: tips of links 7, 14 and the end-effector on x = x_c at ``(y_7, y_14, y_ee)``.

    Constraint rows ``[x_7 - x_c, y_7 - y_7*, x_14 - x_c, y_14 - y_14*, x_ee - x_c, y_ee - y_ee*]``.
    Default ``x_c = 5``, every height in [-2.5, 2.5], drawn independently.
    """

    name = "task3"
    prescribed = (0, 1, 2)


class Task3Y7(_Task3Base):
    """Sub-task of Task3: tip 7 at ``(x_c, y_7)``, tip 14 and end-effector anywhere on the line."""

    name = "task3-y7"
    prescribed = (0,)


class Task3Y14(_Task3Base):
    """Sub-task of Task3: tip 14 at ``(x_c, y_14)``, tip 7 and end-effector anywhere on the line."""

    name = "task3-y14"
    prescribed = (1,)


class Task3Yee(_Task3Base):
    """Sub-task of Task3: end-effector at ``(x_c, y_ee)``, tips 7 and 14 anywhere on the line."""

    name = "task3-yee"
    prescribed = (2,)


TASKS.update({cls.name: cls for cls in (Task3, Task3Y7, Task3Y14, Task3Yee)})
