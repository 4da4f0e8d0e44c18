"""Task definitions (Sec. 3.3, 6): task variables, their ranges, the via constraint and its Jacobian.

A task says what the arm must do at the via time ``t_v``; the arm starts and ends at rest at its
rest posture (q = 0 for the planar arms and the iiwa14; ``q_rest`` of a spatial arm otherwise).

* :class:`Task2` (7-link arm, Sec. 3.3): the end-effector reaches the pose ``(x, y, phi)`` at
  ``t_v``; ``phi`` is the *unwrapped* planar orientation, the sum of the joint angles.
* :class:`Task1` (20-link arm, Sec. 6): the tip of link 11 (array index 10) and the end-effector both
  lie on the vertical line ``x = x_c`` at heights ``(y_11, y_ee)``.
* :class:`Task1Y11`, :class:`Task1Yee`: its sub-tasks. Each keeps *both* points on the line
  ``x = x_c`` and prescribes one height only (the other height is free).
* :class:`SpatialPose` (``spatial-pose``; the 7-DoF iiwa14 arm by default, any spatial arm with
  ``model=`` a shipped name or a URDF / SDFormat file, :func:`task_on_model`): the end-effector
  frame's position (x, y, z) and orientation, a rotation vector (rx, ry, rz) about a nominal
  orientation (see :class:`_SpatialTask` for why); sub-tasks :class:`SpatialPosition` and
  :class:`SpatialOrientation` each prescribe one and leave the other free. Ranges not given come
  from the arm's sampled workspace (:func:`spatial_task_space`).

Every task offers the same small interface, used by the demonstration solver (``demos.py``), the
reference trajectory optimiser (``trajopt.py``) and the test cycle (``evaluation.py``):

``sample(n, random_state)`` -> X (n, dim); ``residual(q_v, X)`` -> (..., m), zero when the via
constraint holds; ``residual_jacobian(q_v, X)`` -> (..., m, n_links); ``achieved(q_v)`` -> (..., dim);
``constraint_error(q_v, X)`` -> (..., m) squared violation; ``reachable(X)`` -> (...,) bool.

Default ranges (metres, radians), all inside reach (checked exactly when a task is built, see
``_check_ranges``):

* Task1 and its sub-tasks, ``x_c = 8``: ``y_11`` in [-4, 4], ``y_ee`` in [-4, 4], sampled
  independently and uniformly, so the two heights are uncorrelated with a large spread (Fig. 12).
  ``x_c = 8`` because there mirror-image targets (y_11, y_ee) and (-y_11, -y_ee) get the same best
  norm from the solver (docs/design.md); exact mirror symmetry q -> -q makes their true optima equal.
  Reach: tip 11 within 11 m of the base (max sqrt(8^2 + 4^2) = 8.94), end-effector within 20 m
  (8.94) and at most 9 m from tip 11 (max |y_ee - y_11| = 8).
* Task2: ``x`` in [5, 6], ``y`` in [-1, 1], ``phi`` in [0, pi/3]. Reach: the wrist (tip of link 6)
  ``(x, y) - (cos phi, sin phi)`` is within 6 m of the base everywhere in the box. Why one sign
  of ``phi``: the minimum-norm posture map has a genuine jump on the plane ``phi = 0`` (postures
  on either side differ by 3-6 rad at equal norm, a tie between two branches; measured on 26 scan
  lines, ``benchmarks/task2_gap.py``), and in a box that straddles it a single TaskMP's test error
  is dominated by a few points near the plane (test MSE 0.12-0.3 at K = 50 against 1.6e-4 in the
  default box). The wider, harder box of earlier versions is :data:`TASK2_WIDE_RANGES`
  (``x`` in [2, 5], ``y`` in [-2, 2], ``phi`` in [-pi/3, pi/3]); pass it as ``ranges=``.

Residual Jacobians come from :func:`taskmp_drake.arms.planar_tip_kinematics` (the one place the
planar tip Jacobian is written), evaluated for the constrained tips only instead of all N.
"""

import functools
import numbers

import numpy as np

from taskmp_drake._checks import (as_float_array, as_trailing_array, check_int, check_positive,
                                  check_random_state)
from taskmp_drake.arms import (SPATIAL_MODELS, Arm, PlanarArm, cross3, planar_fk,
                               planar_fk_coordinates, planar_tip_kinematics)

#: The wide Task2 box (x, y, phi) of earlier versions; it straddles the jump of the min-norm map
#: at phi = 0 (see the module docstring), which makes it much harder for a single TaskMP.
TASK2_WIDE_RANGES = {"x": (2.0, 5.0), "y": (-2.0, 2.0), "phi": (-np.pi / 3, np.pi / 3)}

LINK_11 = 10  # array index of the tip of link 11 (links are 1-based in names, 0-based in arrays)


def _reach_interval(n_links, link_length):
    """Distances (lo, hi) a chain of ``n_links`` equal links can put its tip from its base."""
    if n_links == 0:
        return 0.0, 0.0
    if n_links == 1:
        return link_length, link_length
    return 0.0, n_links * link_length


