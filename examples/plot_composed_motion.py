"""
Composition: two sub-task primitives solve the combined task
============================================================

One TaskMP learns to put the tip of link 11 of a 20-link arm at (8, y_11) with the end-effector
free, another the end-effector at (8, y_ee) with tip 11 free; each is trained only on
demonstrations of its own sub-task (*independent* training), from a demonstrator that gave what
its sub-task leaves free a random goal of its own (``"free-secondary-goal"``): no demonstration
meets the combined task. The product, its pair chosen by the exhaustive oracle (every pair checked
by forward kinematics at the asked task), lands near both targets; conditioning that Gaussian on
the combined task through the arm's kinematics (``conditioning.ConditionedPredictor``:
Gauss-Newton in the metric of the predicted covariance) then meets it. Drawn: the conditioned
motion q(t) -> forward kinematics at five phases, and the two targets.
"""

import matplotlib.pyplot as plt
import numpy as np

from taskmp_drake.conditioning import ConditionedPredictor
from taskmp_drake.evaluation import task_errors, via_postures
from taskmp_drake.gates import OracleGate
from taskmp_drake.product import ProductTaskMP
from taskmp_drake.subtask_demos import subtask_demos
from taskmp_drake.tasks import make_task

combined = make_task("task1")
subs = [subtask_demos("task1", m, "free-secondary-goal", 150, seed=10 + m, use_cache=False)
        for m in range(2)]  # factor 0: tip 11 only, factor 1: end-effector only
basis = subs[0].basis
product = ProductTaskMP.fit_independent(*[(d.X, d.W) for d in subs], n_components=6,
                                        random_state=0, reg_covar=3e-2, standardize=True)
gate = OracleGate(combined, basis).fit(product)

x = np.array([[1.5, -2.0]])  # the combined task: y_11 = 1.5, y_ee = -2.0
w0 = product.predict(x, gate)  # (1, n_links * n_basis): the chosen pair's mean
w = ConditionedPredictor(product, gate, combined, basis).predict(x)  # ... conditioned on x
print("task error of the product:", task_errors(combined, basis, w0, x).sum(),
      "conditioned:", task_errors(combined, basis, w, x).sum())
t = np.linspace(0.0, 1.0, 5)
Q = basis.trajectories(t, w, combined.n_links)[0]  # (5, n_links) joint angles over the phase
points = combined.link_points(Q)  # (5, n_links + 1, 2)
q_v = via_postures(combined, basis, w)[0]

fig, ax = plt.subplots(figsize=(6, 5))
for k, (tk, P) in enumerate(zip(t, points)):
    ax.plot(P[:, 0], P[:, 1], "-o", ms=2, color=plt.cm.viridis(k / (len(t) - 1)), label=f"t = {tk:.2f}")
target = combined.target_points(x[0])
ax.plot(target[:, 0], target[:, 1], "r*", ms=14, label="targets (y_11, y_ee on x = 8)")
ax.plot(combined.link_points(q_v)[[11, -1], 0], combined.link_points(q_v)[[11, -1], 1], "kx",
        ms=9, label="link 11 and end-effector at the via time")
ax.axvline(8.0, color="0.6", lw=0.8, ls="--")
ax.set(aspect="equal", xlabel="x [m]", ylabel="y [m]", title="product of two sub-task TaskMPs")
ax.legend(fontsize=7, loc="lower left")
fig.tight_layout()
plt.show()
