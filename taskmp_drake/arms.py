"""Arms as Drake ``MultibodyPlant``s, with fast vectorised forward kinematics.

* :class:`Arm`: any serial chain of revolute joints in a finalised plant with a named end-effector
  frame (``ee`` by default). Its kinematic chain (:class:`~taskmp_drake.kinematics.KinematicChain`,
  plain numpy arrays read from the plant) gives batched poses and geometric Jacobians of the
  end-effector frame for many configurations at once; the joint limits come from the plant.
  :meth:`Arm.from_model` parses a shipped model, e.g. ``"iiwa14"`` (a spatial 7-DoF arm with the
  kinematics of a KUKA LBR iiwa 14), :meth:`Arm.from_file` any URDF or SDFormat file.
* :class:`PlanarArm`: the thesis's planar N-link arms, one case of :class:`Arm` with extra planar
  helpers (link tips, planar pose).

The shipped models, their generators and files are in :mod:`taskmp_drake.arm_models` (the
registry :data:`~taskmp_drake.arm_models.ARM_MODELS`, the one function locating model files,
:func:`~taskmp_drake.arm_models.model_file`); the numpy kinematics in
:mod:`taskmp_drake.kinematics`. Both modules' public names are importable from here as well.
"""

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from taskmp_drake._checks import as_trailing_array, check_int, check_positive
from taskmp_drake.arm_models import (ARM_MODELS, IIWA14_AXES, IIWA14_EE_Z,
                                     IIWA14_JOINT_Z, IIWA14_LIMITS_DEG, IIWA14_MASSES,
                                     MODELS_DIR, SHIPPED_MODELS, SPATIAL_MODELS, ArmModel,
                                     iiwa14_sdf, model_file, model_text, planar_arm_sdf,
                                     write_model_files)
from taskmp_drake.kinematics import (KinematicChain, cross3, planar_fk,
                                     planar_fk_coordinates, planar_tip_kinematics)

__all__ = ["Arm", "PlanarArm", "default_rest_posture", "KinematicChain", "cross3", "planar_fk",
           "planar_fk_coordinates", "planar_tip_kinematics", "ARM_MODELS", "ArmModel",
           "MODELS_DIR", "SHIPPED_MODELS", "SPATIAL_MODELS", "IIWA14_LIMITS_DEG", "IIWA14_AXES",
           "IIWA14_JOINT_Z", "IIWA14_EE_Z", "IIWA14_MASSES", "planar_arm_sdf",
           "iiwa14_sdf", "model_text", "model_file", "write_model_files"]


def default_rest_posture(lower, upper):
    """The default rest posture of an arm with joint limits ``lower``, ``upper``.

    Per joint: 0 where 0 lies strictly inside the limits (every arm shipped before the UR5e-like
    one, so their demonstrations are unchanged); otherwise the limits' midpoint moved towards 0
    as far as a quarter of the range from the limit nearest to 0, i.e. ``clip(0, lower + w/4,
    upper - w/4)`` with ``w = upper - lower``: inside the limits with room to move both ways, and
    as close to 0 as that allows.
    """
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    inside = (lower < 0.0) & (upper > 0.0)
    w = upper - lower
    with np.errstate(invalid="ignore"):
        clipped = np.clip(0.0, lower + w / 4, upper - w / 4)
    return np.where(inside, 0.0, clipped)


# ---------------------------------------------------------------------- arms from plants
def _weld_free_root(plant, instance):
    """Weld the one body of ``instance`` that no joint moves relative to a parent (the root of a
    URDF without a ``world`` link) to the world at the origin; nothing when there is none."""
    children = {int(plant.get_joint(i).child_body().index()) for i in plant.GetJointIndices()}
    roots = [plant.get_body(i) for i in plant.GetBodyIndices(instance)
             if int(i) not in children and int(i) != int(plant.world_body().index())]
    if len(roots) == 1:
        plant.WeldFrames(plant.world_frame(), roots[0].body_frame())
    elif len(roots) > 1:
        raise ValueError(f"the model has {len(roots)} unconnected root links "
                         f"({', '.join(b.name() for b in roots)}); an Arm needs one serial chain")


