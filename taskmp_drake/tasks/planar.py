"""The planar families of Sec. 3.3 and 6: :class:`Task2` (an end-effector pose) and :class:`Task1`
with its line sub-tasks :class:`Task1Y11` and :class:`Task1Yee` (two tips on the line x = x_c)."""

import numbers

import numpy as np

from taskmp_drake.arms import planar_fk, planar_tip_kinematics
from taskmp_drake.tasks.base import REACH_TOL, TASKS, PlantRow, Task, _reach_interval

#: The wide Task2 box (x, y, phi) of earlier versions; it straddles the jump of the min-norm map
#: at phi = 0 (see the module docstring), which makes it much harder for a single TaskMP.
TASK2_WIDE_RANGES = {"x": (2.0, 5.0), "y": (-2.0, 2.0), "phi": (-np.pi / 3, np.pi / 3)}

LINK_11 = 10  # array index of the tip of link 11 (links are 1-based in names, 0-based in arrays)


class Task2(Task):
    """End-effector pose ``(x, y, phi)`` at t_v (Sec. 3.3); default arm: 7 links.

    ``phi`` is the unwrapped orientation, the sum of the joint angles, so the constraint
    ``sum(q) = phi`` is smooth; the range box keeps |phi| <= pi/3. Constraint rows:
    ``[x_ee - x, y_ee - y, phi_ee - phi]``. Needs >= 3 links.
    """

    name = "task2"
    variable_names = ("x", "y", "phi")
    units = ("m", "m", "rad")
    constraint_names = ("x_ee - x", "y_ee - y", "phi_ee - phi")
    default_n_links = 7

    def _rows(self):
        return ((self.n_links - 1, 0), (self.n_links - 1, 1), (-1, None))

    def plant_constraints(self):
        return (PlantRow("x", "ee", 0), PlantRow("y", "ee", 1), PlantRow("phi", "ee", 2))
    min_links = 3
    default_ranges = {"x": (5.0, 6.0), "y": (-1.0, 1.0), "phi": (0.0, np.pi / 3)}
    _mirror_signs = np.array([1.0, -1.0, -1.0])  # (x, y, phi) -> (x, -y, -phi)

    def _wrist(self, X):
        """Tip of link n-1 implied by the pose: (x, y) - L (cos phi, sin phi), shape (..., 2)."""
        phi = X[..., 2]
        return X[..., :2] - self.link_length * np.stack([np.cos(phi), np.sin(phi)], axis=-1)

    def _reachable(self, X):
        lo, hi = _reach_interval(self.n_links - 1, self.link_length)
        d = np.linalg.norm(self._wrist(X), axis=-1)
        return (d >= lo - REACH_TOL) & (d <= hi + REACH_TOL)

    def _check_ranges(self):
        # For a fixed phi the wrist distance |p - L u(phi)| is convex in p = (x, y), so its maximum
        # over the box sits at a corner of (x, y); over phi it grows with the angle between u(phi)
        # and -p, so it is |p| + L when -p's direction lies in the phi range, else at an end of it.
        lo, hi = self.bounds()
        L = self.link_length
        _, reach = _reach_interval(self.n_links - 1, L)
        corners = self._corners()  # (8, 3)
        p = corners[:, :2]
        away = np.arctan2(-p[:, 1], -p[:, 0])  # direction of -p
        # is some angle away + 2 pi k inside [lo_phi, hi_phi]?
        k = np.ceil((lo[2] - away) / (2 * np.pi))
        inside = away + 2 * np.pi * k <= hi[2]
        d_end = np.maximum(
            np.linalg.norm(p - L * np.array([np.cos(lo[2]), np.sin(lo[2])]), axis=-1),
            np.linalg.norm(p - L * np.array([np.cos(hi[2]), np.sin(hi[2])]), axis=-1),
        )
        d_max = np.where(inside, np.linalg.norm(p, axis=-1) + L, d_end)
        ok = d_max <= reach
        if not np.all(ok):
            self._raise_unreachable(
                corners, ok, f"the wrist must stay within {reach:g} m of the base"
            )

    def _evaluate(self, q, X, jacobian):
        P, J, angles = planar_tip_kinematics(q, self.link_length, [self.n_links - 1])
        pose = np.concatenate([P[..., 0, :], angles[..., -1:]], axis=-1)  # (..., 3)
        r = pose - X
        if not jacobian:
            return r, None
        ones = np.ones(q.shape[:-1] + (1, self.n_links))
        return r, np.concatenate([J[..., 0, :, :], ones], axis=-2)  # (..., 3, n)

    def _achieved(self, q):
        points, angles = planar_fk(q, self.link_length)
        return np.concatenate([points[..., -1, :], angles[..., -1:]], axis=-1)


