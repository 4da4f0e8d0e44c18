"""
A product of two TaskMPs and its gates: decision surfaces
=========================================================

Task1 of the thesis: a 20-link planar arm puts the tip of link 11 at height y_11 and its
end-effector at height y_ee, both on the vertical line x = 8. Two TaskMPs, one per sub-task
variable, are trained on the same demonstrations (*split* training) and multiplied: every pair
(i, j) of their experts is one Gaussian over the ProMP weights. A gate picks the pair for a new
task. The figure shows which pair each gate picks over the task plane -- a KNN gate trained on
the best pair of every training point, and the exhaustive oracle that evaluates every pair
through forward kinematics (the thesis's Fig. 16).
"""

import matplotlib.pyplot as plt
import numpy as np

from taskmp_drake.demos import generate_demos
from taskmp_drake.gates import KNNGate, OracleGate, decision_surface, pair_errors
from taskmp_drake.product import ProductTaskMP
from taskmp_drake.tasks import make_task

task = make_task("task1")
train = generate_demos(task, 150, seed=0, use_cache=False)
product = ProductTaskMP(n_components=(3, 3), random_state=0,
                        taskmp_params=dict(reg_covar=3e-2, standardize=True)).fit(train.X, train.W)

errors = pair_errors(product, train.X, task, train.basis)  # (n, 9) test-cycle errors
gates = {
    "KNN gate (best-pair labels)": KNNGate(n_neighbors=5, weights="distance").fit(
        product, train.X, errors=errors),
    "oracle (every pair through FK)": OracleGate(task, train.basis).fit(product),
}

lo, hi = train.X.min(axis=0), train.X.max(axis=0)
gx, gy = np.linspace(lo[0], hi[0], 60), np.linspace(lo[1], hi[1], 60)
fig, axes = plt.subplots(1, 2, figsize=(9, 4), sharey=True)
for ax, (name, gate) in zip(axes, gates.items()):
    image = decision_surface(gate, gx, gy)
    ax.imshow(image, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), cmap="tab10",
              vmin=0, vmax=9, aspect="auto", interpolation="nearest")
    ax.set(title=name, xlabel="y_11 [m]")
axes[0].set_ylabel("y_ee [m]")
axes[1].scatter(train.X[:, 0], train.X[:, 1], s=4, c="k", label="training tasks")
axes[1].legend(loc="lower right", fontsize=8)
fig.suptitle("chosen pair (i, j) of the 3 x 3 product, one colour per pair")
fig.tight_layout()
plt.show()
