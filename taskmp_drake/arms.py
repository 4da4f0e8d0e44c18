"""Arms as Drake ``MultibodyPlant``s, with fast vectorised forward kinematics.

* :class:`Arm`: any serial chain of revolute joints in a finalised plant with a named end-effector
  frame (``ee`` by default). Its kinematic chain (:class:`KinematicChain`, plain numpy arrays read
  from the plant) gives batched poses and geometric Jacobians of the end-effector frame for many
  configurations at once; the joint limits come from the plant. :meth:`Arm.from_model` parses a
  shipped model, e.g. ``"iiwa14"`` (a spatial 7-DoF arm with the kinematics of a KUKA LBR iiwa 14,
  :func:`iiwa14_sdf`).
* :class:`PlanarArm`: the thesis's planar N-link arms, one case of :class:`Arm` with extra planar
  helpers (link tips, planar pose).

Model files are located by one function, :func:`model_file`.

Planar arms
-----------

Every arm has ``n_links`` links of length ``link_length`` (1 m by default) joined by revolute joints
about z, the first one attached to the world at the origin; the arm moves in the x-y plane. At
q = 0 it lies along +x. Link i (1-based) ends at its *tip*; the tip of the last link is the
end-effector, whose planar orientation is the sum of all joint angles.

The model is generated as an SDFormat string (:func:`planar_arm_sdf`) and parsed by Drake. A
generated string rather than a programmatic ``AddRigidBody`` build was chosen because the same text
is written to ``models/planar_arm_<N>.sdf`` (a test checks the files equal the generator's output),
so the files users open in a viewer and the plants the library builds can never drift apart.

Drake's FK costs about 9 microseconds per call whatever N (binding overhead, docs/design.md); the numpy
path here evaluates a whole batch at once and agrees with the plant to round-off (tested to 1e-9).
"""

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from taskmp_drake._checks import as_trailing_array, check_int, check_positive
from taskmp_drake._paths import models_dir
from taskmp_drake.fileio import atomic_write

def _models_dir():
    return models_dir()


MODELS_DIR = _models_dir()  # package data ``taskmp_drake.models`` (the repository's models/)


def planar_arm_sdf(n_links: int, link_length: float = 1.0) -> str:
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
    parts += [
        f'    <frame name="ee" attached_to="link_{n_links}">',
        f"      <pose>{length:.17g} 0 0 0 0 0</pose>",
        "    </frame>",
        "  </model>", "</sdf>", "",
    ]
    return "\n".join(parts)


#: Joint limits of the KUKA LBR iiwa 14 (degrees, symmetric), from its public data sheet.
IIWA14_LIMITS_DEG = (170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0)
#: Axis of every iiwa joint in its (unrotated) link frame: alternating z and y.
IIWA14_AXES = ("0 0 1", "0 1 0", "0 0 1", "0 1 0", "0 0 1", "0 1 0", "0 0 1")
#: Height of joints 1..7 above the base at q = 0 (arm upright), metres. The public link offsets are
#: 0.36 (base to joint 2), 0.42 (joint 2 to 4), 0.40 (joint 4 to 6) and 0.126 (joint 6 to the
#: flange); joints 1, 3, 5 and 7 turn about the chain's own axis, so where they sit along it does
#: not change the kinematics (the values follow the real arm's housings).
IIWA14_JOINT_Z = (0.1575, 0.36, 0.5645, 0.78, 0.9645, 1.18, 1.261)
IIWA14_EE_Z = 1.306  # flange: joint 6 + 0.126
IIWA14_MASSES = (5.0, 4.0, 4.0, 3.0, 2.7, 1.7, 1.8, 0.3)  # link_0 (base) .. link_7, kg (approximate)