class Task:
    """Base class of a via-point task at time ``via_time`` on a planar arm.

    Subclasses set ``name``, ``variable_names``, ``units``, ``default_n_links``, ``min_links``,
    ``default_ranges``, ``constraint_names`` and implement ``_evaluate``, ``_reachable``,
    ``_check_ranges`` and ``_achieved``.

    Parameters
    ----------
    arm : PlanarArm, optional
        The arm. Default: a ``PlanarArm(n_links, link_length)`` built lazily on first access of
        :attr:`arm` (the numeric methods do not need the Drake plant).
    n_links : int, optional
        Number of links when ``arm`` is not given (default ``default_n_links``).
    link_length : float, default 1.0
        Link length when ``arm`` is not given.
    via_time : float, default 0.5
        Via time t_v in the open interval (0, 1).
    ranges : dict, optional
        ``{variable name: (lo, hi)}`` for every task variable, lo <= hi; every point of the box must
        be reachable (``ValueError`` otherwise). Default ``default_ranges``.

    Attributes
    ----------
    dim : int
        Number of task variables.
    n_constraints : int
        Number m of scalar via constraints (rows of :meth:`residual`).
    """

    name = "task"
    variable_names = ()
    units = ()
    constraint_names = ()
    default_n_links = 1
    min_links = 1
    default_ranges = {}

    def __init__(self, arm=None, n_links=None, link_length=1.0, via_time=0.5, ranges=None):
        if arm is not None:
            if not isinstance(arm, PlanarArm):
                raise TypeError(f"arm must be a PlanarArm, got {type(arm).__name__}")
            if n_links is not None and n_links != arm.n_links:
                raise ValueError(f"n_links={n_links} disagrees with the arm's {arm.n_links} links")
            self._arm = arm
            self.n_links = arm.n_links
            self.link_length = float(arm.link_length)
        else:
            self._arm = None
            n = self.default_n_links if n_links is None else n_links
            self.n_links = check_int("n_links", n, minimum=1)
            self.link_length = check_positive("link_length", link_length)
        if self.n_links < self.min_links:
            raise ValueError(
                f"{self.name} needs an arm with at least {self.min_links} links, "
                f"got {self.n_links} links"
            )
        if isinstance(via_time, bool) or not isinstance(via_time, numbers.Real):
            raise TypeError(f"via_time must be a real number, got {type(via_time).__name__}")
        via_time = float(via_time)
        if not (0.0 < via_time < 1.0):
            raise ValueError(f"via_time must lie in the open interval (0, 1), got {via_time}")
        self.via_time = via_time
        self.ranges = self._parse_ranges(self.default_ranges if ranges is None else ranges)
        self._check_ranges()

    # ------------------------------------------------------------------ bookkeeping
    @property
    def dim(self):
        return len(self.variable_names)

    @property
    def n_constraints(self):
        return len(self.constraint_names)

    @property
    def arm(self):
        """The :class:`PlanarArm` (built on first access when none was passed)."""
        if self._arm is None:
            self._arm = PlanarArm(self.n_links, self.link_length)
        return self._arm

    def __getstate__(self):
        # The Drake plant does not pickle; a worker rebuilds the arm lazily if it needs it.
        state = self.__dict__.copy()
        state["_arm"] = None
        return state

    def _parse_ranges(self, ranges):
        if not isinstance(ranges, dict):
            raise TypeError(f"ranges must be a dict name -> (lo, hi), got {type(ranges).__name__}")
        if set(ranges) != set(self.variable_names):
            raise ValueError(
                f"ranges must give exactly the variables {list(self.variable_names)}, "
                f"got {sorted(ranges)}"
            )
        parsed = {}
        for name in self.variable_names:
            pair = as_float_array(f"ranges[{name!r}]", ranges[name], shape=(2,))
            lo, hi = float(pair[0]), float(pair[1])
            if lo > hi:
                raise ValueError(f"ranges[{name!r}] must have lo <= hi, got ({lo}, {hi})")
            parsed[name] = (lo, hi)
        return parsed

    def bounds(self):
        """Lower and upper corners of the range box, two arrays of shape (dim,)."""
        lo = np.array([self.ranges[k][0] for k in self.variable_names])
        hi = np.array([self.ranges[k][1] for k in self.variable_names])
        return lo, hi

    def _corners(self):
        """All 2^dim corners of the range box, shape (2^dim, dim)."""
        lo, hi = self.bounds()
        grids = np.meshgrid(*[[a, b] for a, b in zip(lo, hi)], indexing="ij")
        return np.stack([g.ravel() for g in grids], axis=-1)

    def _raise_unreachable(self, corners, ok, why):
        bad = corners[~ok]
        raise ValueError(
            f"{self.name} ranges {self.ranges} are not all reachable by a {self.n_links}-link arm "
            f"(link length {self.link_length:g}): {why}; e.g. {bad[0].tolist()} is out of reach"
        )

    def config(self):
        """JSON-able description (name, arm, via time, ranges and task parameters)."""
        return {
            "name": self.name,
            "n_links": self.n_links,
            "link_length": self.link_length,
            "via_time": self.via_time,
            "ranges": {k: list(v) for k, v in self.ranges.items()},
            **self._extra_config(),
        }

    def _extra_config(self):
        return {}

    def __repr__(self):
        extra = "".join(f", {k}={v!r}" for k, v in self._extra_config().items())
        return (
            f"{type(self).__name__}(n_links={self.n_links}, via_time={self.via_time:g}{extra}, "
            f"ranges={self.ranges})"
        )

    # ------------------------------------------------------------------ input checks
    def _check_q(self, q_v):
        return as_trailing_array("q_v", q_v, self.n_links, f" for the {self.n_links}-link arm")

    def _check_x(self, X):
        return as_trailing_array("X", X, self.dim, f" with columns {list(self.variable_names)}")

    # ------------------------------------------------------------------ public interface
    def sample(self, n, random_state=None):
        """Draw task variables uniformly from the range box (every point of it is reachable).

        Parameters
        ----------
        n : int
            Number of samples (>= 1).
        random_state : None, int or numpy.random.RandomState

        Returns
        -------
        X : ndarray, shape (n, dim)
            Columns ordered as ``variable_names``.
        """
        n = check_int("n", n, minimum=1)
        rng = check_random_state(random_state)
        lo, hi = self.bounds()
        return lo + (hi - lo) * rng.uniform(size=(n, self.dim))

    def residual(self, q_v, X, *, check=True):
        """Via constraint at t_v, zero when met.

        Parameters
        ----------
        q_v : array_like, shape (..., n_links)
            Posture(s) at the via time.
        X : array_like, shape (..., dim)
            Task variables (broadcast against ``q_v``'s leading dimensions).
        check : bool
            ``False`` skips the input checks (solvers' hot paths, arrays already validated).

        Returns
        -------
        r : ndarray, shape (..., m)
            Rows named by ``constraint_names``.
        """
        if check:
            q_v, X = self._check_q(q_v), self._check_x(X)
        return self._evaluate(q_v, X, jacobian=False)[0]

    def residual_jacobian(self, q_v, X):
        """Jacobian of :meth:`residual` with respect to q_v.

        Parameters
        ----------
        q_v : array_like, shape (..., n_links)
        X : array_like, shape (..., dim)
            Only its shape matters (the residual is affine in X).

        Returns
        -------
        J : ndarray, shape (..., m, n_links)
        """
        return self.residual_and_jacobian(q_v, X)[1]

    def residual_and_jacobian(self, q_v, X, *, check=True):
        """:meth:`residual` and :meth:`residual_jacobian` from one FK pass: (..., m), (..., m, n).

        ``check=False`` skips the input checks and the broadcast of J to the leading shape of
        ``q_v`` and ``X`` together (solvers' hot paths, where both have the same leading shape).
        """
        if not check:
            return self._evaluate(q_v, X, jacobian=True)
        q_v, X = self._check_q(q_v), self._check_x(X)
        r, J = self._evaluate(q_v, X, jacobian=True)
        shape = np.broadcast_shapes(q_v.shape[:-1], X.shape[:-1])
        return r, np.broadcast_to(J, shape + J.shape[-2:])

    def constraint_error(self, q_v, X):
        """Squared violation of every scalar via constraint, shape (..., m)."""
        return self.residual(q_v, X) ** 2

    def achieved(self, q_v):
        """Task variable achieved by posture(s) at t_v (forward kinematics), shape (..., dim)."""
        return self._achieved(self._check_q(q_v))

    def lagrangian_hessian(self, q_v, lam, *, check=True):
        """Multiplier-weighted sum of the residual Hessians, ``sum_i lam_i d^2 r_i / dq dq``.

        Each residual row is one coordinate c of one link tip P_a (or the orientation, whose
        Hessian is zero). For planar arms ``d^2 P_a / dq_j dq_k = -(P_a - base_{max(j,k)})`` for
        j, k <= a and zero otherwise (rotating twice by z about joint max(j, k)).

        Parameters
        ----------
        q_v : array_like, shape (..., n_links)
        lam : array_like, shape (..., m)

        Returns
        -------
        H : ndarray, shape (..., n_links, n_links)
            Symmetric.

        ``check=False`` skips the input checks (the solver's hot path).
        """
        if not check:
            return self._lagrangian_hessian(q_v, lam)
        q_v = self._check_q(q_v)
        lam = as_trailing_array("lam", lam, self.n_constraints)
        return self._lagrangian_hessian(q_v, lam)

    def _lagrangian_hessian(self, q_v, lam):
        """:meth:`lagrangian_hessian` without input checks (the solver's hot path)."""
        n = self.n_links
        coords = planar_fk_coordinates(q_v, self.link_length)[1:]  # x and y, (..., n + 1) each
        shape = np.broadcast_shapes(q_v.shape[:-1], lam.shape[:-1])
        S = np.zeros(shape + (n,))  # S[..., j] = sum_i lam_i (P_a(i) - base_j)_c(i), j <= a(i)
        for i, (tip, coord) in enumerate(self._rows()):
            if tip < 0:
                continue
            c = coords[coord]
            # joints after the tip do not move it: their entries stay (exactly) as they are
            S[..., : tip + 1] += lam[..., i, None] * (c[..., tip + 1, None] - c[..., : tip + 1])
        joint = np.arange(n)
        return -S[..., np.maximum.outer(joint, joint)]

    def link_points(self, Q):
        """Base and link-tip positions for drawing the arm, shape (..., n_links + 1, 2)."""
        return planar_fk(self._check_q(Q), self.link_length)[0]

    def target_points(self, x):
        """Task-space points to draw for one task variable x, shape (k, 2) (may be empty)."""
        x = self._check_x(x)
        if self.name == "task2":
            return x[None, :2]
        if hasattr(self, "x_c"):
            names = list(self.variable_names)
            return np.array([[self.x_c, x[names.index(v)]] for v in names])
        return np.zeros((0, 2))

    def mirror(self, X):
        """Task variables of the mirror-image targets (reflection about the x axis).

        Posture q meets x exactly when -q meets ``mirror(x)`` (joint angles change sign under the
        reflection), so a solved demo of x gives a start for its mirror image.

        Parameters
        ----------
        X : array_like, shape (..., dim)

        Returns
        -------
        X_mirror : ndarray, shape (..., dim)
        """
        return self._check_x(X) * self._mirror_signs

    def reachable(self, X):
        """Whether each task variable can be met by some posture, shape (...,) bool.

        Parameters
        ----------
        X : array_like, shape (..., dim)
        """
        return self._reachable(self._check_x(X))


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
        return (d >= lo - 1e-12) & (d <= hi + 1e-12)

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
        return np.all(self._conditions(X) >= -1e-12, axis=-1)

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

    def _evaluate(self, q, X, jacobian):
        P, J = self._points(q)
        r = np.stack(
            [P[..., 0, 0] - self.x_c, P[..., 0, 1] - X[..., 0], P[..., 1, 0] - self.x_c], axis=-1
        )
        return r, (J.reshape(J.shape[:-3] + (4, self.n_links))[..., :3, :] if jacobian else None)

    def _reachable(self, X):
        # the end-effector can always stay at tip 11's height (>= 2 links after link 11)
        return np.hypot(self.x_c, X[..., 0]) <= self._reach11 + 1e-12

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
        return np.abs(X[..., 0]) <= h + self._reach_rest + 1e-12

    def _check_ranges(self):
        corners = self._corners()
        ok = self._reachable(corners)
        if not np.all(ok):
            self._raise_unreachable(
                corners, ok, f"tip 11 must reach the line x = {self.x_c:g} within {self._reach11:g} m"
            )