class _OnVerticalLine(Task):
    """Tasks whose constrained points lie on the vertical line x = x_c (Task1, Task3 and their
    sub-tasks): the line's position is part of the configuration; ranges default to the class's
    ``default_ranges`` restricted to the task's own variables."""

    default_x_c = 8.0

    def __init__(self, arm=None, n_links=None, link_length=1.0, via_time=0.5, ranges=None, x_c=None):
        if x_c is None:
            x_c = self.default_x_c
        if isinstance(x_c, bool) or not isinstance(x_c, numbers.Real) or not np.isfinite(x_c):
            raise TypeError(f"x_c must be a finite real number, got {x_c!r}")
        self.x_c = float(x_c)
        if ranges is None:
            ranges = {k: v for k, v in self.default_ranges.items() if k in self.variable_names}
        super().__init__(arm, n_links, link_length, via_time, ranges)

    def _extra_config(self):
        return {"x_c": self.x_c}


class _Task1Base(_OnVerticalLine):
    """Shared geometry of Task1 and its sub-tasks: tip 11 and end-effector on the line x = x_c."""

    default_n_links = 20
    min_links = LINK_11 + 3  # link 11 plus at least two more links, so the end-effector can move
    default_ranges = {"y_11": (-4.0, 4.0), "y_ee": (-4.0, 4.0)}
    _mirror_signs = -1.0  # every height changes sign; x_c stays

    @property
    def _reach11(self):
        return (LINK_11 + 1) * self.link_length

    @property
    def _reach_rest(self):
        return (self.n_links - LINK_11 - 1) * self.link_length

    def _points(self, q):
        """Tip 11 and end-effector positions (..., 2, 2) and their Jacobians (..., 2, 2, n)."""
        P, J, _ = planar_tip_kinematics(q, self.link_length, [LINK_11, self.n_links - 1])
        return P, J

    def _achieved(self, q):
        P, _ = self._points(q)
        heights = P[..., :, 1]  # (..., 2): heights of tip 11 and end-effector
        return heights[..., [("y_11", "y_ee").index(v) for v in self.variable_names]]


class Task1(_Task1Base):
    """Tip of link 11 and end-effector on the line x = x_c at heights ``(y_11, y_ee)`` (Sec. 6).

    Constraint rows: ``[x_11 - x_c, y_11 - y_11*, x_ee - x_c, y_ee - y_ee*]``. Default arm: 20 links
    (needs >= 13: link 11 plus two).
    """

    name = "task1"
    variable_names = ("y_11", "y_ee")
    units = ("m", "m")
    constraint_names = ("x_11 - x_c", "y_11 - y_11*", "x_ee - x_c", "y_ee - y_ee*")

    def _rows(self):
        return ((LINK_11, 0), (LINK_11, 1), (self.n_links - 1, 0), (self.n_links - 1, 1))

    def plant_constraints(self):
        return (PlantRow("x", LINK_11 + 1, "x_c"), PlantRow("y", LINK_11 + 1, 0),
                PlantRow("x", "ee", "x_c"), PlantRow("y", "ee", 1))

    def _evaluate(self, q, X, jacobian):
        P, J = self._points(q)
        # r = [x_11, y_11, x_ee, y_ee] - [x_c, y_11*, x_c, y_ee*], written row by row (no target)
        P = P.reshape(P.shape[:-2] + (4,))
        r = np.empty(np.broadcast_shapes(P.shape[:-1], X.shape[:-1]) + (4,))
        np.subtract(P[..., 0::2], self.x_c, out=r[..., 0::2])
        np.subtract(P[..., 1::2], X[..., :2], out=r[..., 1::2])
        return r, (J.reshape(J.shape[:-3] + (4, self.n_links)) if jacobian else None)

    def _conditions(self, X):
        """Three reach margins (>= 0 when reachable), shape (..., 3)."""
        y11, yee = X[..., 0], X[..., 1]
        return np.stack(
            [
                self._reach11 - np.hypot(self.x_c, y11),
                self.n_links * self.link_length - np.hypot(self.x_c, yee),
                self._reach_rest - np.abs(yee - y11),
            ],
            axis=-1,
        )

    def _reachable(self, X):
        return np.all(self._conditions(X) >= -REACH_TOL, axis=-1)

    def _check_ranges(self):
        corners = self._corners()  # every condition is convex in X: corners suffice
        ok = self._reachable(corners)
        if not np.all(ok):
            self._raise_unreachable(
                corners,
                ok,
                f"need |(x_c, y_11)| <= {self._reach11:g}, |(x_c, y_ee)| <= "
                f"{self.n_links * self.link_length:g} and |y_ee - y_11| <= {self._reach_rest:g}",
            )


