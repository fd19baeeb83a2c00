"""The collision step model (``solver.step_model: collision_cubic``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import dtamp
from dtamp._solver import gauss_newton, make_factorization
from dtamp._step_model import CollisionCubicModel, _Rows
from dtamp._transcription import initial_guess, warmup_mask
from dtamp.check import check_result

from .conftest import SCENES, compiled_batch, instances_of

NEAR = 0.005


@pytest.fixture(scope="module")
def wall_after_warmup():
    """wall.yaml's problem at the end of its warm-up stage, linearized with near rows."""
    scene = dtamp.load_scene(SCENES / "paper" / "wall.yaml", overrides=["solver.step_model=collision_cubic"])
    problem = dtamp.build_problem(scene)
    stage = dataclasses.replace(scene.solver, max_iterations=scene.solver.warmup_iterations)
    x, _ = gauss_newton(problem, initial_guess(problem), stage, scene.penalty, frozen=warmup_mask(problem))
    mu = (scene.penalty.equality, scene.penalty.inequality)
    plain = problem.linearize(x, mu)
    _, grad, hess, _, near = problem.linearize_with_near_rows(x, mu, NEAR)
    return scene, problem, x, mu, grad, hess, near, plain


def _gauss_newton_step(problem, hess, grad, damping):
    data = hess.copy()
    data[problem.diagonal_positions] += damping
    return -make_factorization(problem).solve(data, grad)


def test_without_near_rows_the_model_step_is_the_gauss_newton_step(wall_after_warmup):
    _, problem, _, mu, grad, hess, _, _ = wall_after_warmup
    chol = make_factorization(problem)
    step, predicted = CollisionCubicModel(problem, 8).step([], mu[1], hess, grad, 1.0, chol.solve)
    expected = _gauss_newton_step(problem, hess, grad, 1.0)
    np.testing.assert_allclose(step, expected, rtol=1e-8, atol=1e-10)
    # The predicted change is that of the damped quadratic model, twice over (cost = ||r||^2).
    assert predicted == pytest.approx(float(grad @ step), rel=1e-6)


def test_leaving_the_active_set_families_out_is_exact(wall_after_warmup):
    """The model's linearization plus the left-out rows' Gauss-Newton terms is the solver's."""
    _, problem, _, mu, grad, hess, near, (plain_cost, plain_grad, plain_hess, plain_violations) = wall_after_warmup
    cost, *_ = problem.linearize_with_near_rows(wall_after_warmup[2], mu, NEAR)
    assert cost == pytest.approx(plain_cost, rel=1e-10)
    grad, hess = grad.copy(), hess.copy()
    left_out = 0
    for part in near:
        if part.in_hessian:
            continue
        rows = _Rows([part], mu[1], problem.size, problem.hessian_nnz)
        v = rows.violation(np.zeros(problem.size))
        left_out += int((v > 0).sum())
        grad += rows.gradient(-1.5 * rows.weight * v**2)
        hess += rows.hessian(2.25 * rows.weight * v)
    assert left_out > 0, "some robot collision rows are violated after the warm-up"
    np.testing.assert_allclose(grad, plain_grad, rtol=1e-9, atol=1e-9 * np.abs(plain_grad).max())
    np.testing.assert_allclose(hess, plain_hess, rtol=1e-9, atol=1e-9 * np.abs(plain_hess).max())
    violations = problem.linearize_with_near_rows(wall_after_warmup[2], mu, NEAR)[3]
    assert violations == pytest.approx(plain_violations, rel=1e-9, abs=1e-12)


def test_near_rows_are_exact_and_include_satisfied_ones(wall_after_warmup):
    """Values and Jacobians of the near rows match the family's own, and satisfied rows are in."""
    _, problem, x, _, _, _, near, _ = wall_after_warmup
    assert near, "the warm-up ends with collision rows near contact"
    satisfied = 0
    for rows in near:
        fam = problem.families[rows.position]
        first = np.asarray(rows.instances[:4])
        np.testing.assert_array_equal(rows.indices[: len(first)], fam.indices[first])
        values = np.asarray(compiled_batch(fam.residual)(*instances_of(fam, x, first)))
        np.testing.assert_allclose(rows.values[: len(first)], values, atol=1e-9)
        assert (rows.values[rows.rows] < NEAR).all()
        satisfied += int(((rows.values >= 0) & rows.rows).sum())
    assert satisfied > 0


