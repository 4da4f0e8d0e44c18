"""Optimal via-point demonstrations and their datasets (Sec. 3.4, 6).

Cost and structure
------------------
A demonstration minimises ``J[q] = int_0^1 |q''(t)|^2 dt`` subject to ``q(0) = q(1) = 0``,
``q'(0) = q'(1) = 0`` (rest at both ends) and the task's via constraint on ``q(t_v)`` only. The
problem separates per joint: with the via posture ``q_v`` fixed, every joint follows the same scalar
profile, ``q(t) = s(t) q_v``, where ``s`` minimises ``int s''^2`` subject to
``s(0) = s'(0) = s(1) = s'(1) = 0`` and ``s(t_v) = 1`` (:func:`time_profile`). So
``J = c(t_v) |q_v|^2`` with ``c(t_v) = 3 / (t_v (1 - t_v))^3`` (:func:`profile_cost`, 192 at 0.5),
and the optimal demonstration is the *minimum-norm posture* meeting the via constraint. An arm whose
rest posture ``q_rest`` is not 0 (a task attribute, :func:`rest_posture`) rests there at both ends:
with ``q = q_rest + d`` the same holds for d, so ``q(t) = q_rest + s(t) (q_v - q_rest)``,
``J = c(t_v) |q_v - q_rest|^2``, and the solver's nominal posture defaults to ``q_rest``.

Derivation of s: each side of t_v is a cubic (Euler-Lagrange ``s'''' = 0``) with the end values
and slopes fixed, i.e. a Hermite cubic with the unknown via slope v. The energy of a Hermite cubic
on an interval of length h rising by D with end slopes m0, m1 is
``12 D^2/h^3 - 12 D (m0 + m1)/h^2 + 4 (m0^2 + m0 m1 + m1^2)/h``. With a = t_v, b = 1 - t_v and
p = 1/a, q = 1/b the total is ``12 (p^3 + q^3) - 12 v (p^2 - q^2) + 4 v^2 (p + q)``; its minimiser is
``v = 3/2 (p - q)`` and its minimum ``3 (p + q)^3 = 3 / (a b)^3`` (since a + b = 1).

Fast solver (all demos x starts at once in numpy, then Drake)
-------------------------------------------------------------
1. Every (demo, start) pair is solved in two stages, all pairs at once. :func:`gauss_newton`: plain
   Gauss-Newton on the stationarity condition ``q = J^T mu`` (each step the point nearest the
   origin on the linearised constraint; one m x m solve per row and iteration) until its step
   falls below 1e-6 rad; then :func:`solve_min_norm`, a batched Newton-KKT iteration for
   ``min |q|^2 s.t. r(q) = 0`` from its end point: a range-space step ``-J^+ r`` plus a
   null-space Newton step on the exact Lagrangian Hessian ``I + sum_i lam_i d^2 r_i``
   (analytic, :meth:`Task.lagrangian_hessian`) with its reduced eigenvalues floored (modified
   Newton; where every eigenvalue is above the floor -- tested by a batched Cholesky factorisation
   -- that is a plain solve, and only the other rows pay for an eigendecomposition), and a
   backtracking line search on the l1 merit ``|q|^2/2 + mu |r|_1`` whose trial points get a
   second-order correction ``-J^+ r(trial)`` back towards the constraint manifold. Gauss-Newton
   iterations are cheap and are attracted only by local minima (a fixed point attracts iff the
   reduced Hessian's eigenvalues lie in (0, 2), so never a maximum or saddle); Newton converges
   quadratically from their end points, so the pair costs a fraction of Newton from a random
   start (per-stage times: ``benchmarks/bench_demos_fast.py``).
   Converged points are KKT points (``r = 0``, q in the row space of J); second-order sufficiency
   (reduced Hessian positive) is checked.
2. Starts: ``n_starts`` random postures shared by all demos (drawn from the seed, in mirrored pairs
   ``(s, -s)`` so mirror-image targets see mirror-image starts), so this stage's result depends on
   x and the seed only; by default ``max(8, n - m)`` of them, ``max(8, 6 (n - m))`` with joint
   limits (:func:`default_n_starts`: 16 on Task1, 8 on Task2 and the iiwa's pose, 24 on its
   position and orientation sub-tasks). The best candidate is the smallest norm; ties within 1e-9 relative go to
   the lowest start index.
3. Warm-start passes: every demo is re-solved from the postures of its ``n_neighbours`` nearest
   solved demos (task space scaled by the range widths) and keeps the result when its norm drops
   by more than 1e-9 relative; repeated until no demo changes (``max_passes`` is only a cap; a
   pass after the first re-solves only demos with a new or changed neighbour; a neighbour's
   posture within :data:`PASS_SKIP` of the demo's own lies in the basin of the minimum the demo
   already has and is not solved from). Fewer neighbours left Task1 demos above the best of many
   independent starts (RESULTS.md); mirror-image demos ``(mirror(x), -q)`` in the pool did not
   help at equal k. The
   passes only lower norms towards the best minimum found, so the same x gives the same demo in
   another set or order once they reach it (tested); the run itself is deterministic.
4. Drake stage, an independent check of every demonstration. The *plant check*
   (:func:`drake_residual_error`): each posture is set in a context of the task's
   ``MultibodyPlant`` and every row of the via constraint is rebuilt from Drake's forward
   kinematics and the task's own declaration of its rows (``task.plant_constraints()``), using
   neither the solver's numpy kinematics nor its residual code; a demo whose residual there exceeds :data:`DRAKE_TOL`
   counts as unsolved. The *SNOPT polish*: small ``MathematicalProgram`` s
   (``min |q|^2 s.t. r(q) = 0``, the analytic Jacobian in a custom constraint; 8 independent
   demos per program, see :func:`_polish`) solved by SNOPT from the Newton point, each result
   kept only when it is feasible to 1e-10 and not worse. With the default ``polish="certify"``
   SNOPT re-solves only the demos whose Newton-KKT point lacks the certificate (converged: ``|r| <= 1e-11``,
   ``|Z^T (q - q_ref)| <= 1e-9``; every reduced-Hessian eigenvalue above :data:`CERT_MIN_EIG`)
   or lies within :data:`LIMIT_MARGIN` of a joint limit: from a certified strict local minimum
   SNOPT returns the same point (the comparison is in RESULTS.md), so the re-solve adds cost and
   no check; the independent check is the plant's. ``"snopt"`` polishes every demo (then the
   plant check), ``"verify"`` runs the plant check only, ``"none"`` no Drake stage.
5. Joint limits (tasks with a ``joint_limits`` attribute, the spatial arm): only candidates within
   :func:`via_limits` (the limits scaled so that the whole motion ``s(t) q_v`` stays within
   them, :func:`profile_range`) are kept; the polish carries them as bounds; where the lowest
   local minimum found lies outside them, SNOPT with the bounds from that minimum clipped to them
   looks for a lower posture on the limits (``"certify"`` and ``"snopt"``; its results pass the
   plant check too). Tasks may cap the Newton step
   (``task.newton_max_step``; the iiwa's upright rest posture is singular).

Nominal postures: every stage takes ``q_ref`` (one per demo) and minimises ``|q_v - q_ref|^2``
instead; the trajectory stays ``s(t) q_v`` and the cost ``int |q''|^2``.

Failures are never dropped silently: an unreachable target raises ``ValueError`` naming it; an
unsolved one is reported by :func:`solve_postures` (``solved`` mask); :func:`generate_demos`
replaces unsolved samples by fresh draws from a separate seeded stream (``RandomState([seed, k])``
in round k = 1, 2, 3), records them in ``metadata["failures"]``, and raises ``RuntimeError`` if any
remain unsolved.

Datasets are cached as ``.npz`` (``allow_pickle=False``) with the metadata as an embedded JSON
string that carries the full configuration and SHA-256 hashes of every array and of the metadata
itself; a file whose hashes, shapes or configuration do not match is rebuilt, never used, and the
task and basis of a loaded set are rebuilt from the hashed configuration. Cache files are written
atomically (temporary file in the same folder, fsync, rename); an unwritable cache only warns.
"""

