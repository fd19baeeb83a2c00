"""Time one factorization + solve of the Gauss-Newton matrix with each backend.

Run by hand: ``python benchmarks/factorization.py [SCENE ...]`` (default: the
paper's chain_1, chain_5, wall, reorient, drawer and three_blocks scenes).
Prints, per scene, the matrix size, the band and border of the time ordering,
and the mean milliseconds of ``solve`` for ``banded``, ``cholmod`` (when
scikit-sparse is installed) and ``cholespy``, on the matrix at the initial
guess plus a small damping. All backends' steps agree to 1e-8 (checked here).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ["chain_1", "chain_5", "wall", "reorient", "drawer", "three_blocks"]


def mean_ms(function, repeats: int = 30) -> float:
    function()
    start = time.perf_counter()
    for _ in range(repeats):
        function()
    return (time.perf_counter() - start) / repeats * 1e3


def main(argv: list[str]) -> int:
    import dtamp
    from dtamp._solver import BandedCholesky, SparseCholesky
    from dtamp._transcription import initial_guess

    for name in argv or DEFAULT:
        path = Path(name) if name.endswith(".yaml") else ROOT / "scenes" / "paper" / f"{name}.yaml"
        scene = dtamp.load_scene(path)
        problem = dtamp.build_problem(scene)
        _, grad, hess, _ = problem.linearize(initial_guess(problem), (1e3, 1e6))
        data = hess.copy()
        data[problem.diagonal_positions] += 1e-3
        banded = BandedCholesky(
            problem.hessian_indptr, problem.hessian_rows, problem.size, problem.layout.elimination_keys()
        )
        factors = {"banded": banded}
        for backend in ("cholmod", "cholespy"):
            try:
                factor = SparseCholesky(problem.hessian_indptr, problem.hessian_rows, problem.size, backend)
                factor.solve(data, grad)
            except ImportError:
                continue
            factors[backend] = factor
        reference = banded.solve(data, grad)
        times = {}
        for backend, factor in factors.items():
            step = factor.solve(data, grad)
            assert np.max(np.abs(step - reference)) <= 1e-8 * np.max(np.abs(reference)), backend
            times[backend] = mean_ms(lambda f=factor, d=data, g=grad: f.solve(d, g))
        print(
            f"{scene.name:14s} n={problem.size:5d} band={banded.bandwidth:4d} border={banded.border:3d} "
            + " ".join(f"{k} {v:6.2f} ms" for k, v in times.items()),
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