def _chain_from_plant(plant, ee_frame):
    """Walk from ``ee_frame``'s body to the world and build the :class:`KinematicChain`."""
    from pydrake.multibody.tree import RevoluteJoint, WeldJoint

    child_joint = {}
    for index in plant.GetJointIndices():
        joint = plant.get_joint(index)
        child_joint[int(joint.child_body().index())] = joint
    X = ee_frame.GetFixedPoseInBodyFrame()  # end-effector in its body
    body = ee_frame.body()
    world = plant.world_body().index()
    fixed, axes, columns = [X], [], []  # built from the end-effector back to the base
    while body.index() != world:
        joint = child_joint.get(int(body.index()))
        if joint is None:
            raise ValueError(f"body {body.name()!r} is not connected to the world by a joint")
        X_PF = joint.frame_on_parent().GetFixedPoseInBodyFrame()
        X_CM = joint.frame_on_child().GetFixedPoseInBodyFrame()
        if isinstance(joint, RevoluteJoint):
            fixed[-1] = X_CM.inverse().multiply(fixed[-1])
            axes.append(np.asarray(joint.revolute_axis(), dtype=float))
            columns.append(joint.position_start())
            fixed.append(X_PF)
        elif isinstance(joint, WeldJoint):
            fixed[-1] = X_PF.multiply(joint.X_FM()).multiply(X_CM.inverse()).multiply(fixed[-1])
        else:
            raise ValueError(
                f"joint {joint.name()!r} is a {type(joint).__name__}; an Arm needs a serial chain "
                "of revolute (or weld) joints only"
            )
        body = joint.parent_body()
    fixed, axes, columns = fixed[::-1], axes[::-1], columns[::-1]
    if sorted(columns) != list(range(plant.num_positions())):
        on_chain = set(columns)
        off = [plant.get_joint(i).name() for i in plant.GetJointIndices()
               if plant.get_joint(i).num_positions() > 0
               and plant.get_joint(i).position_start() not in on_chain]
        raise ValueError(
            f"the chain to {ee_frame.name()!r} has {len(columns)} revolute joints but the plant has "
            f"{plant.num_positions()} positions; an Arm needs a serial chain with every position "
            f"on it (joints off the chain: {off})"
        )
    return KinematicChain(
        np.array([X.rotation().matrix() for X in fixed]),
        np.array([X.translation() for X in fixed]),
        np.array(axes),
        np.array(columns),
        np.asarray(plant.GetPositionLowerLimits(), dtype=float),
        np.asarray(plant.GetPositionUpperLimits(), dtype=float),
    )


