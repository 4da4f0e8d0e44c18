"""
A spatial arm: one TaskMP for end-effector positions of a 7-DoF arm
===================================================================

The ``spatial-position`` task: the end-effector of a 7-DoF arm with KUKA LBR iiwa 14 kinematics
(``models/iiwa14.sdf``, a Drake ``MultibodyPlant``) reaches a 3-D point at the via time, with the
joint limits kept along the whole motion. A TaskMP is trained on optimal demonstrations and asked
for a target it was not shown; drawn: the arm's link frames at five phases of the predicted
motion, and the target.
"""

import matplotlib.pyplot as plt
import numpy as np

from taskmp_drake.demos import generate_demos
from taskmp_drake.evaluation import task_errors, via_postures
from taskmp_drake.taskmp import TaskMP
from taskmp_drake.tasks import make_task

task = make_task("spatial-position")
train = generate_demos(task, 80, seed=0, use_cache=False)
model = TaskMP(n_components=4, reg_covar=3e-2, standardize=True, random_state=0).fit(train.X, train.W)

x = task.sample(1, random_state=123)  # a new target position (m)
w = model.predict(x)
error = float(np.sqrt(task_errors(task, train.basis, w, x).sum()))
t = np.linspace(0.0, 1.0, 5)
Q = train.basis.trajectories(t, w, task.n_links)[0]  # (5, 7) joint angles over the phase
points = task.link_points(Q)  # (5, n_frames, 3)

fig = plt.figure(figsize=(6, 5))
ax = fig.add_subplot(projection="3d")
for k, P in enumerate(points):
    ax.plot(P[:, 0], P[:, 1], P[:, 2], "-o", ms=3, color=plt.cm.viridis(k / (len(t) - 1)),
            label=f"t = {t[k]:.2f}")
target = task.target_points(x[0])
ax.scatter(target[:, 0], target[:, 1], target[:, 2], color="r", marker="*", s=120, label="target")
ax.set(xlabel="x [m]", ylabel="y [m]", zlabel="z [m]",
       title=f"predicted motion, end-effector {1000 * error:.0f} mm from the target at the via time")
ax.set_aspect("equal")
ax.legend(fontsize=7, loc="upper left")
fig.tight_layout()
plt.show()