def iiwa14_sdf():
    """SDFormat text of a spatial 7-DoF arm with the kinematics of a KUKA LBR iiwa 14.

    Links ``link_0`` (the base, welded to the world at the origin) to ``link_7``, revolute joints
    ``joint_1 .. joint_7`` about z, y, z, y, z, y, z of their link frames, which are all parallel to
    the world frame at q = 0, where the arm stands upright along +z. The end-effector frame ``ee``
    is the flange, 0.126 m above joint 6 on link 7. Every link carries a solid-cylinder inertia
    (radius 0.06 m, from its joint to the next one) of an approximate mass; joint limits are
    :data:`IIWA14_LIMITS_DEG`.
    """
    z = (0.0,) + IIWA14_JOINT_Z  # origin of link_0 .. link_7
    ends = z[1:] + (IIWA14_EE_Z,)  # where each link ends (the next joint, or the flange)
    radius = 0.06
    parts = ['<?xml version="1.0"?>', '<sdf version="1.9">', '  <model name="iiwa14">']
    for i in range(8):
        length = ends[i] - z[i]
        m = IIWA14_MASSES[i]
        i_perp = m * (3 * radius**2 + length**2) / 12.0
        i_axial = m * radius**2 / 2.0
        parts += [
            f'    <link name="link_{i}">',
            f"      <pose>0 0 {z[i]:.17g} 0 0 0</pose>",
            "      <inertial>",
            f"        <pose>0 0 {length / 2:.17g} 0 0 0</pose>",
            f"        <mass>{m:.17g}</mass>",
            "        <inertia>",
            f"          <ixx>{i_perp:.17g}</ixx><iyy>{i_perp:.17g}</iyy><izz>{i_axial:.17g}</izz>",
            "          <ixy>0</ixy><ixz>0</ixz><iyz>0</iyz>",
            "        </inertia>",
            "      </inertial>",
            f'      <visual name="link_{i}_visual">',
            f"        <pose>0 0 {length / 2:.17g} 0 0 0</pose>",
            f"        <geometry><cylinder><radius>{radius:.17g}</radius><length>{length:.17g}"
            "</length></cylinder></geometry>",
            "      </visual>",
            "    </link>",
        ]
        if i == 0:
            parts += [
                '    <joint name="base_weld" type="fixed">',
                "      <parent>world</parent>",
                "      <child>link_0</child>",
                "    </joint>",
            ]
        else:
            lim = np.deg2rad(IIWA14_LIMITS_DEG[i - 1])
            parts += [
                f'    <joint name="joint_{i}" type="revolute">',
                f"      <parent>link_{i - 1}</parent>",
                f"      <child>link_{i}</child>",
                f"      <axis><xyz>{IIWA14_AXES[i - 1]}</xyz>"
                f"<limit><lower>{-lim:.17g}</lower><upper>{lim:.17g}</upper></limit></axis>",
                "    </joint>",
            ]
    parts += [
        '    <frame name="ee" attached_to="link_7">',
        f"      <pose>0 0 {IIWA14_EE_Z - z[7]:.17g} 0 0 0</pose>",
        "    </frame>",
        "  </model>", "</sdf>", "",
    ]
    return "\n".join(parts)


def _model_text(name):
    """Generator output of a shipped model name (``planar_arm_<N>``, ``iiwa14`` or ``ur5e``)."""
    if name == "iiwa14":
        return iiwa14_sdf()
    if name == "ur5e":
        from taskmp_drake.ur5e_model import ur5e_urdf

        return ur5e_urdf()
    if name.startswith("planar_arm_") and name[len("planar_arm_"):].isdigit():
        return planar_arm_sdf(int(name[len("planar_arm_"):]))
    raise ValueError(f"unknown model {name!r}; expected one of 'iiwa14', 'ur5e' or "
                     "'planar_arm_<N>'")


def _model_suffix(name):
    return ".urdf" if name == "ur5e" else ".sdf"


def model_file(name: str):
    """Path of a shipped model file: the one place model files are located.

    Parameters
    ----------
    name : str or int
        ``"iiwa14"``, ``"ur5e"``, ``"planar_arm_7"``, ``"planar_arm_20"``; an int N means
        ``planar_arm_<N>``.
    """
    if isinstance(name, (int, np.integer)) and not isinstance(name, bool):
        name = f"planar_arm_{check_int('n_links', name, minimum=1)}"
    if not isinstance(name, str):
        raise TypeError(f"model name must be a str or an int, got {type(name).__name__}")
    _model_text(name)  # validates the name
    return MODELS_DIR / f"{name}{_model_suffix(name)}"


SHIPPED_MODELS = ("planar_arm_7", "planar_arm_20", "iiwa14", "ur5e")