# ---------------------------------------------------------------------- spatial tasks (iiwa14)
def _rotation_log(A):
    """Rotation vectors of rotation matrices, (..., 3, 3) -> (..., 3), for angles below pi.

    Returns (phi, theta) with theta = |phi|; near theta = 0 the series theta / sin theta ~ 1 +
    theta^2 / 6 avoids the 0/0.
    """
    cos = np.clip((np.einsum("...ii->...", A) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    vee = np.stack([A[..., 2, 1] - A[..., 1, 2], A[..., 0, 2] - A[..., 2, 0],
                    A[..., 1, 0] - A[..., 0, 1]], axis=-1)
    small = theta < 1e-4
    sin = np.sin(theta)
    factor = np.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * np.where(small, 1.0, sin)))
    return factor[..., None] * vee, theta


def _rotation_exp(phi):
    """Rotation matrices of rotation vectors, (..., 3) -> (..., 3, 3) (Rodrigues)."""
    theta = np.linalg.norm(phi, axis=-1)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(theta) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(theta)) / safe**2)
    K = _skew3(phi)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def _skew3(v):
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _right_jacobian_inverse(phi, theta):
    """Inverse right Jacobian of SO(3): d phi / dt = J_r^-1(phi) omega_body, shape (..., 3, 3).

    ``J_r^-1 = I + [phi]/2 + (1/theta^2 - (1 + cos theta) / (2 theta sin theta)) [phi]^2``; the
    coefficient tends to 1/12 as theta -> 0.
    """
    small = theta < 1e-4
    t = np.where(small, 1.0, theta)
    c = np.where(small, 1.0 / 12.0 + theta**2 / 720.0,
                 1.0 / t**2 - (1.0 + np.cos(t)) / (2.0 * t * np.sin(t)))
    K = _skew3(phi)
    return np.eye(3) + 0.5 * K + c[..., None, None] * (K @ K)


