"""Planar N-link arms as Drake ``MultibodyPlant``s, with a fast vectorised forward-kinematics path.

Every arm has ``n_links`` links of length ``link_length`` (1 m by default) joined by revolute joints
about z, the first one attached to the world at the origin; the arm moves in the x-y plane. At
q = 0 it lies along +x. Link i (1-based) ends at its *tip*; the tip of the last link is the
end-effector, whose planar orientation is the sum of all joint angles.

The model is generated as an SDFormat string (:func:`planar_arm_sdf`) and parsed by Drake. A
generated string rather than a programmatic ``AddRigidBody`` build was chosen because the same text
is written to ``models/planar_arm_<N>.sdf`` (a test checks the files equal the generator's output),
so the files users open in a viewer and the plants the library builds can never drift apart.

Drake's FK costs about 9 microseconds per call whatever N (binding overhead, DESIGN.md); the numpy
path here evaluates a whole batch at once and agrees with the plant to round-off (tested to 1e-9).
"""

from pathlib import Path

import numpy as np

from taskmp_drake._checks import as_float_array, check_int, check_positive
from taskmp_drake.fileio import atomic_write

MODELS_DIR = Path(__file__).resolve().parent.parent / "models"


def planar_arm_sdf(n_links, link_length=1.0):
    """SDFormat text of a planar ``n_links``-link arm.

    Parameters
    ----------
    n_links : int
        Number of links (>= 1).
    link_length : float
        Length of every link in metres (> 0).

    Returns
    -------
    sdf : str
        An SDFormat 1.9 model named ``planar_arm_<n_links>`` with links ``link_1 .. link_N`` and
        revolute joints ``joint_1 .. joint_N`` about z. Each link is a uniform rod of 1 kg along its
        local +x axis, from its joint to its tip.
    """
    n_links = check_int("n_links", n_links, minimum=1)
    length = check_positive("link_length", link_length)
    mass = 1.0
    i_rod = mass * length**2 / 12.0  # uniform rod about its centre, perpendicular axes
    i_axial = 1e-4 * mass * length**2  # small but positive so the inertia is physically valid
    parts = [
        '<?xml version="1.0"?>',
        '<sdf version="1.9">',
        f'  <model name="planar_arm_{n_links}">',
    ]
    for i in range(1, n_links + 1):
        parent = "world" if i == 1 else f"link_{i - 1}"
        offset = 0.0 if i == 1 else length
        parts += [
            f'    <link name="link_{i}">',
            f'      <pose relative_to="{"__model__" if i == 1 else parent}">'
            f"{offset:.17g} 0 0 0 0 0</pose>",
            "      <inertial>",
            f"        <pose>{length / 2:.17g} 0 0 0 0 0</pose>",
            f"        <mass>{mass:.17g}</mass>",
            "        <inertia>",
            f"          <ixx>{i_axial:.17g}</ixx><iyy>{i_rod:.17g}</iyy><izz>{i_rod:.17g}</izz>",
            "          <ixy>0</ixy><ixz>0</ixz><iyz>0</iyz>",
            "        </inertia>",
            "      </inertial>",
            f'      <visual name="link_{i}_visual">',
            f"        <pose>{length / 2:.17g} 0 0 0 1.5707963267948966 0</pose>",
            f"        <geometry><cylinder><radius>0.04</radius><length>{length:.17g}</length>"
            "</cylinder></geometry>",
            "      </visual>",
            "    </link>",
            f'    <joint name="joint_{i}" type="revolute">',
            f"      <parent>{parent}</parent>",
            f"      <child>link_{i}</child>",
            "      <axis><xyz>0 0 1</xyz>"
            "<limit><lower>-1e16</lower><upper>1e16</upper></limit></axis>",
            "    </joint>",
        ]
    parts += ["  </model>", "</sdf>", ""]
    return "\n".join(parts)


def model_file(n_links):
    """Path of the shipped model file ``models/planar_arm_<n_links>.sdf`` (7 and 20 are shipped)."""
    return MODELS_DIR / f"planar_arm_{check_int('n_links', n_links, minimum=1)}.sdf"


