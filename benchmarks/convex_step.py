"""Prototype of a Gauss-Newton step that sees the collision rows it runs into.

Research code for issue 3 (not the solver, and slow: 10-60 s a solve). The
shipped solver's model of the cubic penalty is blind to inequality rows that
are satisfied at the iterate (docs/method.md, "Why the steps are short").
Here every inequality row of a collision family within ``--near`` of its
bound (5 mm by default; ``--all-inequalities`` takes every inequality family)
enters the step's model as the cubic penalty of its linearization:

    m(d) = ||J d + r||^2 + lambda ||d||^2 + sum_k mu w_k max(0, -(c_k + a_k . d))^3

with ``J, r`` the objective and equality rows and the other inequality rows
as in the solver. ``m`` is convex; the step is its minimizer, by Newton with
backtracking (``--inner`` steps, a fresh CHOLMOD factorization each). The
outer loop is the solver's: the same line search on the true cost, damping
rules, warm-up stage, stationarity tests and penalty growth (no stall stop).

Every row's Jacobian is taken by the problem's own family functions at every
iteration and assembled with SciPy, so the time per iteration says nothing
about what a built-in version would cost; the iterations and the plans are
the point. The result is written like ``dtamp solve`` does, for
``dtamp check``.

Run by hand: ``python benchmarks/convex_step.py SCENE [--set KEY=VALUE ...]
[--near M] [--all-inequalities] [--plain-warmup] [--plain-first] [--out DIR]``
(``--plain-warmup``: the solver's own step in the warm-up stage, the better
recipe). Measured 2026-12-15 in docs/method.md ("A step model that sees the
obstacles").
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402

import dtamp  # noqa: E402
from dtamp._plan import Result  # noqa: E402
from dtamp._solver import gauss_newton  # noqa: E402
from dtamp._transcription import _family_terms, initial_guess, warmup_mask  # noqa: E402


def family_functions(problem):
    """Per family: name, kind, weight, indices and a jitted ``x -> (values, Jacobian)``.

    The solver's own ``_family_terms``: as an objective of weight 1 it returns
    the raw values and Jacobian (the family's ``linearize`` or autodiff).
    """
    out = []
    for fam, spec, (idx, params, weight) in zip(problem.families, problem._spec, problem._data, strict=True):
        residual, kind, mode = spec[0], spec[1], spec[2]

        def fn(x, residual=residual, mode=mode, idx=idx, params=params):
            value, _, jac = _family_terms(residual, "objective", 1.0, mode, x, None, idx, params)
            return value, jac

        out.append((fam.name, kind, float(weight), np.asarray(idx), jax.jit(fn)))
    return out


class ConvexStep:
    def __init__(self, problem, near: float, all_inequalities: bool, inner: int):
        self.problem, self.near, self.all_inequalities, self.inner = problem, near, all_inequalities, inner
        self.families = family_functions(problem)
        self.size = problem.size

    def _sparse(self, idx, jac):
        instances, rows, width = jac.shape
        row = np.repeat(np.arange(instances * rows), width)
        col = np.repeat(idx[:, None, :], rows, axis=1).reshape(-1)
        return sp.csr_matrix((jac.reshape(-1), (row, col)), shape=(instances * rows, self.size))

    def assemble(self, x, mu):
        """Least-squares rows (J, r) and modelled inequality rows (A, c, weights)."""
        lsq_j, lsq_r, rows_a, rows_c, rows_w = [], [], [], [], []
        for name, kind, weight, idx, fn in self.families:
            value, jac = fn(jnp.asarray(x))
            value = np.asarray(value).reshape(idx.shape[0], -1)
            jac = np.asarray(jac).reshape(idx.shape[0], value.shape[1], idx.shape[1])
            if kind in ("objective", "equality"):
                scale = np.sqrt(weight if kind == "objective" else weight * mu[0])
                lsq_j.append(scale * self._sparse(idx, jac))
                lsq_r.append(scale * value.reshape(-1))
                continue
            c = value.reshape(-1)
            modelled = self.all_inequalities or "collision" in name
            keep = c < (self.near if modelled else 0.0)
            rows_a.append(self._sparse(idx, jac)[keep])
            rows_c.append(c[keep])
            rows_w.append(np.full(int(keep.sum()), weight * mu[1]))
        return (
            sp.vstack(lsq_j).tocsr(),
            np.concatenate(lsq_r),
            sp.vstack(rows_a).tocsr(),
            np.concatenate(rows_c),
            np.concatenate(rows_w),
        )

    def step(self, x, mu, damping, free):
        """The minimizer of the convex model and the model's decrease."""
        from sksparse.cholmod import cholesky

        jac, r, a, c, w = self.assemble(x, mu)
        jtj, jtr = (jac.T @ jac).tocsc(), jac.T @ r

        def model(d):
            v = np.maximum(0.0, -(c + a @ d))
            res = jac @ d + r
            return res @ res + damping * d @ d + np.sum(w * v**3)

        d = np.zeros(self.size)
        for _ in range(self.inner):
            v = np.maximum(0.0, -(c + a @ d))
            grad = np.where(free, 2 * (jtj @ d + jtr) + 2 * damping * d - a.T @ (3 * w * v**2), 0.0)
            hess = 2 * jtj + a.T @ sp.diags(6 * w * v) @ a + sp.identity(self.size) * (2 * damping)
            hess = (hess + sp.diags(np.where(free, 0.0, 1.0))).tocsc()
            newton = np.where(free, -cholesky(hess)(grad), 0.0)
            start, t, slope = model(d), 1.0, grad @ newton
            while model(d + t * newton) > start + 1e-4 * t * slope and t > 1e-4:
                t *= 0.5
            d = d + t * newton
            if np.max(np.abs(t * newton)) < 1e-9:
                break
        return d, model(d) - model(np.zeros(self.size))

    def solve(self, x0, settings, penalty, frozen=None, max_iterations=None):
        problem = self.problem
        x, mu = x0.copy(), np.array([penalty.equality, penalty.inequality])
        free = np.ones(self.size, dtype=bool) if frozen is None else ~frozen
        cost = problem.cost(x, tuple(mu))[0]
        damping, iteration, evaluations, failures, status = settings.initial_damping, 0, 0, 0, "max_iterations"
        while iteration < (max_iterations or settings.max_iterations):
            d, predicted = self.step(x, mu, damping, free)
            alpha, accepted, trial_cost = 1.0, False, cost
            while alpha >= 1 / 64:
                trial_cost = problem.cost(x + alpha * d, tuple(mu))[0]
                evaluations += 1
                if np.isfinite(trial_cost) and trial_cost <= cost + 1e-4 * alpha * predicted:
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted:
                damping *= 10
                failures += 1
                if failures <= 30:
                    continue
                stationary = True
            else:
                failures, iteration, previous = 0, iteration + 1, cost
                x, cost = x + alpha * d, trial_cost
                damping = max(damping / 3, 1e-12) if alpha == 1.0 else min(damping * 2, 1e10)
                small = np.max(np.abs(alpha * d)) < settings.step_tolerance
                stationary = small or previous - cost <= settings.cost_tolerance * max(1.0, cost)
            if stationary:
                largest = max(problem.linearize(x, tuple(mu))[3].values())
                if largest <= settings.violation_tolerance:
                    status = "converged"
                    break
                if mu[0] * penalty.growth > penalty.max:
                    status = "constraints_not_satisfied"
                    break
                mu = mu * penalty.growth
                damping, failures = max(damping, settings.initial_damping), 0
                cost = problem.cost(x, tuple(mu))[0]
        return x, iteration, evaluations, status


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene")
    parser.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE")
    parser.add_argument("--near", type=float, default=0.005, help="modelled rows: within this of their bound (m)")
    parser.add_argument("--all-inequalities", action="store_true", help="model every inequality family too")
    parser.add_argument("--inner", type=int, default=8, help="Newton steps on the model")
    parser.add_argument("--plain-warmup", action="store_true", help="the warm-up stage with the solver's own step")
    parser.add_argument(
        "--plain-first", action="store_true", help="the solver's own step until the first stationary point"
    )
    parser.add_argument("--out", default="out/convex_step")
    args = parser.parse_args()
    scene = dtamp.load_scene(args.scene, overrides=args.overrides)
    problem = dtamp.build_problem(scene)
    problem.compile()
    stepper = ConvexStep(problem, args.near, args.all_inequalities, args.inner)
    start = time.perf_counter()
    x, settings, warmup = initial_guess(problem), scene.solver, 0
    if settings.warmup_iterations > 0 and args.plain_warmup:
        stage = dataclasses.replace(settings, max_iterations=settings.warmup_iterations)
        x, first = gauss_newton(problem, x, stage, scene.penalty, frozen=warmup_mask(problem))
        warmup = first.iterations
    elif settings.warmup_iterations > 0:
        x, warmup, _, _ = stepper.solve(
            x, settings, scene.penalty, frozen=warmup_mask(problem), max_iterations=settings.warmup_iterations
        )
    if args.plain_first:
        # Stops at the first stationary point: one more growth would pass penalty.max.
        first_stage = dataclasses.replace(scene.penalty, max=scene.penalty.equality)
        x, first = gauss_newton(problem, x, settings, first_stage)
        warmup += first.iterations
    x, iterations, evaluations, status = stepper.solve(x, settings, scene.penalty)
    _, report = gauss_newton(problem, x, dataclasses.replace(settings, max_iterations=0), scene.penalty)
    result = Result(scene, problem, x, dataclasses.replace(report, status=status, converged=status == "converged"))
    print(
        f"{args.scene} {' '.join(args.overrides)}: {status}, {warmup} + {iterations} iterations, "
        f"{evaluations} cost evaluations in the main stage, {time.perf_counter() - start:.1f} s (prototype)"
    )
    for event in result.events:
        print("  " + event.describe())
    print(f"wrote {result.save(args.out)}")
    return 0 if status == "converged" else 1


if __name__ == "__main__":
    sys.exit(main())
