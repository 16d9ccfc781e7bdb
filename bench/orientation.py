"""Speed of the orientation core against numpy TRIAD and scipy, all in one process.

Run: ``.venv/bin/python bench/orientation.py [--poses N] [--points M] [--repeat K]``

Prints poses/s and the ratio against each baseline (best of K runs each, interleaved), the
speed of ``Orientation.apply`` against ``P @ R.T``, and the share of memory bandwidth reached
against an ``np.copyto`` of a same-size array in the same run.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from posekit import Orientation


def best_time(fn: Callable[[], object], repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=10**6)
    parser.add_argument("--points", type=int, default=10**7)
    parser.add_argument("--repeat", type=int, default=9)
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    D = rng.standard_normal((args.poses, 3))
    S = rng.standard_normal((args.poses, 3))
    angles = Orientation.from_points(D, S).as_angles()
    euler = np.stack([angles[:, 0], -angles[:, 1], angles[:, 2]], -1)

    def posekit_run() -> np.ndarray:
        return Orientation.from_points(D, S).as_matrix()

    def triad_run() -> np.ndarray:
        # The baseline: the textbook TRIAD frame, as users write it with numpy.
        ex = D / np.linalg.norm(D, axis=-1, keepdims=True)
        ey = S - (S * ex).sum(-1, keepdims=True) * ex
        ey /= np.linalg.norm(ey, axis=-1, keepdims=True)
        R = np.stack([ex, ey, np.cross(ex, ey)], -1)
        return R

    def scipy_run() -> np.ndarray:
        matrices: np.ndarray = Rotation.from_euler("ZYX", euler).as_matrix()
        return matrices

    err = np.abs(posekit_run() - triad_run()).max()
    err_scipy = np.abs(posekit_run() - scipy_run()).max()
    times = {"posekit": float("inf"), "triad": float("inf"), "scipy": float("inf")}
    runs = {"posekit": posekit_run, "triad": triad_run, "scipy": scipy_run}
    for _ in range(args.repeat):  # interleave so that machine noise hits all alike
        for name, fn in runs.items():
            times[name] = min(times[name], best_time(fn, 1))

    n = args.poses
    print(f"from_points(D, S).as_matrix() on {n:,} poses (best of {args.repeat})")
    print(f"  max |R_posekit - R_triad| = {err:.2e}, max |R_posekit - R_scipy| = {err_scipy:.2e}")
    for name in runs:
        print(f"  {name:8s} {times[name] * 1e3:8.1f} ms  {n / times[name] / 1e6:6.2f} Mposes/s")
    for base, target in (("triad", 2), ("scipy", 8)):
        ratio = times[base] / times["posekit"]
        print(f"  ratio posekit / {base}: {ratio:.2f}x (target >= {target})")

    m = args.points
    P = rng.standard_normal((m, 3))
    o = Orientation.from_points(D[0], S[0])
    R = o.as_matrix()
    dst = np.empty_like(P)
    assert np.abs(o.apply(P[:1000]) - P[:1000] @ R.T).max() < 1e-12
    t_apply = t_matmul = t_copy = float("inf")
    for _ in range(max(3, args.repeat // 2)):
        t_apply = min(t_apply, best_time(lambda: o.apply(P), 1))
        t_matmul = min(t_matmul, best_time(lambda: P @ R.T, 1))
        t_copy = min(t_copy, best_time(lambda: np.copyto(dst, P), 1))
    moved = 2 * P.nbytes  # read the points, write the result
    print(f"apply on {m:,} points")
    print(f"  posekit apply {t_apply * 1e3:8.1f} ms   P @ R.T {t_matmul * 1e3:8.1f} ms")
    print(f"  ratio apply / matmul: {t_matmul / t_apply:.2f}x (target >= 0.8)")
    print(
        f"  bandwidth: apply {moved / t_apply / 1e9:.2f} GB/s, np.copyto {moved / t_copy / 1e9:.2f}"
        f" GB/s: {t_copy / t_apply:.0%} of the copy's"
    )


if __name__ == "__main__":
    main()
