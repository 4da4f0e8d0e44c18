"""Probabilistic Movement Primitives (ProMPs, thesis Sec. 2.3, Eq. 5-21).

Three layers, kept apart (as in MP_PyTorch):

* :class:`Phase` maps time to phase, ``z(t) = speed * t`` on ``t in [0, 1/speed]``;
* :class:`Basis` gives the normalised Gaussian (Eq. 8-9) or Von Mises (Eq. 10) features
  ``phi(z(t))`` of shape (T, B), their time derivatives, the ridge regression of Eq. 6 and the
  block-diagonal multi-DoF basis ``Psi_t = I_D (x) phi_t``;
* :class:`ProMP` is the Gaussian ``N(w | mu_w, Sigma_w)`` over stacked weights with its marginal
  (Eq. 17), sampling and conditioning on via-points; :func:`coactivate` (Eq. 18, 20-21) and
  :func:`blend` (Eq. 19-21) combine several primitives per time step.

Weights are stacked per joint: ``w = [w_dof0 (B); w_dof1 (B); ...]`` of length ``D * B``, so the
position of DoF ``d`` at time ``t`` is ``phi_t @ w[d*B:(d+1)*B]``. Every function takes a 1-D time
array and never writes to it.

Modules: :mod:`.basis` (phase, basis functions, weight regression), :mod:`.primitive` (the ProMP
and its marginals), :mod:`.combination` (blending and co-activation), :mod:`._inputs` (argument
validation shared by the operators).
"""

from .basis import Basis, Phase
from .combination import blend, coactivate
from .primitive import Marginal, ProMP

__all__ = ["Phase", "Basis", "ProMP", "Marginal", "coactivate", "blend"]