def _dM_contract(phi, theta, lam, b):
    """``g_l = lam^T (d M / d phi_l) b`` for the inverse right Jacobian M(phi), batched over b.

    With ``M = I + [phi]/2 + c(theta) [phi]^2``:
    ``g = (b x lam)/2 + (c'(theta)/theta) (lam . phi x (phi x b)) phi
    + c ((phi x b) x lam - b x (phi x lam))``, where
    ``c = 1/theta^2 - cot(theta/2)/(2 theta)`` and ``c'/theta -> 1/360`` as theta -> 0.

    Parameters
    ----------
    phi : (..., 3); theta : (...,); lam : (..., 3); b : (..., n, 3)

    Returns
    -------
    g : ndarray, shape (..., n, 3)
    """
    small = theta < 1e-3
    t = np.where(small, 1.0, theta)
    cot = 1.0 / np.tan(t / 2)
    c = np.where(small, 1.0 / 12.0 + theta**2 / 720.0, 1.0 / t**2 - cot / (2 * t))
    dc = -2.0 / t**3 + (t / np.sin(t / 2) ** 2 + 2 * cot) / (4 * t**2)
    dc_over_t = np.where(small, 1.0 / 360.0, dc / t)
    ph, la = phi[..., None, :], lam[..., None, :]
    pxb = cross3(ph, b)
    g = 0.5 * cross3(b, la)
    g = g + (dc_over_t[..., None, None] * np.sum(la * cross3(ph, pxb), -1, keepdims=True)) * ph
    g = g + c[..., None, None] * (cross3(pxb, la) - cross3(b, cross3(ph, la)))
    return g


