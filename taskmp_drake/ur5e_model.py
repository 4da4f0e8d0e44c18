"""A 6-DoF arm with UR5e-like kinematics, generated as URDF from the arm's public DH parameters.

The shipped ``models/ur5e.urdf`` is this module's output (a test checks the file equals it). It
exists to show and test the "any arm from a file" path (:meth:`taskmp_drake.arms.Arm.from_file`):
a URDF, an end-effector frame ``tool0`` and a rest posture that is not q = 0.

Kinematics: standard Denavit-Hartenberg, ``T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``, with the
published UR5e values (metres, radians) :data:`UR5E_DH`. In the URDF every revolute joint turns
about the z axis of its parent link's frame, and the fixed part ``Tz(d_i) Tx(a_i) Rx(alpha_i)`` is
the origin of the next joint (``xyz = (a_i, 0, d_i)``, ``rpy = (alpha_i, 0, 0)``); ``tool0`` is a
fixed frame after the last one. So the pose of ``tool0`` in the world is exactly the DH product
``T_1 ... T_6`` (tested against an independent DH evaluation). The real robot's URDF places its
base frame rotated by pi about z; that changes no distance or angle between frames.

Joint limits: +-2 pi on every joint except the elbow (joint 3), which is limited to
:data:`UR5E_ELBOW_LIMITS` = [0.3, 2.8] rad: one elbow branch, away from the stretched-out
singular elbow at q_3 = 0. The limits therefore exclude q = 0, and the default rest posture
(:func:`taskmp_drake.arms.default_rest_posture`) puts the elbow at 0.925 rad, a quarter of its
range inside the limit nearest to 0, with every other joint at 0. Masses and inertias are rough
(solid cylinders); the library uses the kinematics only.
"""

import numpy as np

#: (d, a, alpha) per joint of the UR5e, from its public DH table.
UR5E_DH = (
    (0.1625, 0.0, np.pi / 2),
    (0.0, -0.425, 0.0),
    (0.0, -0.3922, 0.0),
    (0.1333, 0.0, np.pi / 2),
    (0.0997, 0.0, -np.pi / 2),
    (0.0996, 0.0, 0.0),
)
#: Limits of the elbow (joint 3), radians: exclude q = 0 (see the module docstring).
UR5E_ELBOW_LIMITS = (0.3, 2.8)
UR5E_MASSES = (3.7, 8.393, 2.275, 1.219, 1.219, 0.1879)  # links 1..6, kg (approximate)


def ur5e_limits():
    """Joint limits (lower (6,), upper (6,)) of the generated arm."""
    lower = np.full(6, -2 * np.pi)
    upper = np.full(6, 2 * np.pi)
    lower[2], upper[2] = UR5E_ELBOW_LIMITS
    return lower, upper


def dh_fk(q):
    """Pose of ``tool0`` by the DH product (an independent reference for tests), (4, 4)."""
    T = np.eye(4)
    for qi, (d, a, alpha) in zip(np.asarray(q, dtype=float), UR5E_DH):
        c, s, ca, sa = np.cos(qi), np.sin(qi), np.cos(alpha), np.sin(alpha)
        T = T @ np.array([[c, -s * ca, s * sa, a * c], [s, c * ca, -c * sa, a * s],
                          [0.0, sa, ca, d], [0.0, 0.0, 0.0, 1.0]])
    return T


def _inertial(mass, length, radius=0.05):
    i_perp = mass * (3 * radius**2 + length**2) / 12.0
    i_axial = mass * radius**2 / 2.0
    return [
        "    <inertial>",
        f'      <mass value="{mass:.17g}"/>',
        '      <origin xyz="0 0 0" rpy="0 0 0"/>',
        f'      <inertia ixx="{i_perp:.17g}" ixy="0" ixz="0" iyy="{i_perp:.17g}" iyz="0" '
        f'izz="{i_axial:.17g}"/>',
        "    </inertial>",
    ]


def ur5e_urdf():
    """URDF text of the UR5e-like arm: links ``base_link``, ``link_1 .. link_6``, revolute joints
    ``joint_1 .. joint_6`` (``base_link`` welded to the world by ``world_joint``), and the fixed
    end-effector frame ``tool0``."""
    lower, upper = ur5e_limits()
    parts = ['<?xml version="1.0"?>', '<robot name="ur5e">', '  <link name="world"/>',
             '  <link name="base_link">', *_inertial(4.0, 0.1), "  </link>",
             '  <joint name="world_joint" type="fixed">', '    <parent link="world"/>',
             '    <child link="base_link"/>', '    <origin xyz="0 0 0" rpy="0 0 0"/>',
             "  </joint>"]
    parent, origin = "base_link", (0.0, 0.0, 0.0)
    for i, (d, a, alpha) in enumerate(UR5E_DH, start=1):
        parts += [f'  <link name="link_{i}">', *_inertial(UR5E_MASSES[i - 1], max(abs(a), 0.1)),
                  "  </link>",
                  f'  <joint name="joint_{i}" type="revolute">',
                  f'    <parent link="{parent}"/>', f'    <child link="link_{i}"/>',
                  f'    <origin xyz="{origin[0]:.17g} 0 {origin[1]:.17g}" '
                  f'rpy="{origin[2]:.17g} 0 0"/>',
                  '    <axis xyz="0 0 1"/>',
                  f'    <limit lower="{lower[i - 1]:.17g}" upper="{upper[i - 1]:.17g}" '
                  'effort="150" velocity="3.14"/>',
                  "  </joint>"]
        parent, origin = f"link_{i}", (a, d, alpha)
    parts += ['  <link name="tool0"/>', '  <joint name="tool0_joint" type="fixed">',
              '    <parent link="link_6"/>', '    <child link="tool0"/>',
              f'    <origin xyz="{origin[0]:.17g} 0 {origin[1]:.17g}" rpy="{origin[2]:.17g} 0 0"/>',
              "  </joint>", "</robot>", ""]
    return "\n".join(parts)