#: What the spatial tasks need to know about a shipped spatial model beyond its file: the
#: end-effector frame, and, for the iiwa14, the nominal orientation and task ranges that have
#: been its defaults since before ranges were derived from the workspace (kept so its
#: demonstration sets and cell keys stay the same). A model without ``ranges`` gets them from its
#: sampled workspace (:mod:`taskmp_drake.workspace`).
SPATIAL_MODELS = {
    "iiwa14": {
        "ee_frame": "ee",
        # the tool axis (the ee frame's z) along world +x, the ee frame's x axis down
        "nominal_rotation": ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0)),
        "ranges": {"x": (0.55, 0.70), "y": (-0.15, 0.15), "z": (0.30, 0.55),
                   "rx": (-0.4, 0.4), "ry": (-0.4, 0.4), "rz": (-0.4, 0.4)},
    },
    "ur5e": {"ee_frame": "tool0"},
}


def write_model_files(names=SHIPPED_MODELS, directory=MODELS_DIR):
    """Write each shipped model's file into ``directory`` (regenerates ``models/``)."""

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for name in names:
        name = f"planar_arm_{name}" if isinstance(name, (int, np.integer)) else name
        path = directory / f"{name}{_model_suffix(name)}"
        atomic_write(path, _model_text(name))
        paths.append(path)
    return paths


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
    angles, px, py = planar_fk_coordinates(Q, link_length)
    return np.stack([px, py], axis=-1), angles


def planar_fk_coordinates(Q, link_length):
    """Cumulative angles (..., n) and the x and y coordinates (..., n + 1) of the base and tips.

    The one FK pass of :func:`planar_fk` and :func:`planar_tip_kinematics`: each coordinate is a
    running sum over a contiguous axis (the same sequential additions as summing the stacked
    steps, so the same bits), with the trigonometry computed once per call.
    """
    angles = np.cumsum(Q, axis=-1)
    lead, n = Q.shape[:-1], Q.shape[-1]
    px, py = np.empty(lead + (n + 1,)), np.empty(lead + (n + 1,))
    px[..., 0] = 0.0
    py[..., 0] = 0.0
    np.cumsum(np.multiply(link_length, np.cos(angles)), axis=-1, out=px[..., 1:])
    np.cumsum(np.multiply(link_length, np.sin(angles)), axis=-1, out=py[..., 1:])
    return angles, px, py


def planar_tip_kinematics(Q: ArrayLike, link_length: float = 1.0, tips: Sequence[int] | None = None) -> tuple:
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
    n = Q.shape[-1]
    tips = np.arange(n) if tips is None else np.asarray(tips, dtype=np.intp).reshape(-1)
    if tips.size and (tips.min() < 0 or tips.max() >= n):
        raise ValueError(f"tips must be 0-based tip indices in [0, {n}), got {tips.tolist()}")
    angles, px, py = planar_fk_coordinates(Q, link_length)  # (..., n), (..., n + 1) twice
    Px, Py = px[..., tips + 1], py[..., tips + 1]  # (..., k)
    mask = (np.arange(n)[None, :] <= tips[:, None]).astype(float)  # (k, n): joint j moves tip a
    # d P_a / d q_j = z x (P_a - base_j) = (base_j,y - P_a,y, P_a,x - base_j,x)    (..., k, 2, n)
    # (b - a is exactly -(a - b) in floating point: the same bits as negating the difference)
    J = np.empty(Q.shape[:-1] + (tips.size, 2, n))
    np.subtract(py[..., None, :n], Py[..., :, None], out=J[..., 0, :])
    np.subtract(Px[..., :, None], px[..., None, :n], out=J[..., 1, :])
    J *= mask[:, None, :]
    return np.stack([Px, Py], axis=-1), J, angles