#: Nominal end-effector orientation of the spatial tasks on the iiwa14: the tool axis (the ee
#: frame's z) points along world +x (forward, horizontal), the ee frame's x axis down: a rotation by
#: +pi/2 about y. Other arms get theirs from their sampled workspace (:func:`spatial_task_space`).
SPATIAL_NOMINAL_ROTATION = np.array(SPATIAL_MODELS["iiwa14"]["nominal_rotation"])

#: Short names of the spatial tasks (``taskmp demos --model FILE --task pose``).
SPATIAL_KINDS = {"pose": "spatial-pose", "position": "spatial-position",
                 "orientation": "spatial-orientation"}
_POSE_NAMES = ("x", "y", "z", "rx", "ry", "rz")


@functools.lru_cache(maxsize=16)
def _spatial_arm(model, ee_frame=None, q_rest=None):
    """The :class:`Arm` of a shipped spatial model name or a model file (built once per process)."""
    if not isinstance(model, str):
        raise ValueError(f"model must be a shipped spatial model ({', '.join(SPATIAL_MODELS)}) or "
                         f"a .urdf / .sdf file, got {model!r}")
    if model in SPATIAL_MODELS:
        return Arm.from_model(model, ee_frame, q_rest)
    if model.lower().endswith((".urdf", ".sdf")):
        return Arm.from_file(model, "ee" if ee_frame is None else ee_frame, q_rest)
    raise ValueError(f"unknown model {model!r}: expected a shipped spatial model "
                     f"({', '.join(SPATIAL_MODELS)}) or a .urdf / .sdf file")


def spatial_task_space(arm):
    """Nominal orientation (3, 3) and the six pose ranges of the spatial tasks on ``arm``.

    The iiwa14 keeps its written defaults (:data:`taskmp_drake.arms.SPATIAL_MODELS`); every other
    arm gets them from its sampled workspace (:mod:`taskmp_drake.workspace`): the centre is the
    pose of a well-conditioned posture near the rest posture, its orientation the nominal one,
    and the box is shrunk until every checked point of it is met within the joint limits. The
    sub-tasks use the position and the orientation part of the same box. Computed once per arm.
    """
    cached = getattr(arm, "_task_space", None)
    if cached is not None:
        return cached
    preset = SPATIAL_MODELS.get(arm.model, {}) if isinstance(arm.model, str) else {}
    if "ranges" in preset:
        space = (np.array(preset["nominal_rotation"], dtype=float), dict(preset["ranges"]))
    else:
        from taskmp_drake import workspace

        Q = workspace.sample_postures(arm)
        q_c = workspace.central_posture(arm, arm.q_rest, Q=Q)
        p_c, R_c = arm.ee_pose(q_c)
        _, _, reach = workspace.reach_bounds(arm, Q)
        probe = SpatialPose(arm=arm, nominal_rotation=R_c,
                            ranges={k: (float(v), float(v)) for k, v in zip(_POSE_NAMES[:3], p_c)}
                            | {k: (0.0, 0.0) for k in _POSE_NAMES[3:]})
        centre = np.r_[p_c, np.zeros(3)]
        half = np.r_[np.full(3, workspace.POSITION_HALF_WIDTH * reach),
                     np.full(3, workspace.ORIENTATION_HALF_WIDTH)]
        space = (R_c, workspace.verified_box(probe, q_c, centre, half))
    arm._task_space = space
    return space


def _reach_bounds(arm):
    cached = getattr(arm, "_reach_bounds", None)
    if cached is None:
        from taskmp_drake import workspace

        cached = arm._reach_bounds = workspace.reach_bounds(arm)
    return cached