class Arm:
    """A serial arm of revolute joints in a finalised Drake ``MultibodyPlant``.

    Parameters
    ----------
    plant : pydrake.multibody.plant.MultibodyPlant
        Finalised, continuous or discrete; every position must be a revolute joint on the chain
        from the world to ``ee_frame``'s body (welds anywhere on it are allowed).
    ee_frame : str
        Name of the end-effector frame (a body frame or a fixed offset frame, e.g. SDFormat's
        ``<frame name="ee" attached_to=...>`` or a URDF link on a fixed joint such as ``tool0``).
    model_instance : ModelInstanceIndex, optional
        Where to look the frame up (default: any instance holding a frame of that name).
    q_rest : array_like, shape (n_joints,), optional
        Rest posture: every demonstration starts and ends there at rest. Default
        :func:`default_rest_posture` of the limits (0 where 0 is inside them).

    Attributes
    ----------
    plant, chain : MultibodyPlant, KinematicChain
    n_joints, n_links : int
        Number of joints (``n_links`` is the name the tasks and the trajectory code use).
    lower, upper : ndarray, shape (n_joints,)
        Joint position limits from the plant (``-inf``/``inf`` when unlimited).
    q_rest : ndarray, shape (n_joints,)
    model : str or None
        Where the plant came from, to rebuild it elsewhere (a worker process, a cached dataset):
        a shipped model name (:meth:`from_model`), an absolute file path (:meth:`from_file`), or
        None for a plant built by the caller.
    model_sha256 : str or None
        SHA-256 of the file of :meth:`from_file` (None otherwise).
    """

    def __init__(self, plant, ee_frame="ee", model_instance=None, q_rest=None):
        self._init_arm(plant, ee_frame, model_instance, q_rest)

    def _init_arm(self, plant, ee_frame, model_instance, q_rest=None):
        from pydrake.multibody.tree import ModelInstanceIndex

        if not plant.is_finalized():
            raise ValueError("the plant must be finalised before building an Arm")
        if not isinstance(ee_frame, str):
            raise TypeError(f"ee_frame must be a frame name, got {type(ee_frame).__name__}")
        try:
            frame = (plant.GetFrameByName(ee_frame) if model_instance is None
                     else plant.GetFrameByName(ee_frame, model_instance))
        except RuntimeError:
            instances = ([model_instance] if model_instance is not None else
                         [plant.GetModelInstanceByName(plant.GetModelInstanceName(
                             ModelInstanceIndex(k))) for k in range(plant.num_model_instances())])
            names = sorted({plant.get_frame(i).name() for m in instances
                            for i in plant.GetFrameIndices(m)} - {"", "__model__"})
            raise ValueError(f"the plant has no frame {ee_frame!r}; its frames: "
                             f"{', '.join(names)}") from None
        self.plant = plant
        self.ee_frame_name = ee_frame
        self._ee_frame = frame
        self.chain = _chain_from_plant(plant, frame)
        self.n_joints = plant.num_positions()
        self.n_links = self.n_joints  # the name the tasks and the trajectory code use
        self.lower, self.upper = self.chain.lower.copy(), self.chain.upper.copy()
        self.q_rest = self._check_rest(q_rest)
        self._context = plant.CreateDefaultContext()
        self.model = getattr(self, "model", None)
        self.model_sha256 = getattr(self, "model_sha256", None)

    def _check_rest(self, q_rest):
        if q_rest is None:
            return default_rest_posture(self.lower, self.upper)
        q_rest = as_trailing_array("q_rest", q_rest, self.n_joints,
                                   f" for a {self.n_joints}-joint arm")
        if q_rest.ndim != 1 or not np.all(np.isfinite(q_rest)):
            raise ValueError(f"q_rest must be one finite posture of shape ({self.n_joints},)")
        bad = np.flatnonzero((q_rest < self.lower) | (q_rest > self.upper))
        if bad.size:
            raise ValueError(f"q_rest is outside the joint limits at joints {bad.tolist()}: "
                             f"{q_rest[bad].tolist()} not in [{self.lower[bad].tolist()}, "
                             f"{self.upper[bad].tolist()}]")
        return q_rest.astype(float).copy()

    @classmethod
    def from_model(cls, name, ee_frame=None, q_rest=None):
        """Parse a shipped model (:func:`model_file`) into a continuous plant and wrap it.

        ``ee_frame`` defaults to the model's own (``ee``; ``tool0`` for ``ur5e``). A model of
        :data:`ARM_MODELS` whose file is not written (yet) is parsed from its generator's text.
        """
        from pydrake.multibody.parsing import Parser
        from pydrake.multibody.plant import MultibodyPlant

        if ee_frame is None:
            ee_frame = SPATIAL_MODELS.get(name, {}).get("ee_frame", "ee")
        plant = MultibodyPlant(time_step=0.0)
        path, parser = model_file(name), Parser(plant)
        (instance,) = (parser.AddModels(str(path)) if path.is_file() else
                       parser.AddModelsFromString(model_text(name), path.suffix[1:]))
        plant.Finalize()
        arm = cls.__new__(cls)
        arm.model = name
        arm._init_arm(plant, ee_frame, instance, q_rest)
        return arm

    @classmethod
    def from_file(cls, path, ee_frame="ee", q_rest=None):
        """Parse a URDF or SDFormat file with Drake's ``Parser`` and wrap the arm it describes.

        Parameters
        ----------
        path : str or Path
            A ``.urdf`` or ``.sdf`` file holding one model: a serial chain of revolute joints,
            every one with finite position limits. A root link without a joint to the world (a
            URDF without a ``world`` link) is welded to the world at the origin.
        ee_frame : str
            The end-effector frame (e.g. ``"tool0"``).
        q_rest : array_like, optional
            Rest posture (default :func:`default_rest_posture`).

        Raises
        ------
        FileNotFoundError
            No such file.
        ValueError
            Another suffix; a file Drake cannot parse (its message is included); no frame of
            that name (the message lists the model's frames); a chain that is not serial or has
            other than revolute joints; a joint without finite limits.
        """
        import hashlib

        from pydrake.multibody.parsing import Parser
        from pydrake.multibody.plant import MultibodyPlant

        if not isinstance(ee_frame, str):
            raise TypeError(f"ee_frame must be a frame name, got {type(ee_frame).__name__}")
        path = Path(path).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"no model file {str(path)!r}")
        if path.suffix.lower() not in (".urdf", ".sdf"):
            raise ValueError(f"{path}: expected a .urdf or .sdf file, got {path.suffix!r}")
        path = path.resolve()
        data = path.read_bytes()
        plant = MultibodyPlant(time_step=0.0)
        try:
            instances = Parser(plant).AddModels(str(path))
        except RuntimeError as exc:
            hint = ("; the file names package:// resources: parse it with your own Parser whose "
                    "package_map knows the package, then use Arm(plant, ee_frame)"
                    if "package://" in str(exc) else "")
            raise ValueError(f"Drake cannot parse {path}: {exc}{hint}") from None
        if len(instances) != 1:
            raise ValueError(f"{path} holds {len(instances)} models; an Arm needs exactly one")
        (instance,) = instances
        _weld_free_root(plant, instance)
        plant.Finalize()
        arm = cls.__new__(cls)
        arm.model = str(path)
        arm.model_sha256 = hashlib.sha256(data).hexdigest()
        arm._init_arm(plant, ee_frame, instance, q_rest)
        unlimited = [plant.get_joint(i).name() for i in plant.GetJointIndices()
                     if plant.get_joint(i).num_positions() == 1
                     and not (np.isfinite(plant.get_joint(i).position_lower_limits()[0])
                              and np.isfinite(plant.get_joint(i).position_upper_limits()[0]))]
        if unlimited:
            raise ValueError(f"{path}: joints {unlimited} have no finite position limits (a URDF "
                             "'continuous' joint, or a revolute joint without <limit lower= "
                             "upper=>); the demonstrations keep every joint within its limits, "
                             "so give each joint its limits")
        return arm

    def __repr__(self):
        return f"Arm(n_joints={self.n_joints}, ee_frame={self.ee_frame_name!r})"

    def _check_config(self, Q, part="joint"):
        """Q as an array (..., n_joints); errors name the arm an ``n``-``part`` arm."""
        return as_trailing_array("Q", Q, self.n_joints, f" for a {self.n_joints}-{part} arm")

    def within_limits(self, Q: ArrayLike, tol: float = 0.0):
        """Whether every joint of each configuration is within [lower - tol, upper + tol]."""
        Q = self._check_config(Q)
        return np.all((Q >= self.lower - tol) & (Q <= self.upper + tol), axis=-1)

    # ------------------------------------------------------------------ fast numpy path
    def ee_pose(self, Q: ArrayLike):
        """End-effector position (..., 3) and rotation matrix (..., 3, 3) in the world frame."""
        p, R, _, _ = self.chain.pose_and_jacobian(self._check_config(Q), jacobian=False)
        return p, R

    def ee_jacobian(self, Q: ArrayLike) -> np.ndarray:
        """Geometric Jacobian of the end-effector frame, shape (..., 6, n): rows angular, linear.

        Same layout as Drake's ``CalcJacobianSpatialVelocity`` (``kQDot``, about the frame origin,
        expressed in the world): rows 0-2 the angular velocity, 3-5 the origin's velocity.
        """
        _, _, Jv, Jw = self.chain.pose_and_jacobian(self._check_config(Q))
        return np.concatenate([Jw, Jv], axis=-2)

    def link_frame_origins(self, Q: ArrayLike):
        """Origins of the joint frames and the end-effector, (..., n + 1, 3): the arm's skeleton."""
        return self.chain.frames(self._check_config(Q))[0]

    # ------------------------------------------------------------------ Drake reference path
    def _set_config(self, q, part="joint"):
        """Set the plant context's positions to the one configuration ``q`` (n_joints,)."""
        q = self._check_config(q, part)
        if q.ndim != 1:
            raise ValueError(f"the plant path takes one configuration of shape ({self.n_joints},)")
        self.plant.SetPositions(self._context, q)
        return q

    def plant_ee_pose(self, q: ArrayLike):
        """End-effector position (3,) and rotation (3, 3) from the plant."""
        self._set_config(q)
        X = self._ee_frame.CalcPoseInWorld(self._context)
        return np.asarray(X.translation()), np.asarray(X.rotation().matrix())

    def plant_ee_jacobian(self, q: ArrayLike) -> np.ndarray:
        """``CalcJacobianSpatialVelocity`` of the end-effector frame origin, shape (6, n)."""
        from pydrake.multibody.tree import JacobianWrtVariable

        self._set_config(q)
        world = self.plant.world_frame()
        return np.asarray(self.plant.CalcJacobianSpatialVelocity(
            self._context, JacobianWrtVariable.kQDot, self._ee_frame, np.zeros(3), world, world))


