"""The spatial family: :class:`SpatialPose` and its sub-tasks on the iiwa14 or any spatial arm."""

import functools

import numpy as np

from taskmp_drake._checks import as_float_array
from taskmp_drake.arms import SPATIAL_MODELS, Arm, PlanarArm, cross3
from taskmp_drake.kinematics import _skew
from taskmp_drake.tasks.base import REACH_TOL, TASKS, PlantRow, Task, _check_via_time, make_task

#: Below this angle (rad) the rotation log and its Jacobian use their series expansions
SMALL_ANGLE = 1e-4
#: A nominal orientation must be orthonormal to this (``R^T R = I``)
ROTATION_TOL = 1e-9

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
    small = theta < SMALL_ANGLE
    sin = np.sin(theta)
    factor = np.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * np.where(small, 1.0, sin)))
    return factor[..., None] * vee, theta


def _right_jacobian_inverse(phi, theta):
    """Inverse right Jacobian of SO(3): d phi / dt = J_r^-1(phi) omega_body, shape (..., 3, 3).

    ``J_r^-1 = I + [phi]/2 + (1/theta^2 - (1 + cos theta) / (2 theta sin theta)) [phi]^2``; the
    coefficient tends to 1/12 as theta -> 0.
    """
    small = theta < SMALL_ANGLE
    t = np.where(small, 1.0, theta)
    c = np.where(small, 1.0 / 12.0 + theta**2 / 720.0,
                 1.0 / t**2 - (1.0 + np.cos(t)) / (2.0 * t * np.sin(t)))
    K = _skew(phi)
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

    def __init_subclass__(cls, **kwargs):
        """Names, units and constraint rows follow from which parts of the pose are prescribed:
        the position (x, y, z) in metres and/or the rotation vector (rx, ry, rz) in radians."""
        super().__init_subclass__(**kwargs)
        parts = ([(_POSE_NAMES[:3], "m")] * cls._position
                 + [(_POSE_NAMES[3:], "rad")] * cls._orientation)
        cls.variable_names = tuple(v for names, _ in parts for v in names)
        cls.units = tuple(unit for names, unit in parts for _ in names)
        cls.constraint_names = tuple(f"{v}_ee - {v}" for v in cls.variable_names)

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
        self.via_time = _check_via_time(via_time)
        if nominal_rotation is None:
            nominal_rotation = spatial_task_space(arm)[0]
        R = as_float_array("nominal_rotation", nominal_rotation, shape=(3, 3))
        if not np.allclose(R.T @ R, np.eye(3), atol=ROTATION_TOL) or np.linalg.det(R) < 0:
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

    def plant_constraints(self):
        """Each prescribed pose coordinate of the end-effector equals its task variable."""
        return tuple(PlantRow(v, "ee", col) for col, v in enumerate(self.variable_names))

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
        return (d >= d_min - REACH_TOL) & (d <= d_max + REACH_TOL)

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
    _position = True
    _orientation = True


class SpatialPosition(_SpatialTask):
    """Sub-task of :class:`SpatialPose`: the ``ee`` origin at (x, y, z), orientation free."""

    name = "spatial-position"
    _position = True


class SpatialOrientation(_SpatialTask):
    """Sub-task of :class:`SpatialPose`: the ``ee`` orientation (rx, ry, rz), position free."""

    name = "spatial-orientation"
    _orientation = True

#: The spatial tasks on the iiwa14 (entries of :data:`TASKS`).
SPATIAL_TASKS = {cls.name: cls for cls in (SpatialPose, SpatialPosition, SpatialOrientation)}
TASKS.update(SPATIAL_TASKS)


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