class _SpatialTask(Task):
    """Via-point task on a spatial arm: the iiwa14 (``models/iiwa14.sdf``, frame ``ee``) by
    default, the UR5e-like ``ur5e`` (frame ``tool0``), or any arm read from a URDF / SDFormat file.

    Task variables: the end-effector frame's origin (x, y, z) in the world frame (metres) and/or
    the rotation vector (rx, ry, rz) (radians) of its orientation about the nominal orientation
    ``R_nom`` (:attr:`nominal_rotation`): ``R_ee = R_nom exp([r])``.

    Why a rotation vector about a nominal orientation: it is minimal (three numbers, no unit-norm
    constraint or double cover as with quaternions), smooth and free of singularities for
    |r| < pi (Euler angles lock at pitch +-pi/2), and |r| is the geodesic angle to the nominal
    orientation, so near it the coordinates are close to Euclidean -- the metric the TaskMPs'
    Gaussians assume in task space. The orientation residual ``log(R_nom^T R_ee) - r`` is affine
    in r and zero exactly when the orientation is met (angles below pi, far outside the ranges).

    Default ranges and nominal orientation: :func:`spatial_task_space` (the iiwa14's written box,
    else derived from the arm's sampled workspace). Joint limits are the plant's; every
    demonstration rests at the arm's rest posture ``q_rest`` at both ends and the solver keeps it
    within the limits along the whole motion (:func:`taskmp_drake.demos.via_limits`).

    Reachability: a necessary condition -- the target position's distance from the arm's base
    point lies within :func:`taskmp_drake.workspace.reach_bounds` (orientation targets alone are
    not restricted). Checked on a grid of the range box when the task is built.

    Parameters
    ----------
    arm : Arm, optional
        A spatial :class:`~taskmp_drake.arms.Arm`; default the arm of ``model``.
    model : str
        A shipped spatial model (``"iiwa14"``, ``"ur5e"``) or the path of a ``.urdf`` / ``.sdf``
        file (ignored when ``arm`` is given: the arm's own model is recorded).
    ee_frame : str, optional
        End-effector frame (default the model's: ``ee``, ``tool0`` for ``ur5e``; ``ee`` for files).
    q_rest : array_like, optional
        Rest posture (default the arm's, :func:`taskmp_drake.arms.default_rest_posture`).
    nominal_rotation : array_like (3, 3), optional
        Default :func:`spatial_task_space`.
    model_sha256 : str, optional
        Expected SHA-256 of the model file (a dataset's configuration records it): a changed file
        is refused.
    """

    default_n_links = 7
    min_links = 1
    #: largest joint change per Newton step of the demonstration solver (radians)
    newton_max_step = 0.5
    _position = False
    _orientation = False
    _ALL = _POSE_NAMES

    def __init__(self, arm=None, n_links=None, link_length=None, via_time=0.5, ranges=None,
                 model="iiwa14", ee_frame=None, q_rest=None, nominal_rotation=None,
                 model_sha256=None):
        if arm is None:
            rest = None if q_rest is None else tuple(np.asarray(q_rest, dtype=float).tolist())
            arm = _spatial_arm(model, ee_frame, rest)
        if not isinstance(arm, Arm) or isinstance(arm, PlanarArm):
            raise TypeError(f"arm must be a spatial Arm, got {type(arm).__name__}")
        if n_links is not None and n_links != arm.n_joints:
            raise ValueError(f"n_links={n_links} disagrees with the arm's {arm.n_joints} joints")
        if arm.n_joints < len(self.constraint_names):
            raise ValueError(f"{self.name} prescribes {len(self.constraint_names)} coordinates; an "
                             f"arm with {arm.n_joints} joints cannot meet them in general")
        if q_rest is not None and not np.array_equal(arm._check_rest(q_rest), arm.q_rest):
            raise ValueError(f"q_rest={q_rest} differs from the arm's rest posture "
                             f"{arm.q_rest.tolist()}; build the arm with it")
        if model_sha256 is not None and model_sha256 != arm.model_sha256:
            raise ValueError(f"the model file {arm.model} changed: its SHA-256 is "
                             f"{arm.model_sha256}, the configuration expects {model_sha256}")
        self._arm = arm
        self.chain = arm.chain
        self.n_links = arm.n_joints
        self.link_length = None
        self.model = arm.model
        self.ee_frame = arm.ee_frame_name
        self.q_rest = arm.q_rest.copy()
        self.model_sha256 = arm.model_sha256
        if isinstance(via_time, bool) or not isinstance(via_time, numbers.Real):
            raise TypeError(f"via_time must be a real number, got {type(via_time).__name__}")
        via_time = float(via_time)
        if not (0.0 < via_time < 1.0):
            raise ValueError(f"via_time must lie in the open interval (0, 1), got {via_time}")
        self.via_time = via_time
        if nominal_rotation is None:
            nominal_rotation = spatial_task_space(arm)[0]
        R = as_float_array("nominal_rotation", nominal_rotation, shape=(3, 3))
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
            raise ValueError("nominal_rotation must be a rotation matrix")
        self.nominal_rotation = R
        if ranges is None:
            ranges = self.default_ranges
        self.ranges = self._parse_ranges(ranges)
        self._check_ranges()

    @property
    def default_ranges(self):
        box = spatial_task_space(self.arm)[1]
        return {k: box[k] for k in self.variable_names}

    @property
    def arm(self):
        if self._arm is None:
            if self.model is None:
                raise RuntimeError(f"{self.name}: the arm was built from a plant, not a model "
                                   "file, so it cannot be rebuilt here (pass the task its arm)")
            rest = tuple(self.q_rest.tolist())
            self._arm = _spatial_arm(self.model, self.ee_frame, rest)
        return self._arm

    @property
    def joint_limits(self):
        """Joint position limits (lower, upper), each (n_links,)."""
        return self.chain.lower, self.chain.upper

    def config(self):
        cfg = {"name": self.name, "model": self.model, "n_links": self.n_links,
               "via_time": self.via_time, "ranges": {k: list(v) for k, v in self.ranges.items()}}
        preset = SPATIAL_MODELS.get(self.model, {}) if isinstance(self.model, str) else {}
        if self.ee_frame != preset.get("ee_frame", "ee"):
            cfg["ee_frame"] = self.ee_frame
        if np.any(self.q_rest != 0.0):
            cfg["q_rest"] = self.q_rest.tolist()
        if "nominal_rotation" not in preset or not np.array_equal(
                self.nominal_rotation, np.array(preset["nominal_rotation"])):
            cfg["nominal_rotation"] = self.nominal_rotation.tolist()
        if self.model_sha256 is not None:
            cfg["model_sha256"] = self.model_sha256
        return cfg

    def __repr__(self):
        return f"{type(self).__name__}(model={self.model!r}, via_time={self.via_time:g}, ranges={self.ranges})"

    def mirror(self, X):
        raise NotImplementedError(f"{self.name} has no mirror symmetry")

    def link_points(self, Q):
        """Base and the origins of the joint frames and the ``ee`` frame, (..., n_links + 2, 3)."""
        origins = self.chain.frames(self._check_q(Q))[0]
        base = np.zeros(origins.shape[:-2] + (1, 3))
        return np.concatenate([base, origins], axis=-2)

    def target_points(self, x):
        """The target ``ee`` position (1, 3), or none (0, 3) for the orientation sub-task."""
        x = self._check_x(x)
        return x[None, :3] if self._position else np.zeros((0, 3))

    # ------------------------------------------------------------------ kinematics
    def _pose(self, q, jacobian):
        p, R, Jv, Jw = self.chain.pose_and_jacobian(q, jacobian)
        A = self.nominal_rotation.T @ R
        phi, theta = _rotation_log(A)
        if not jacobian:
            return p, phi, None, None
        # d phi/dt = J_r^-1(phi) omega_body, omega_body = R^T omega_world = R^T Jw qdot
        Jphi = _right_jacobian_inverse(phi, theta) @ np.swapaxes(R, -1, -2) @ Jw
        return p, phi, Jv, Jphi

    def _evaluate(self, q, X, jacobian):
        p, phi, Jv, Jphi = self._pose(q, jacobian)
        parts, jparts = [], []
        col = 0
        if self._position:
            parts.append(p - X[..., col : col + 3])
            jparts.append(Jv)
            col += 3
        if self._orientation:
            parts.append(phi - X[..., col : col + 3])
            jparts.append(Jphi)
        r = np.concatenate(parts, axis=-1) if len(parts) > 1 else parts[0]
        if not jacobian:
            return r, None
        return r, (np.concatenate(jparts, axis=-2) if len(jparts) > 1 else jparts[0])

    def _achieved(self, q):
        p, phi, _, _ = self._pose(q, False)
        return np.concatenate([a for a, use in ((p, self._position), (phi, self._orientation))
                               if use], axis=-1)

    def _lagrangian_hessian(self, q_v, lam):
        """``sum_i lam_i d^2 r_i / dq dq``, analytic (revolute chain identities, no differences).

        Position rows: ``d^2 p / dq_j dq_k = a_e x J_l`` with e the earlier and l the later of the
        two joints along the chain (a: world joint axes, J_l = a_l x (p - o_l)); so the weighted
        sum is ``a_e . (J_l x lam_p)``.

        Orientation rows ``phi = log(R_nom^T R)``: ``J_phi = M(phi) B`` with M the inverse right
        Jacobian and ``B = R^T Jw`` the body-frame axes b_k, whose derivatives are
        ``d b_k / dq_j = b_k x b_j`` when j comes after k and 0 otherwise. Then
        ``d (lam^T J_phi[:, k]) / dq_j = g(b_k) . J_phi[:, j] + mu . d b_k / dq_j`` with
        ``mu = M^T lam_o`` and ``g_l(b) = lam^T (dM / dphi_l) b``, written out in
        :func:`_dM_contract`. Symmetrised (exact up to round-off; tested against differences).
        """
        n = self.n_links
        shape = np.broadcast_shapes(q_v.shape[:-1], lam.shape[:-1])
        q = np.broadcast_to(q_v, shape + (n,))
        lam = np.broadcast_to(lam, shape + lam.shape[-1:])
        p, R, Jv, Jw = self.chain.pose_and_jacobian(q, True)
        rank = np.empty(n, dtype=np.intp)
        rank[self.chain.columns] = np.arange(n)
        later = rank[:, None] > rank[None, :]  # later[j, k]: joint j comes after joint k
        H = np.zeros(shape + (n, n))
        col = 0
        if self._position:
            lp = lam[..., 0:3]
            C = cross3(np.swapaxes(Jv, -1, -2), lp[..., None, :])  # (..., n, 3): J_k x lam
            M = np.einsum("...aj,...ka->...jk", Jw, C)  # M[j, k] = a_j . (J_k x lam)
            # H[j, k] = M[earlier, later]
            H = H + np.where(later, np.swapaxes(M, -1, -2), M)
            col = 3
        if self._orientation:
            lo = lam[..., col : col + 3]
            A = self.nominal_rotation.T @ R
            phi, theta = _rotation_log(A)
            Minv = _right_jacobian_inverse(phi, theta)  # (..., 3, 3)
            B = np.swapaxes(R, -1, -2) @ Jw  # (..., 3, n) body-frame axes
            Jphi = Minv @ B
            Bt = np.swapaxes(B, -1, -2)  # (..., n, 3)
            G = _dM_contract(phi, theta, lo, Bt)  # (..., n, 3): g(b_k)
            T1 = np.einsum("...ka,...aj->...jk", G, Jphi)  # T1[j, k] = g(b_k) . Jphi_j
            mu = np.einsum("...ab,...a->...b", Minv, lo)  # M^T lam
            # T2[j, k] = mu . (b_k x b_j) when j comes after k
            cross = cross3(Bt[..., None, :, :], Bt[..., :, None, :])  # [j, k] = b_k x b_j
            T2 = np.where(later, np.einsum("...jka,...a->...jk", cross, mu), 0.0)
            H = H + T1 + T2
        return 0.5 * (H + np.swapaxes(H, -1, -2))

    # ------------------------------------------------------------------ reachability
    def _reachable(self, X):
        if not self._position:
            return np.ones(X.shape[:-1], dtype=bool)  # orientations alone are not restricted
        base, d_min, d_max = self.reach_bounds
        d = np.linalg.norm(X[..., :3] - base, axis=-1)
        return (d >= d_min - 1e-12) & (d <= d_max + 1e-12)

    @property
    def reach_bounds(self):
        """``(base point (3,), d_min, d_max)`` of :func:`taskmp_drake.workspace.reach_bounds`."""
        if getattr(self, "_reach", None) is None:
            self._reach = _reach_bounds(self.arm)
        return self._reach

    def _check_ranges(self):
        lo, hi = self.bounds()
        grids = np.meshgrid(*[np.linspace(a, b, 5) for a, b in zip(lo, hi)], indexing="ij")
        G = np.stack([g.ravel() for g in grids], axis=-1)
        ok = self._reachable(G)
        if not np.all(ok):
            base, d_min, d_max = self.reach_bounds
            raise ValueError(
                f"{self.name} ranges {self.ranges} leave the {self.model}'s workspace: the "
                f"end-effector stays {d_min:.3f}-{d_max:.3f} m from the base point "
                f"{np.round(base, 4).tolist()}; e.g. {G[~ok][0].tolist()} is out of reach"
            )


