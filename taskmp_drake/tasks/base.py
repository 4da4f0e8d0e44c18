"""The task registry and the base class every task derives from.

:data:`TASKS` (a :class:`~taskmp_drake.registry.Registry`) maps a task name to its class; each
family module registers its classes where they are defined, and :func:`make_task` builds one by
name. :class:`Task` is the interface the solver, the trajectory optimiser and the test cycle use
(package docstring of :mod:`taskmp_drake.tasks`).
"""

import numbers
from typing import NamedTuple

import numpy as np

from taskmp_drake._checks import (as_float_array, as_trailing_array, check_int, check_positive,
                                  check_random_state)
from taskmp_drake.arms import PlanarArm, planar_fk, planar_fk_coordinates
from taskmp_drake.registry import Registry

#: Every task by name (the families register theirs; point and sequential tasks add theirs).
TASKS = Registry("task")

#: The quantities a via-constraint row may prescribe (:class:`PlantRow`)
PLANT_QUANTITIES = ("x", "y", "z", "phi", "rx", "ry", "rz")
#: A target this far outside an exact reach bound still counts as reachable (round-off)
REACH_TOL = 1e-12


class PlantRow(NamedTuple):
    """One row of a task's via constraint as the Drake plant check rebuilds it.

    ``quantity``: ``x``, ``y``, ``z`` (a point's coordinate), ``phi`` (the planar angle) or
    ``rx``, ``ry``, ``rz`` (rotation vector about the nominal orientation); ``point``: ``"ee"``
    (the end-effector) or the 1-based number of the link whose tip it is; ``target``: ``"x_c"``
    (the task's vertical line) or the column of X it equals.
    """

    quantity: str
    point: object
    target: object


def rows_from_names(task):
    """:class:`PlantRow` s read from ``task.constraint_names`` (``"<quantity>_<point> - <target>"``,
    a trailing ``*`` marking a prescribed value): the declaration of a task that gives no
    :meth:`Task.plant_constraints` of its own. ``TypeError`` for other names."""
    names = list(task.variable_names)
    rows = []
    for row in task.constraint_names:
        lhs, sep, rhs = row.partition(" - ")
        quantity, _, point = lhs.partition("_")
        rhs = rhs.rstrip("*")
        known = quantity in PLANT_QUANTITIES and (point == "ee" or point.isdigit())
        if not sep or not known or not (rhs == "x_c" or rhs in names):
            raise TypeError(f"no Drake residual for the row {row!r} of {task.name}")
        point = point if point == "ee" else int(point)
        rows.append(PlantRow(quantity, point, rhs if rhs == "x_c" else names.index(rhs)))
    return tuple(rows)


def _reach_interval(n_links, link_length):
    """Distances (lo, hi) a chain of ``n_links`` equal links can put its tip from its base."""
    if n_links == 0:
        return 0.0, 0.0
    if n_links == 1:
        return link_length, link_length
    return 0.0, n_links * link_length


def _check_via_time(via_time):
    """``via_time`` as a float in the open interval (0, 1) (``TypeError`` / ``ValueError``)."""
    if isinstance(via_time, bool) or not isinstance(via_time, numbers.Real):
        raise TypeError(f"via_time must be a real number, got {type(via_time).__name__}")
    via_time = float(via_time)
    if not (0.0 < via_time < 1.0):
        raise ValueError(f"via_time must lie in the open interval (0, 1), got {via_time}")
    return via_time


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
        self.via_time = _check_via_time(via_time)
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

    def plant_constraints(self):
        """The via constraint's rows as the Drake plant check rebuilds them from the plant's
        kinematics (:func:`taskmp_drake.demos.drake_residual_error`): one :class:`PlantRow` per
        row of :meth:`residual`, in order.

        Every family declares its own; this default reads them from ``constraint_names``
        (:func:`rows_from_names`) for a task that gives only the names.
        """
        return rows_from_names(self)


def make_task(name, **kwargs):
    """Build a task by name: ``"task1"``, ``"task2"``, ``"task1-y11"``, ``"task1-yee"``, or the
    spatial ``"spatial-pose"``, ``"spatial-position"``, ``"spatial-orientation"`` (any name of
    :data:`TASKS`).

    Keyword arguments go to the task's constructor (``arm``, ``n_links``, ``via_time``, ``ranges``,
    ``x_c`` for the Task1 family, ``model`` for the spatial tasks).
    """
    if not isinstance(name, str) or name not in TASKS:
        raise ValueError(f"unknown task {name!r}; expected one of {sorted(TASKS)}")
    return TASKS[name](**kwargs)


def task_from_config(config):
    """Rebuild a task from :meth:`Task.config` output."""
    if not isinstance(config, dict) or "name" not in config:
        raise ValueError(f"config must be a dict from Task.config(), got {config!r}")
    kwargs = {k: v for k, v in config.items() if k != "name"}
    kwargs["ranges"] = {k: tuple(v) for k, v in kwargs["ranges"].items()}
    return make_task(config["name"], **kwargs)