class Task1Y11(_Task1Base):
    """Sub-task of Task1: tip 11 at ``(x_c, y_11)``, end-effector anywhere on the line x = x_c.

    Constraint rows: ``[x_11 - x_c, y_11 - y_11*, x_ee - x_c]``.
    """

    name = "task1-y11"
    variable_names = ("y_11",)
    units = ("m",)
    constraint_names = ("x_11 - x_c", "y_11 - y_11*", "x_ee - x_c")

    def _rows(self):
        return ((LINK_11, 0), (LINK_11, 1), (self.n_links - 1, 0))

    def plant_constraints(self):
        return (PlantRow("x", LINK_11 + 1, "x_c"), PlantRow("y", LINK_11 + 1, 0),
                PlantRow("x", "ee", "x_c"))

    def _evaluate(self, q, X, jacobian):
        P, J = self._points(q)
        r = np.stack(
            [P[..., 0, 0] - self.x_c, P[..., 0, 1] - X[..., 0], P[..., 1, 0] - self.x_c], axis=-1
        )
        return r, (J.reshape(J.shape[:-3] + (4, self.n_links))[..., :3, :] if jacobian else None)

    def _reachable(self, X):
        # the end-effector can always stay at tip 11's height (>= 2 links after link 11)
        return np.hypot(self.x_c, X[..., 0]) <= self._reach11 + REACH_TOL

    def _check_ranges(self):
        corners = self._corners()
        ok = self._reachable(corners)
        if not np.all(ok):
            self._raise_unreachable(corners, ok, f"need |(x_c, y_11)| <= {self._reach11:g}")


class Task1Yee(_Task1Base):
    """Sub-task of Task1: end-effector at ``(x_c, y_ee)``, tip 11 anywhere on the line x = x_c.

    Constraint rows: ``[x_11 - x_c, x_ee - x_c, y_ee - y_ee*]``.
    """

    name = "task1-yee"
    variable_names = ("y_ee",)
    units = ("m",)
    constraint_names = ("x_11 - x_c", "x_ee - x_c", "y_ee - y_ee*")

    def _rows(self):
        return ((LINK_11, 0), (self.n_links - 1, 0), (self.n_links - 1, 1))

    def plant_constraints(self):
        return (PlantRow("x", LINK_11 + 1, "x_c"), PlantRow("x", "ee", "x_c"),
                PlantRow("y", "ee", 0))

    def _evaluate(self, q, X, jacobian):
        P, J = self._points(q)
        r = np.stack(
            [P[..., 0, 0] - self.x_c, P[..., 1, 0] - self.x_c, P[..., 1, 1] - X[..., 0]], axis=-1
        )
        return r, (J.reshape(J.shape[:-3] + (4, self.n_links))[..., [0, 2, 3], :] if jacobian else None)

    def _reachable(self, X):
        # tip 11 at (x_c, y) with |y| <= h = sqrt(reach11^2 - x_c^2) and |y_ee - y| <= reach_rest
        if abs(self.x_c) > self._reach11:
            return np.zeros(X.shape[:-1], dtype=bool)
        h = np.sqrt(self._reach11**2 - self.x_c**2)
        return np.abs(X[..., 0]) <= h + self._reach_rest + REACH_TOL

    def _check_ranges(self):
        corners = self._corners()
        ok = self._reachable(corners)
        if not np.all(ok):
            self._raise_unreachable(
                corners, ok, f"tip 11 must reach the line x = {self.x_c:g} within {self._reach11:g} m"
            )


TASKS.update({cls.name: cls for cls in (Task1, Task2, Task1Y11, Task1Yee)})