class SpatialPose(_SpatialTask):
    """``ee`` pose at t_v on the iiwa14: position (x, y, z) and rotation vector (rx, ry, rz).

    Constraint rows: ``[p_ee - p*, log(R_nom^T R_ee) - r*]`` (6 rows; one redundant degree of
    freedom, the elbow's self-motion, is what the minimum-norm objective chooses).
    """

    name = "spatial-pose"
    variable_names = ("x", "y", "z", "rx", "ry", "rz")
    units = ("m", "m", "m", "rad", "rad", "rad")
    constraint_names = ("x_ee - x", "y_ee - y", "z_ee - z", "rx_ee - rx", "ry_ee - ry", "rz_ee - rz")
    _position = True
    _orientation = True


class SpatialPosition(_SpatialTask):
    """Sub-task of :class:`SpatialPose`: the ``ee`` origin at (x, y, z), orientation free."""

    name = "spatial-position"
    variable_names = ("x", "y", "z")
    units = ("m", "m", "m")
    constraint_names = ("x_ee - x", "y_ee - y", "z_ee - z")
    _position = True


class SpatialOrientation(_SpatialTask):
    """Sub-task of :class:`SpatialPose`: the ``ee`` orientation (rx, ry, rz), position free."""

    name = "spatial-orientation"
    variable_names = ("rx", "ry", "rz")
    units = ("rad", "rad", "rad")
    constraint_names = ("rx_ee - rx", "ry_ee - ry", "rz_ee - rz")
    _orientation = True


