"""Per residual family: compile time, linearization time and collision activity.

For one scene, every family of the built problem on its own:

* ``compile_s``: XLA compilation of its vmapped Jacobian (values and
  Jacobian blocks, no assembly), with JAX's caches off;
* ``jacobian_ms``: one evaluation of it at the initial guess, best of 10;
* for the families with an active set (the robot collision families), the
  fraction of instances with a violated row at every iterate of a solve:
  mean and largest, which is what ``ACTIVE_FRACTION`` in
  ``dtamp/terms/collision.py`` is chosen from.

Run by hand, not in CI: ``python benchmarks/families.py SCENE [--no-solve]``.
Prints a table; nothing is written.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("DTAMP_CACHE_DIR", "off")
ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene")
    parser.add_argument("--no-solve", action="store_true", help="skip the activity measurement")
    args = parser.parse_args()

    import jax
    import jax.numpy as jnp
    import numpy as np

    import dtamp
    from dtamp._transcription import _family_terms, initial_guess

    scene = dtamp.load_scene(args.scene)
    problem = dtamp.build_problem(scene)
    x = jnp.asarray(initial_guess(problem))
    penalty = jnp.array([scene.penalty.equality, scene.penalty.inequality])

    rows = []
    for fam, spec, (idx, params, weight) in zip(problem.families, problem._spec, problem._data, strict=True):
        residual, kind, mode = spec[:3]

        def jacobian(x, idx, params, weight, residual=residual, kind=kind, mode=mode):
            return _family_terms(residual, kind, weight, mode, x, penalty, idx, params)[2]

        start = time.perf_counter()
        compiled = jax.jit(jacobian).lower(x, idx, params, weight).compile()
        compile_s = time.perf_counter() - start
        times = []
        for _ in range(10):
            start = time.perf_counter()
            jax.block_until_ready(compiled(x, idx, params, weight))
            times.append(time.perf_counter() - start)
        rows.append([fam.name, fam.instances, idx.shape[1], compile_s, 1000 * min(times)])

    activity: dict[int, list[float]] = {}
    if not args.no_solve:
        watched = [k for k, f in enumerate(problem.families) if f.active_fraction]
        values = {k: jax.jit(jax.vmap(problem.families[k].residual)) for k in watched}
        linearize = problem.linearize

        def watching(point, mu):
            for k in watched:
                idx, params, _ = problem._data[k]
                v = np.asarray(values[k](jnp.asarray(point)[idx], params))
                activity.setdefault(k, []).append(float((v.min(axis=1) < 0).mean()))
            return linearize(point, mu)

        problem.linearize = watching  # type: ignore[method-assign]
        result = dtamp.solve(scene, problem=problem)
        print(f"solve: {result.report.status}, {result.report.iterations} iterations\n")

    print(f"{'family':30s} {'inst':>5s} {'width':>5s} {'compile s':>9s} {'jac ms':>7s}  violated mean / max")
    for k, (name, instances, width, compile_s, ms) in enumerate(rows):
        share = activity.get(k)
        tail = f"  {np.mean(share):.3f} / {np.max(share):.3f}" if share else ""
        print(f"{name:30s} {instances:5d} {width:5d} {compile_s:9.2f} {ms:7.2f}{tail}")
    print(f"{'total':30s} {'':5s} {'':5s} {sum(r[3] for r in rows):9.2f} {sum(r[4] for r in rows):7.2f}")


if __name__ == "__main__":
    sys.exit(main())