def test_model_step_sees_the_rows_a_gauss_newton_step_would_cross(wall_after_warmup):
    """The model's step violates the linearized near rows far less than the Gauss-Newton step."""
    _, problem, _, mu, grad, hess, near, (_, plain_grad, plain_hess, _) = wall_after_warmup
    chol = make_factorization(problem)
    damping = 1e-2
    model = CollisionCubicModel(problem, 8)
    step, predicted = model.step(near, mu[1], hess, grad, damping, chol.solve)
    plain = _gauss_newton_step(problem, plain_hess, plain_grad, damping)

    def crossed(d):
        worst = 0.0
        for rows in near:
            linear = rows.values + np.einsum("nml,nl->nm", rows.jacobian, d[rows.indices])
            worst = max(worst, float(np.max(np.where(rows.rows, -linear, 0.0), initial=0.0)))
        return worst

    assert crossed(plain) > 0.05, "the plain step crosses a near row by more than 5 cm"
    assert crossed(step) < 0.25 * crossed(plain)
    assert predicted < 0.0


def test_wall_with_the_step_model_gives_the_paper_plan(tmp_path):
    """V-A with the step model: the UR5 picks and hands over to the Kinova, in fewer iterations."""
    scene = dtamp.load_scene(SCENES / "paper" / "wall.yaml", overrides=["solver.step_model=collision_cubic"])
    result = dtamp.solve(scene)
    assert result.converged, result.report.status
    picks = [e for e in result.events if e.type == "pick"]
    assert picks[0].robot == "ur5"
    assert [(e.source, e.target) for e in result.handovers] == [("ur5", "kinova")]
    assert result.events[-1].type == "place" and result.events[-1].robot == "kinova"
    plain = dtamp.load_scene(SCENES / "paper" / "wall.yaml")
    assert result.report.iterations < dtamp.solve(plain, problem=result.problem).report.iterations
    result.save(tmp_path)
    report = check_result(tmp_path)
    assert report.ok, report.describe()


def test_a_stalled_default_step_falls_back_to_the_step_model(tmp_path):
    """wall.yaml with its initial damping 0.1% lower stalls with the default step; the fallback solves it.

    One of the V-A variants of ``benchmarks/robustness.py``: the default
    step ends with ``violation_stalled``, and the main stage run again from
    the warm-up's iterate with ``collision_cubic`` gives the paper's plan.
    """
    overrides = [f"solver.initial_damping={3.0 * 0.999!r}"]
    alone = dtamp.load_scene(SCENES / "paper" / "wall.yaml", overrides=[*overrides, "solver.fallback_step_model=none"])
    problem = dtamp.build_problem(alone)
    stalled = dtamp.solve(alone, problem=problem)
    assert not stalled.converged and stalled.report.status in ("violation_stalled", "constraints_not_satisfied")
    assert [a.step_model for a in stalled.report.attempts] == ["gauss_newton"]

    scene = dtamp.load_scene(SCENES / "paper" / "wall.yaml", overrides=overrides)
    notes: list[str] = []
    result = dtamp.solve(scene, problem=problem, notify=notes.append)
    report = result.report
    assert result.converged, report.status
    first, again = report.attempts
    # The first run is the stalled solve's main stage, bit for bit.
    assert (first.step_model, first.status) == ("gauss_newton", stalled.report.status)
    assert first.iterations == stalled.report.iterations - stalled.report.warmup_iterations
    assert report.history[: stalled.report.iterations] == stalled.report.history
    assert (again.step_model, again.status, report.step_model) == ("collision_cubic", "converged", "collision_cubic")
    assert len(notes) == 1 and "collision_cubic" in notes[0]
    # Iterations and history cover the warm-up and both runs; the plan is the paper's.
    assert report.iterations == report.warmup_iterations + first.iterations + again.iterations == len(report.history)
    assert [h.iteration for h in report.history] == list(range(1, report.iterations + 1))
    assert report.solve_s >= first.solve_s + again.solve_s
    assert [e.robot for e in result.events if e.type == "pick"][0] == "ur5"
    assert [(e.source, e.target) for e in result.handovers] == [("ur5", "kinova")]
    written = result.to_dict()["solver"]
    assert [a["status"] for a in written["attempts"]] == [first.status, "converged"]
    assert written["step_model"] == "collision_cubic"
    # The fallback's plan holds up from the written result alone.
    result.save(tmp_path)
    checked = check_result(tmp_path)
    assert checked.ok, checked.describe()
