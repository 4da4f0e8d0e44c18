"""The shipped arm models: the generators of their model texts, and where their files are.

Every shipped model is one entry of :data:`ARM_MODELS` (a :class:`~taskmp_drake.registry.Registry`
"arm model"): an :class:`ArmModel` holding the function that generates the model's text and the
file format. A name ending in ``<N>`` is a *family*: ``planar_arm_<N>`` stands for
``planar_arm_1``, ``planar_arm_2``, ..., its generator called with N. Adding a model is one entry::

    from taskmp_drake.arm_models import ARM_MODELS, ArmModel

    ARM_MODELS.register("my_arm", ArmModel(my_arm_sdf))          # my_arm_sdf() -> SDFormat text
    ARM_MODELS.register("my_chain_<N>", ArmModel(my_chain_sdf))  # my_chain_sdf(N) -> text

after which ``Arm.from_model("my_arm")`` builds it (from ``models/my_arm.sdf`` once
:func:`write_model_files` has written it there, from the generator's text until then).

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
"""

import dataclasses
import re
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from taskmp_drake._checks import check_int, check_positive
from taskmp_drake._paths import models_dir
from taskmp_drake.fileio import atomic_write
from taskmp_drake.registry import Registry
from taskmp_drake.ur5e_model import ur5e_urdf

__all__ = ["ARM_MODELS", "ArmModel", "MODELS_DIR", "SHIPPED_MODELS", "SPATIAL_MODELS",
           "IIWA14_LIMITS_DEG", "planar_arm_sdf", "iiwa14_sdf", "model_text", "model_file",
           "write_model_files"]

MODELS_DIR = models_dir()  # package data ``taskmp_drake.models`` (the repository's models/)
#: Moment of inertia of a planar link about its own axis, as a fraction of ``mass * length**2``:
#: small but positive so the inertia is physically valid.
AXIAL_INERTIA_FRACTION = 1e-4
#: How a family's name ends (``planar_arm_<N>``: N the number of links).
FAMILY_SUFFIX = "<N>"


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
    i_axial = AXIAL_INERTIA_FRACTION * mass * length**2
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


@dataclasses.dataclass(frozen=True)
class ArmModel:
    """One arm model of :data:`ARM_MODELS`: how its text is generated, in which file format, and
    what the spatial tasks need to know about it.

    ``text()`` returns the model's URDF or SDFormat text; for a family (a name ending in
    ``<N>``) ``text(N)`` that of member N. ``suffix`` is the file's suffix (``".sdf"`` or
    ``".urdf"``). ``spatial`` (None for an arm the spatial tasks do not offer) is what they need
    beyond the file: the end-effector frame ``ee_frame`` and, optionally, the ``nominal_rotation``
    and task ``ranges`` (the iiwa14's, its defaults since before ranges were derived from the
    workspace, kept so its demonstration sets and cell keys stay the same); a model without
    ``ranges`` gets them from its sampled workspace (:mod:`taskmp_drake.workspace`).
    """

    text: Callable
    suffix: str = ".sdf"
    spatial: dict | None = None


#: The shipped arm models by name (one entry each; ``planar_arm_<N>`` the planar family).
ARM_MODELS = Registry("arm model")
ARM_MODELS.register("planar_arm_<N>", ArmModel(planar_arm_sdf))
ARM_MODELS.register("iiwa14", ArmModel(iiwa14_sdf, spatial={
    "ee_frame": "ee",
    # the tool axis (the ee frame's z) along world +x, the ee frame's x axis down
    "nominal_rotation": ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0)),
    "ranges": {"x": (0.55, 0.70), "y": (-0.15, 0.15), "z": (0.30, 0.55),
               "rx": (-0.4, 0.4), "ry": (-0.4, 0.4), "rz": (-0.4, 0.4)},
}))
ARM_MODELS.register("ur5e", ArmModel(ur5e_urdf, ".urdf", spatial={"ee_frame": "tool0"}))


class _SpatialModels(Mapping):
    """Name -> ``spatial`` of every :data:`ARM_MODELS` entry that has one (a live, read-only
    view: a model registered later is in it)."""

    def _entries(self):
        return {name: entry.spatial for name, entry in ARM_MODELS.items()
                if isinstance(entry, ArmModel) and entry.spatial is not None}

    def __getitem__(self, name):
        return self._entries()[name]

    def __iter__(self):
        return iter(self._entries())

    def __len__(self):
        return len(self._entries())

    def __repr__(self):
        return f"SPATIAL_MODELS({self._entries()!r})"


#: The spatial models (name -> end-effector frame and presets, :class:`ArmModel` ``spatial``).
SPATIAL_MODELS = _SpatialModels()


def _lookup(name):
    """The :class:`ArmModel` of ``name`` and the arguments of its generator.

    A registered name is its own entry; otherwise a name ``<prefix><digits>`` is member N of the
    family ``<prefix><N>``. Raises ValueError naming the registered models otherwise."""
    if name.endswith(FAMILY_SUFFIX) and name in ARM_MODELS:
        raise ValueError(f"{name!r} names a family of arm models; give its N, e.g. "
                         f"{name[:-len(FAMILY_SUFFIX)] + '7'!r}")
    member = re.fullmatch(r"(.*?)(\d+)", name)
    if name not in ARM_MODELS and member and member[1] + FAMILY_SUFFIX in ARM_MODELS:
        return ARM_MODELS.get(member[1] + FAMILY_SUFFIX), (int(member[2]),)
    return ARM_MODELS.get(name), ()  # an unknown name raises, naming the registered models


def model_text(name):
    """Generator output of a model name (``planar_arm_<N>``, ``iiwa14``, ``ur5e`` or any other
    entry of :data:`ARM_MODELS`)."""
    entry, args = _lookup(name)
    return entry.text(*args)


def _model_suffix(name):
    return _lookup(name)[0].suffix


def model_file(name: str):
    """Path of a shipped model file: the one place model files are located.

    Parameters
    ----------
    name : str or int
        ``"iiwa14"``, ``"ur5e"``, ``"planar_arm_7"``, ``"planar_arm_20"`` (any name of
        :data:`ARM_MODELS`); an int N means ``planar_arm_<N>``.
    """
    if isinstance(name, (int, np.integer)) and not isinstance(name, bool):
        name = f"planar_arm_{check_int('n_links', name, minimum=1)}"
    if not isinstance(name, str):
        raise TypeError(f"model name must be a str or an int, got {type(name).__name__}")
    model_text(name)  # validates the name
    return MODELS_DIR / f"{name}{_model_suffix(name)}"


SHIPPED_MODELS = ("planar_arm_7", "planar_arm_20", "iiwa14", "ur5e")

def write_model_files(names=SHIPPED_MODELS, directory=MODELS_DIR):
    """Write each shipped model's file into ``directory`` (regenerates ``models/``)."""

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for name in names:
        name = f"planar_arm_{name}" if isinstance(name, (int, np.integer)) else name
        path = directory / f"{name}{_model_suffix(name)}"
        atomic_write(path, model_text(name))
        paths.append(path)
    return paths
