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

Every task offers the same small interface, used by the demonstration solver (``demos``), the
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

The package: :mod:`~taskmp_drake.tasks.base` (the registry :data:`TASKS`, the base class
:class:`Task` and :class:`PlantRow`, a row as the Drake plant check rebuilds it) above the families
:mod:`~taskmp_drake.tasks.planar` (Task2, Task1 and its sub-tasks), :mod:`~taskmp_drake.tasks.lines`
(the Task3 family) and :mod:`~taskmp_drake.tasks.spatial`; each family registers its classes where
they are defined.

Residual Jacobians come from :func:`taskmp_drake.arms.planar_tip_kinematics` (the one place the
planar tip Jacobian is written), evaluated for the constrained tips only instead of all N.
"""

from taskmp_drake.tasks.base import (PLANT_QUANTITIES, TASKS, PlantRow, Task, make_task,
                                     rows_from_names, task_from_config)
from taskmp_drake.tasks.planar import (LINK_11, TASK2_WIDE_RANGES, Task1, Task1Y11, Task1Yee,
                                       Task2, _OnVerticalLine)
from taskmp_drake.tasks.spatial import (SPATIAL_KINDS, SPATIAL_NOMINAL_ROTATION, SPATIAL_TASKS,
                                        SpatialOrientation, SpatialPose, SpatialPosition,
                                        spatial_task_space, task_on_model)
from taskmp_drake.tasks.lines import Task3, Task3Y7, Task3Y14, Task3Yee

__all__ = [
    "LINK_11", "PLANT_QUANTITIES", "SPATIAL_KINDS", "SPATIAL_NOMINAL_ROTATION", "SPATIAL_TASKS",
    "SUB_TASKS", "TASK2_WIDE_RANGES", "TASKS", "PlantRow", "SpatialOrientation", "SpatialPose",
    "SpatialPosition", "Task", "Task1", "Task1Y11", "Task1Yee", "Task2", "Task3", "Task3Y7",
    "Task3Y14", "Task3Yee", "make_task", "rows_from_names", "spatial_task_space",
    "task_from_config", "task_on_model",
]

#: The sub-tasks of every composed task, in the column order of its task variable.
SUB_TASKS = {"task1": ("task1-y11", "task1-yee"), "task3": ("task3-y7", "task3-y14", "task3-yee")}
SUB_TASKS["spatial-pose"] = ("spatial-position", "spatial-orientation")

# the point sub-tasks (each constrains its own point only) and their goal tasks register here
from taskmp_drake import point_tasks as _point_tasks  # noqa: E402,F401
import taskmp_drake.sequential  # noqa: E402,F401  registers the sequential tasks into TASKS