import numpy as np  # noqa: F401  (``taskmp_drake.demos.np``: tests patch ``np.savez`` through it)

from taskmp_drake.demos.profile import (COST_TEXT, profile_cost, profile_range, rest_posture,
                                        time_profile, via_limits)
from taskmp_drake.demos.solver import (CERT_MIN_EIG, GN_ITERATIONS, GN_MAX_STEP, GN_TOL,
                                       START_SCALES, _batched_cholesky, _check_q_ref,
                                       _modified_newton_solve, _positive_definite,
                                       default_n_starts, gauss_newton, solve_min_norm,
                                       start_postures)
from taskmp_drake.demos.plant_check import (DRAKE_TOL, drake_residual_error,
                                            motion_within_plant_limits)
from taskmp_drake.demos.polish import POLISH_GROUP, _polish
from taskmp_drake.demos.postures import (DRAKE_CHUNK, LIMIT_MARGIN, MAX_PASSES, PASS_SKIP,
                                         POLISH_MODES, solve_postures)
from taskmp_drake.demos.dataset import (FORMAT_VERSION, STALE_SECONDS, DemoSet, cached_demo_set,
                                        config_key, default_cache_dir, replace_unsolved)
from taskmp_drake.demos.generate import (SOLVER_VERSION, WEIGHT_FITS, _drake_version,
                                         _git_commit, _version, check_set_arguments, demo_config, fit_weights,
                                         fit_weights_at,
                                         generate_demos)

__all__ = [
    "CERT_MIN_EIG", "COST_TEXT", "DRAKE_CHUNK", "DRAKE_TOL", "FORMAT_VERSION", "GN_ITERATIONS",
    "GN_MAX_STEP", "GN_TOL", "LIMIT_MARGIN", "MAX_PASSES", "PASS_SKIP", "POLISH_GROUP",
    "POLISH_MODES", "SOLVER_VERSION", "STALE_SECONDS", "START_SCALES", "WEIGHT_FITS", "DemoSet",
    "cached_demo_set", "check_set_arguments", "config_key", "default_cache_dir", "default_n_starts", "demo_config",
    "drake_residual_error", "fit_weights", "fit_weights_at", "gauss_newton", "generate_demos",
    "motion_within_plant_limits", "profile_cost", "profile_range", "replace_unsolved",
    "rest_posture", "solve_min_norm", "solve_postures", "start_postures", "time_profile",
    "via_limits",
]