# ---------------------------------------------------------------------- general serial arms
def cross3(a: ArrayLike, b: ArrayLike):
    """Cross product over the last axis (size 3) with broadcasting; a lean ``np.cross``.

    ``np.cross`` moves axes and normalises arguments on every call, which dominated the solver's
    small batched kinematics; this writes the three components directly.
    """
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def _skew(v):
    """Cross-product matrices of vectors, (..., 3) -> (..., 3, 3)."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


class KinematicChain:
    """Forward kinematics of a serial chain of revolute joints as plain numpy arrays (picklable).

    The end-effector pose is ``X_WE(q) = F_0 Rot(a_1, q_1) F_1 ... Rot(a_n, q_n) F_n``: fixed
    transforms ``F_i`` (rotation ``R_fixed[i]``, translation ``p_fixed[i]``) between the joint
    frames, read once from the plant, and rotations about the unit axes ``axes[i]`` of the joint
    frames (Rodrigues' formula, evaluated for the whole batch at once).

    Parameters
    ----------
    R_fixed : ndarray, shape (n + 1, 3, 3)
    p_fixed : ndarray, shape (n + 1, 3)
    axes : ndarray, shape (n, 3)
        Unit joint axes, each in its joint frame.
    columns : ndarray, shape (n,) int
        Index in q of each joint, in chain order from the base.
    lower, upper : ndarray, shape (n,)
        Joint limits in q order.
    """

    def __init__(self, R_fixed, p_fixed, axes, columns, lower: ArrayLike, upper: ArrayLike) -> None:
        self.R_fixed = np.asarray(R_fixed, dtype=float)
        self.p_fixed = np.asarray(p_fixed, dtype=float)
        self.axes = np.asarray(axes, dtype=float)
        self.columns = np.asarray(columns, dtype=np.intp)
        self.lower = np.asarray(lower, dtype=float)
        self.upper = np.asarray(upper, dtype=float)
        self.n = len(self.axes)
        K = _skew(self.axes)  # (n, 3, 3)
        K2 = K @ K
        Rf, pf = self.R_fixed[1:], self.p_fixed[1:, :, None]  # fixed transform after joint i
        # (n, 13, 3): [Rf, K Rf, K^2 Rf, pf, K pf, K^2 pf, a]^T for the one GEMM per joint
        fold = np.concatenate([Rf, K @ Rf, K2 @ Rf, pf, K @ pf, K2 @ pf, self.axes[:, :, None]],
                              axis=-1)
        self._fold_T = np.ascontiguousarray(np.swapaxes(fold, -1, -2))

    def frames(self, Q: ArrayLike) -> tuple:
        """World poses of the joint frames and the end-effector (pure numpy, batched, unchecked).

        Parameters
        ----------
        Q : ndarray, shape (..., n)

        Returns
        -------
        origins : ndarray, shape (..., n + 1, 3)
            Origins of joint frames 1..n (each after its fixed transform, before its rotation),
            then the end-effector.
        axes : ndarray, shape (..., n, 3)
            World directions of the joint axes.
        R : ndarray, shape (..., 3, 3)
            End-effector orientation.
        """
        shape = Q.shape[:-1]
        Qc = Q.reshape(-1, Q.shape[-1])[:, self.columns]  # (N, n) chain order
        N = Qc.shape[0]
        # Layout for one plain GEMM per joint: RT[b, 3 k + a] = R_k[a, b] (column b of the k-th
        # rotation in row b), so R_k M for a fixed M (3, c) is the (c, 3N) product M^T RT.
        s3 = np.repeat(np.sin(Qc), 3, axis=0).T  # (n, 3N): the joint's sine per row (k, a)
        c3 = np.repeat(1.0 - np.cos(Qc), 3, axis=0).T
        RT = np.tile(self.R_fixed[0].T, (1, N))  # (3, 3N)
        p = np.tile(self.p_fixed[0], N)  # (3N,): p[3 k + a]
        origins = np.empty((self.n + 1, 3 * N))
        axes = np.empty((self.n, 3 * N))
        for i in range(self.n):
            origins[i] = p
            # Rot(a, q) = I + sin q K + (1 - cos q) K^2 (Rodrigues) folded with the next fixed
            # transform: G = [Rf, K Rf, K^2 Rf, pf, K pf, K^2 pf, a]^T R^T   (13, 3N)
            G = self._fold_T[i] @ RT
            si, ci = s3[i], c3[i]
            axes[i] = G[12]
            p = p + G[9] + si * G[10] + ci * G[11]
            RT = G[0:3] + si * G[3:6] + ci * G[6:9]
        origins[self.n] = p
        origins = origins.reshape(self.n + 1, N, 3).transpose(1, 0, 2)
        axes = axes.reshape(self.n, N, 3).transpose(1, 0, 2)
        R = RT.reshape(3, N, 3).transpose(1, 2, 0)
        return (origins.reshape(shape + (self.n + 1, 3)), axes.reshape(shape + (self.n, 3)),
                R.reshape(shape + (3, 3)))

    def pose_and_jacobian(self, Q: ArrayLike, jacobian: bool = True) -> tuple:
        """End-effector position, orientation and geometric Jacobians (batched, unchecked).

        Returns
        -------
        p : ndarray, shape (..., 3)
        R : ndarray, shape (..., 3, 3)
        Jv, Jw : ndarray, shape (..., 3, n) or None
            Translational and angular velocity Jacobians in the world frame, columns in q order:
            ``Jv[:, j] = a_j x (p - o_j)``, ``Jw[:, j] = a_j`` for revolute joints.
        """
        origins, axes, R = self.frames(Q)
        p = origins[..., -1, :]
        if not jacobian:
            return p, R, None, None
        Jv_c = cross3(axes, p[..., None, :] - origins[..., :-1, :])  # (..., n, 3) chain order
        Jv = np.zeros(Q.shape[:-1] + (3, Q.shape[-1]))
        Jw = np.zeros_like(Jv)
        Jv[..., self.columns] = np.swapaxes(Jv_c, -1, -2)
        Jw[..., self.columns] = np.swapaxes(axes, -1, -2)
        return p, R, Jv, Jw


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

        ``ee_frame`` defaults to the model's own (``ee``; ``tool0`` for ``ur5e``).
        """
        from pydrake.multibody.parsing import Parser
        from pydrake.multibody.plant import MultibodyPlant

        if ee_frame is None:
            ee_frame = SPATIAL_MODELS.get(name, {}).get("ee_frame", "ee")
        plant = MultibodyPlant(time_step=0.0)
        (instance,) = Parser(plant).AddModels(str(model_file(name)))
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

    def _check_config(self, Q):
        return as_trailing_array("Q", Q, self.n_joints, f" for a {self.n_joints}-joint arm")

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
    def _set_config(self, q):
        q = self._check_config(q)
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
    def _check_q(self, Q):
        return as_trailing_array("Q", Q, self.n_links, f" for a {self.n_links}-link arm")

    def joint_positions(self, Q: ArrayLike) -> np.ndarray:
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

    def link_tips(self, Q: ArrayLike) -> np.ndarray:
        """Tip position of every link, shape (..., n_links, 2) for Q of shape (..., n_links)."""
        return self.joint_positions(Q)[..., 1:, :]

    def end_effector_pose(self, Q: ArrayLike) -> np.ndarray:
        """End-effector pose [x, y, phi], shape (..., 3); phi = sum of joint angles (not wrapped)."""
        points, angles = planar_fk(self._check_q(Q), self.link_length)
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
        return planar_tip_kinematics(self._check_q(Q), self.link_length, tips)[1]

    # ------------------------------------------------------------------ Drake reference path
    def _set_q(self, q):
        q = self._check_q(q)
        if q.ndim != 1:
            raise ValueError(f"the plant path takes one configuration of shape ({self.n_links},)")
        self.plant.SetPositions(self._context, q)
        return q

    def plant_link_tips(self, q: ArrayLike) -> np.ndarray:
        """Tip of every link from the plant (``CalcPointsPositions``), shape (n_links, 2)."""
        self._set_q(q)
        tip = np.array([[self.link_length], [0.0], [0.0]])
        world = self.plant.world_frame()
        return np.array(
            [self.plant.CalcPointsPositions(self._context, f, tip, world)[:2, 0] for f in self._frames]
        )

    def plant_end_effector_pose(self, q: ArrayLike):
        """End-effector [x, y, phi] from the plant's body pose (phi in (-pi, pi])."""
        self._set_q(q)
        pose = self.plant.EvalBodyPoseInWorld(self._context, self._frames[-1].body())
        tip = pose.multiply(np.array([self.link_length, 0.0, 0.0]))
        rot = pose.rotation().matrix()
        return np.array([tip[0], tip[1], np.arctan2(rot[1, 0], rot[0, 0])])

    def plant_tip_jacobian(self, q: ArrayLike, link: int):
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