TASKS = {cls.name: cls for cls in (Task1, Task2, Task1Y11, Task1Yee)}
#: The spatial tasks on the iiwa14 (entries of :data:`TASKS`).
SPATIAL_TASKS = {cls.name: cls for cls in (SpatialPose, SpatialPosition, SpatialOrientation)}
TASKS.update(SPATIAL_TASKS)


def make_task(name, **kwargs):
    """Build a task by name: ``"task1"``, ``"task2"``, ``"task1-y11"``, ``"task1-yee"``, or the
    spatial ``"spatial-pose"``, ``"spatial-position"``, ``"spatial-orientation"``.

    Keyword arguments go to the task's constructor (``arm``, ``n_links``, ``via_time``, ``ranges``,
    ``x_c`` for the Task1 family, ``model`` for the spatial tasks).
    """
    if not isinstance(name, str) or name not in TASKS:
        raise ValueError(f"unknown task {name!r}; expected one of {sorted(TASKS)}")
    return TASKS[name](**kwargs)


def task_on_model(name, model=None, ee_frame=None, **kwargs):
    """The task ``name`` on an arm model: ``name`` is a registry name or a short spatial name of
    :data:`SPATIAL_KINDS` (``pose``, ``position``, ``orientation``); ``model`` a shipped spatial
    model or a ``.urdf`` / ``.sdf`` file (None: the task's default arm); ``ee_frame`` its
    end-effector frame. ``ValueError`` for a planar task with a model."""
    name = SPATIAL_KINDS.get(name, name)
    if model is None and ee_frame is None:
        return make_task(name, **kwargs)
    if name not in SPATIAL_TASKS:
        raise ValueError(f"a model file needs a spatial task ({', '.join(SPATIAL_KINDS)} or "
                         f"{', '.join(sorted(SPATIAL_TASKS))}), got {name!r}")
    return make_task(name, model="iiwa14" if model is None else str(model), ee_frame=ee_frame,
                     **kwargs)


def task_from_config(config):
    """Rebuild a task from :meth:`Task.config` output."""
    if not isinstance(config, dict) or "name" not in config:
        raise ValueError(f"config must be a dict from Task.config(), got {config!r}")
    kwargs = {k: v for k, v in config.items() if k != "name"}
    kwargs["ranges"] = {k: tuple(v) for k, v in kwargs["ranges"].items()}
    return make_task(config["name"], **kwargs)


# ---------------------------------------------------------------------- three sub-tasks (Task3)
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
        return np.all(self._conditions(X) >= -1e-12, axis=-1)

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

#: The sub-tasks of every composed task, in the column order of its task variable.
SUB_TASKS = {"task1": ("task1-y11", "task1-yee"), "task3": ("task3-y7", "task3-y14", "task3-yee")}
SUB_TASKS["spatial-pose"] = ("spatial-position", "spatial-orientation")

# the point sub-tasks (each constrains its own point only) and their goal tasks register here
from taskmp_drake import point_tasks as _point_tasks  # noqa: E402,F401
import taskmp_drake.sequential  # noqa: E402,F401  registers the sequential tasks into TASKS
