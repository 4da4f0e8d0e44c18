"""
A ProMP: predicted trajectory with its uncertainty
==================================================

Fit a probabilistic movement primitive (ProMP) to twenty noisy demonstrations of a 2-joint
reaching motion, draw the mean trajectory with its 95 % band, then condition it on a via-point
(joint 0 must pass 0.9 rad at t = 0.7): the band collapses there and the mean bends to meet it.
"""

import matplotlib.pyplot as plt
import numpy as np

from taskmp_drake.promp import Basis, ProMP

rng = np.random.default_rng(0)
t = np.linspace(0.0, 1.0, 100)
# demonstrations: smooth rest-to-rest motions with random amplitudes per joint
s = 3 * t**2 - 2 * t**3  # minimum-jerk-like profile from 0 to 1
amp = rng.normal([1.0, -0.5], [0.15, 0.1], size=(20, 2))
Y = s[None, :, None] * amp[:, None, :] + 0.02 * rng.standard_normal((20, t.size, 2))

promp = ProMP.fit(Basis(12), t, Y)
prior = promp.marginal(t)
posterior = promp.condition(0.7, [0.9], dofs=[0]).marginal(t)

fig, axes = plt.subplots(1, 2, figsize=(9, 3.2), sharex=True)
for d, ax in enumerate(axes):
    ax.plot(t, Y[:, :, d].T, color="0.8", lw=0.7)
    for m, colour, label in ((prior, "tab:blue", "ProMP"), (posterior, "tab:red", "conditioned")):
        mean, std = m.mean[:, d], m.std[:, d]
        ax.plot(t, mean, color=colour, label=label)
        ax.fill_between(t, mean - 1.96 * std, mean + 1.96 * std, color=colour, alpha=0.2)
    ax.set(title=f"joint {d}", xlabel="phase t", ylabel="q [rad]")
axes[0].plot([0.7], [0.9], "ko", label="via-point")
axes[0].legend(loc="upper left", fontsize=8)
fig.tight_layout()
plt.show()