class PlanarArm(Arm):
    """A planar N-link arm: a Drake ``MultibodyPlant`` plus a vectorised FK path.

    An :class:`Arm` (end-effector frame ``ee`` at the tip of the last link) with planar helpers.

    Parameters
    ----------
    n_links : int
        Number of links (>= 1); 7 and 20 are the thesis's arms, any N works.
    link_length : float
        Length of each link in metres.

    Attributes
    ----------
    plant : pydrake.multibody.plant.MultibodyPlant
        The finalised plant, parsed from :func:`planar_arm_sdf`.
    n_links, link_length : int, float

    Notes
    -----
    Conventions used everywhere in the package: links and tips are numbered 1..N in names
    (``link_11``) and 0..N-1 in array indices, so the tip of link 11 is ``link_tips(Q)[..., 10, :]``.
    """

    def __init__(self, n_links: int, link_length: float = 1.0) -> None:
        from pydrake.multibody.parsing import Parser
        from pydrake.multibody.plant import MultibodyPlant

        self.n_links = check_int("n_links", n_links, minimum=1)
        self.link_length = check_positive("link_length", link_length)
        self.sdf = planar_arm_sdf(self.n_links, self.link_length)
        plant = MultibodyPlant(time_step=0.0)
        (self.model_instance,) = Parser(plant).AddModelsFromString(self.sdf, "sdf")
        plant.Finalize()
        if plant.num_positions() != self.n_links:
            raise RuntimeError(
                f"parsed plant has {plant.num_positions()} positions, expected {self.n_links}"
            )
        self._init_arm(plant, "ee", self.model_instance)
        self._frames = [
            plant.GetBodyByName(f"link_{i}", self.model_instance).body_frame()
            for i in range(1, self.n_links + 1)
        ]
        self._joints = [
            plant.GetJointByName(f"joint_{i}", self.model_instance) for i in range(1, self.n_links + 1)
        ]

    def __repr__(self):
        return f"PlanarArm(n_links={self.n_links}, link_length={self.link_length:g})"

    @property
    def reach(self):
        """Maximum distance of the end-effector from the base (n_links * link_length)."""
        return self.n_links * self.link_length

    # ------------------------------------------------------------------ fast numpy path
    def joint_positions(self, Q: ArrayLike) -> np.ndarray:
        """Base and tip positions of every link, shape (..., n_links + 1, 2) for Q of shape
        (..., n_links): row 0 is the base, row i the tip of link i."""
        return planar_fk(self._check_config(Q, "link"), self.link_length)[0]

    def link_tips(self, Q: ArrayLike) -> np.ndarray:
        """Tip position of every link, shape (..., n_links, 2) for Q of shape (..., n_links)."""
        return self.joint_positions(Q)[..., 1:, :]

    def end_effector_pose(self, Q: ArrayLike) -> np.ndarray:
        """End-effector pose [x, y, phi], shape (..., 3); phi = sum of joint angles (not wrapped)."""
        points, angles = planar_fk(self._check_config(Q, "link"), self.link_length)
        return np.concatenate([points[..., -1, :], angles[..., -1:]], axis=-1)

    def tip_jacobians(self, Q: ArrayLike, tips: Sequence[int] | None = None) -> np.ndarray:
        """Jacobians of link tip positions with respect to q (:func:`planar_tip_kinematics`).

        Parameters
        ----------
        Q : array_like, shape (..., n_links)
        tips : sequence of int, optional
            0-based tips to return (default all); ``[n_links - 1]`` is the end-effector alone.

        Returns
        -------
        J : ndarray, shape (..., k, 2, n_links)
            ``J[..., i, :, j]`` = d tip_i / d q_j; zero for j > i (k = n_links by default). The
            end-effector orientation's Jacobian is a row of ones and is not included.
        """
        return planar_tip_kinematics(self._check_config(Q, "link"), self.link_length, tips)[1]

    # ------------------------------------------------------------------ Drake reference path
    def plant_link_tips(self, q: ArrayLike) -> np.ndarray:
        """Tip of every link from the plant (``CalcPointsPositions``), shape (n_links, 2)."""
        self._set_config(q, "link")
        tip = np.array([[self.link_length], [0.0], [0.0]])
        world = self.plant.world_frame()
        return np.array(
            [self.plant.CalcPointsPositions(self._context, f, tip, world)[:2, 0] for f in self._frames]
        )

    def plant_end_effector_pose(self, q: ArrayLike):
        """End-effector [x, y, phi] from the plant's body pose (phi in (-pi, pi])."""
        self._set_config(q, "link")
        pose = self.plant.EvalBodyPoseInWorld(self._context, self._frames[-1].body())
        tip = pose.multiply(np.array([self.link_length, 0.0, 0.0]))
        rot = pose.rotation().matrix()
        return np.array([tip[0], tip[1], np.arctan2(rot[1, 0], rot[0, 0])])

    def plant_tip_jacobian(self, q: ArrayLike, link: int):
        """Translational Jacobian (2, n_links) of the tip of ``link`` (0-based index) from the plant."""
        from pydrake.multibody.tree import JacobianWrtVariable

        link = check_int("link", link, minimum=0, maximum=self.n_links - 1)
        self._set_config(q, "link")
        world = self.plant.world_frame()
        J = self.plant.CalcJacobianTranslationalVelocity(
            self._context,
            JacobianWrtVariable.kQDot,
            self._frames[link],
            np.array([self.link_length, 0.0, 0.0]),
            world,
            world,
        )
        return J[:2]
