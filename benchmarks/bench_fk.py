"""Batch forward kinematics: the vectorised numpy path against the Drake plant's own calls.

Run: ``python benchmarks/bench_fk.py [--n 10000]``. Prints per-configuration times and the ratio,
with BLAS pinned to one thread for both sides, and checks that both paths agree: link tips of the
planar arms, and the ``ee`` pose and 6 x 7 geometric Jacobian of the spatial iiwa14 (random
configurations within its joint limits).
"""

import argparse
import time

import numpy as np

from taskmp_drake import Arm, PlanarArm
from taskmp_drake._threads import blas_info, pin_blas_threads


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=10_000, help="configurations per arm")
    args = parser.parse_args()
    pin_blas_threads(1)  # the benchmark owns its process (importing the package pins nothing)
    print(blas_info())
    rng = np.random.default_rng(0)
    print(f"{'links':>5} {'numpy batch [s]':>16} {'plant loop [s]':>15} {'ratio':>8} {'max |diff|':>11}")
    for n_links in (7, 20):
        arm = PlanarArm(n_links)
        Q = rng.uniform(-np.pi, np.pi, size=(args.n, n_links))
        t0 = time.perf_counter()
        fast = arm.link_tips(Q)
        t_fast = time.perf_counter() - t0
        t0 = time.perf_counter()
        slow = np.array([arm.plant_link_tips(q) for q in Q])
        t_plant = time.perf_counter() - t0
        diff = np.abs(fast - slow).max()
        print(f"{n_links:>5} {t_fast:>16.4f} {t_plant:>15.3f} {t_plant / t_fast:>7.0f}x {diff:>11.1e}")
    arm = Arm.from_model("iiwa14")
    Q = rng.uniform(arm.lower, arm.upper, size=(args.n, arm.n_joints))
    t0 = time.process_time()
    p, R = arm.ee_pose(Q)
    J = arm.ee_jacobian(Q)
    t_fast = time.process_time() - t0
    t0 = time.process_time()
    slow = [(arm.plant_ee_pose(q), arm.plant_ee_jacobian(q)) for q in Q]
    t_plant = time.process_time() - t0
    diff = max(max(np.abs(a[0][0] - b).max(), np.abs(a[0][1] - c).max(), np.abs(a[1] - d).max())
               for a, b, c, d in zip(slow, p, R, J))
    print(f"iiwa14 ee pose + Jacobian (CPU s): numpy batch {t_fast:.4f}, plant loop {t_plant:.3f}, "
          f"ratio {t_plant / t_fast:.0f}x, max |diff| {diff:.1e}")


if __name__ == "__main__":
    main()