def write_model_files(n_links_list=(7, 20), directory=MODELS_DIR):
    """Write ``planar_arm_<N>.sdf`` for each N into ``directory`` (regenerates ``models/``)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for n in n_links_list:
        path = directory / f"planar_arm_{n}.sdf"
        atomic_write(path, planar_arm_sdf(n))
        paths.append(path)
    return paths


def planar_fk(Q, link_length=1.0):
    """Joint positions of planar arms for a batch of configurations (pure numpy).

    Not validated (a hot path): NaN in Q propagates to the output, which the batched Newton
    solver in ``demos.py`` relies on to drop diverged trial steps. :class:`PlanarArm` methods
    check their input.

    Parameters
    ----------
    Q : ndarray, shape (..., n_links)
        Joint angles in radians.
    link_length : float

    Returns
    -------
    points : ndarray, shape (..., n_links + 1, 2)
        ``points[..., 0, :]`` is the base (origin) and ``points[..., i, :]`` the tip of link i.
    angles : ndarray, shape (..., n_links)
        Absolute orientation of every link (cumulative joint angles).
    """
    angles = np.cumsum(Q, axis=-1)
    steps = link_length * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    base = np.zeros(Q.shape[:-1] + (1, 2))
    return np.concatenate([base, np.cumsum(steps, axis=-2)], axis=-2), angles


def planar_tip_kinematics(Q, link_length=1.0, tips=None):
    """Positions and position Jacobians of selected link tips (pure numpy, batched).

    The one place the planar tip Jacobian is written: ``d tip_a / d q_j = z x (tip_a - base_j)``
    for every joint j at or before tip a, zero after it.

    Parameters
    ----------
    Q : ndarray, shape (..., n_links)
        Joint angles in radians.
    link_length : float
    tips : sequence of int, optional
        0-based tip indices (tip i is the end of link i + 1); default all n_links tips.

    Returns
    -------
    P : ndarray, shape (..., k, 2)
        Tip positions (k = len(tips)).
    J : ndarray, shape (..., k, 2, n_links)
        ``J[..., a, :, j] = d P[..., a, :] / d q_j``.
    angles : ndarray, shape (..., n_links)
        Cumulative joint angles (``angles[..., -1]`` is the end-effector orientation).
    """
    points, angles = planar_fk(Q, link_length)  # (..., n+1, 2)
    n = Q.shape[-1]
    tips = np.arange(n) if tips is None else np.asarray(tips, dtype=np.intp).reshape(-1)
    if tips.size and (tips.min() < 0 or tips.max() >= n):
        raise ValueError(f"tips must be 0-based tip indices in [0, {n}), got {tips.tolist()}")
    P = points[..., tips + 1, :]  # (..., k, 2)
    bases = points[..., :-1, :]  # (..., n, 2): position of joint j
    # rel[..., a, j, :] = P_a - base_j    (..., k, n, 2)
    rel = P[..., :, None, :] - bases[..., None, :, :]
    mask = (np.arange(n)[None, :] <= tips[:, None]).astype(float)  # (k, n): joint j moves tip a
    # d P_a / d q_j = z x (P_a - base_j) = (-rel_y, rel_x)    (..., k, 2, n)
    J = np.stack([-rel[..., 1], rel[..., 0]], axis=-2) * mask[:, None, :]
    return P, J, angles


class PlanarArm:
    """A planar N-link arm: a Drake ``MultibodyPlant`` plus a vectorised FK path.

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

    def __init__(self, n_links, link_length=1.0):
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
        self.plant = plant
        self._context = plant.CreateDefaultContext()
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
    def _check_q(self, Q):
        Q = as_float_array("Q", Q)
        if Q.ndim < 1 or Q.shape[-1] != self.n_links:
            raise ValueError(
                f"Q must have shape (..., {self.n_links}) for a {self.n_links}-link arm, got {Q.shape}"
            )
        return Q

    def joint_positions(self, Q):
        """Base and tip positions of every link.

        Parameters
        ----------
        Q : array_like, shape (..., n_links)

        Returns
        -------
        points : ndarray, shape (..., n_links + 1, 2)
            Row 0 is the base, row i the tip of link i.
        """
        return planar_fk(self._check_q(Q), self.link_length)[0]

    def link_tips(self, Q):
        """Tip position of every link, shape (..., n_links, 2) for Q of shape (..., n_links)."""
        return self.joint_positions(Q)[..., 1:, :]

    def end_effector_pose(self, Q):
        """End-effector pose [x, y, phi], shape (..., 3); phi = sum of joint angles (not wrapped)."""
        points, angles = planar_fk(self._check_q(Q), self.link_length)
        return np.concatenate([points[..., -1, :], angles[..., -1:]], axis=-1)

    def tip_jacobians(self, Q, tips=None):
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
        return planar_tip_kinematics(self._check_q(Q), self.link_length, tips)[1]

    # ------------------------------------------------------------------ Drake reference path
    def _set_q(self, q):
        q = self._check_q(q)
        if q.ndim != 1:
            raise ValueError(f"the plant path takes one configuration of shape ({self.n_links},)")
        self.plant.SetPositions(self._context, q)
        return q

    def plant_link_tips(self, q):
        """Tip of every link from the plant (``CalcPointsPositions``), shape (n_links, 2)."""
        self._set_q(q)
        tip = np.array([[self.link_length], [0.0], [0.0]])
        world = self.plant.world_frame()
        return np.array(
            [self.plant.CalcPointsPositions(self._context, f, tip, world)[:2, 0] for f in self._frames]
        )

    def plant_end_effector_pose(self, q):
        """End-effector [x, y, phi] from the plant's body pose (phi in (-pi, pi])."""
        self._set_q(q)
        pose = self.plant.EvalBodyPoseInWorld(self._context, self._frames[-1].body())
        tip = pose.multiply(np.array([self.link_length, 0.0, 0.0]))
        rot = pose.rotation().matrix()
        return np.array([tip[0], tip[1], np.arctan2(rot[1, 0], rot[0, 0])])

    def plant_tip_jacobian(self, q, link):
        """Translational Jacobian (2, n_links) of the tip of ``link`` (0-based index) from the plant."""
        from pydrake.multibody.tree import JacobianWrtVariable

        link = check_int("link", link, minimum=0, maximum=self.n_links - 1)
        self._set_q(q)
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
