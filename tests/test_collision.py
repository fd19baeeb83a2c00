"""Collision primitives, fitted models, families and the mesh check."""

from __future__ import annotations

import dataclasses
import functools
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dtamp
from dtamp import _transcription as transcription
from dtamp._collision import (
    BOX_SMOOTHING,
    box_box_distance,
    box_halfspace_distance,
    capsule_box_distance,
    capsule_capsule_distance,
    capsule_halfspace_distance,
    point_box_distance,
)
from dtamp._collision_model import collision_model, fit_capsule
from dtamp._robot import get_builtin_model
from dtamp._rotations import rpy_to_matrix_np
from dtamp._transcription import Problem, initial_guess
from dtamp.check import check_collisions, check_result
from dtamp.terms import collision as collision_terms

from .conftest import compiled_batch, finite_differences, instances_of

REPO = Path(__file__).resolve().parent.parent
rng = np.random.default_rng(7)


def _segment_points(a, b, count=4001):
    t = np.linspace(0.0, 1.0, count)[:, None]
    return a + t * (b - a)


def _box_surface_points(rotation, center, half, per_side=60):
    """Points on the six faces of a box."""
    grid = np.linspace(-1.0, 1.0, per_side)
    u, v = np.meshgrid(grid, grid)
    faces = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            local = np.zeros((u.size, 3))
            others = [k for k in range(3) if k != axis]
            local[:, axis] = sign
            local[:, others[0]] = u.ravel()
            local[:, others[1]] = v.ravel()
            faces.append(local * half)
    return np.concatenate(faces) @ rotation.T + center


def _inside(points, rotation, center, half):
    local = (points - center) @ rotation
    return np.all(np.abs(local) <= half, axis=1)


def _random_box():
    return rpy_to_matrix_np(rng.normal(size=3)), rng.normal(scale=0.05, size=3), rng.uniform(0.05, 0.3, 3)


def test_point_box_distance_matches_sampled_surface():
    for _ in range(40):
        rotation, center, half = _random_box()
        surface = _box_surface_points(rotation, center, half)
        p = center + rng.normal(scale=0.3, size=3)
        nearest = np.min(np.linalg.norm(surface - p, axis=1))
        reference = -nearest if _inside(p[None], rotation, center, half)[0] else nearest
        value = float(point_box_distance(p, rotation, center, half))
        assert value == pytest.approx(reference, abs=2.0 * float(np.max(half)) / 59 + 1e-9)


def test_capsule_capsule_distance_matches_sampled_segments():
    for n in range(60):
        a1, b1, a2, b2 = rng.normal(scale=0.3, size=(4, 3))
        if n % 4 == 0:
            b2 = a2 + 0.7 * (b1 - a1)  # parallel axes
        if n % 5 == 0:
            b1 = a1.copy()  # a sphere
        r1, r2 = rng.uniform(0.0, 0.3, 2)
        p, q = _segment_points(a1, b1, 1501), _segment_points(a2, b2, 1501)
        axis_gap = np.min(np.linalg.norm(p[:, None] - q[None], axis=-1))
        value = float(capsule_capsule_distance(a1, b1, r1, a2, b2, r2))
        # Sampling only overestimates the gap between the axes.
        assert axis_gap - r1 - r2 - 1e-3 <= value <= axis_gap - r1 - r2 + 1e-9


def test_capsule_box_distance_matches_sampled_axis_and_surface():
    for _ in range(60):
        rotation, center, half = _random_box()
        a, b = center + rng.normal(scale=0.35, size=(2, 3))
        radius = rng.uniform(0.0, 0.1)
        axis = _segment_points(a, b)
        local = (axis - center) @ rotation
        q = np.abs(local) - half
        deepest = np.min(np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0))
        value = float(capsule_box_distance(a, b, radius, rotation, center, half))
        assert value == pytest.approx(deepest - radius, abs=1e-4)
        if not _inside(axis, rotation, center, half).any():
            # Apart: the distance between sampled axis and sampled surface.
            surface = _box_surface_points(rotation, center, half, per_side=40)
            gap = np.min(np.linalg.norm(axis[::20, None] - surface[None], axis=-1))
            assert value <= gap - radius + 1e-9
            assert value >= gap - radius - 0.02


def test_box_box_distance_is_a_tight_lower_bound():
    for _ in range(30):
        r1, c1, h1 = _random_box()
        r2, c2, h2 = _random_box()
        c2 = c2 + rng.normal(scale=0.4, size=3)
        value = float(box_box_distance(r1, c1, h1, r2, c2, h2))
        s1 = _box_surface_points(r1, c1, h1, per_side=30)
        s2 = _box_surface_points(r2, c2, h2, per_side=30)
        overlap = _inside(s1, r2, c2, h2).any() or _inside(s2, r1, c1, h1).any()
        if overlap:
            assert value < 0.0
        else:
            gap = np.min(np.linalg.norm(s1[::3, None] - s2[None, ::3], axis=-1))
            assert value <= gap + 1e-9
    # Face to face, aligned: the gap, and minus the overlap in penetration.
    eye = np.eye(3)
    half = np.array([0.1, 0.2, 0.3])
    for gap in (0.05, 0.001, -0.02):
        center = np.array([0.2 + gap, 0.05, -0.1])
        value = float(box_box_distance(eye, np.zeros(3), half, eye, center, half))
        assert value == pytest.approx(gap, abs=BOX_SMOOTHING * np.log(15.0))


def test_broad_phase_bounds_are_lower_bounds():
    """The broad phase's batched bounds never exceed the capsule-box distance, nor the
    sampled gap between two boxes (so a pair they clear is clear)."""
    capsules, boxes = [], []
    for _ in range(40):
        rotation, center, half = _random_box()
        a, b = rng.normal(scale=0.3, size=3), rng.normal(scale=0.3, size=3)
        radius = rng.uniform(0.01, 0.08)
        capsules.append((np.concatenate([a, b, rotation.reshape(-1), center]), [radius, *half]))
        r2, c2, h2 = _random_box()
        boxes.append(
            (
                np.concatenate([rotation.reshape(-1), center, r2.reshape(-1), c2 + rng.normal(scale=0.4, size=3)]),
                [*half, *h2],
            )
        )
    for kernel, items in (("cb", capsules), ("bb", boxes)):
        geometry = np.array([g for g, _ in items])[None]  # [1 instance, P pairs, k]
        constants = np.array([c for _, c in items])
        bounds = np.asarray(collision_terms.pair_bounds(kernel, jnp.asarray(geometry), constants))[0]
        for (g, c), bound in zip(items, bounds, strict=True):
            if kernel == "cb":
                exact = float(
                    capsule_box_distance(g[0:3], g[3:6], c[0], g[6:15].reshape(3, 3), g[15:18], np.array(c[1:4]))
                )
                assert bound <= exact + 1e-12
                continue
            r1, c1, r2, c2 = g[0:9].reshape(3, 3), g[9:12], g[12:21].reshape(3, 3), g[21:24]
            s1 = _box_surface_points(r1, c1, np.array(c[0:3]), per_side=20)
            s2 = _box_surface_points(r2, c2, np.array(c[3:6]), per_side=20)
            if not (_inside(s1, r2, c2, np.array(c[3:6])).any() or _inside(s2, r1, c1, np.array(c[0:3])).any()):
                assert bound <= np.min(np.linalg.norm(s1[:, None] - s2[None], axis=-1)) + 1e-9
    # Near contact they are tight enough to cull: a far pair's bound is positive.
    assert (bounds > 0).any()


def test_half_space_distances_are_exact():
    up = np.array([0.0, 0.0, 1.0])
    rotation, center, half = _random_box()
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * half @ rotation.T + center
    assert float(box_halfspace_distance(rotation, center, half, up, 0.01)) == pytest.approx(corners[:, 2].min() - 0.01)
    a, b = np.array([0.0, 0.0, 0.3]), np.array([0.1, 0.2, -0.05])
    values = np.asarray(capsule_halfspace_distance(a, b, 0.02, up, 0.0))
    np.testing.assert_allclose(values, [0.28, -0.07])


def _fd_gradient(fn, x, eps=1e-6):
    out = np.zeros_like(x)
    for k in range(x.size):
        step = np.zeros_like(x)
        step[k] = eps
        out[k] = (fn(x + step) - fn(x - step)) / (2 * eps)
    return out


@pytest.mark.parametrize("target", [0.002, -0.03])
def test_distance_gradients_match_finite_differences(target):
    """Near contact (2 mm apart) and in penetration (3 cm deep)."""
    rotation, center, half = (
        rpy_to_matrix_np(np.array([0.3, -0.2, 0.5])),
        np.array([0.1, 0.0, 0.2]),
        np.array([0.1, 0.15, 0.2]),
    )
    # Capsule against box: slide the capsule along the box normal to the target distance.
    a0, b0 = np.array([0.5, -0.1, 0.25]), np.array([0.45, 0.2, 0.15])
    # The axis itself 1.2 cm outside or 2 cm inside (on the surface the
    # distance has a kink, where finite differences mean nothing).
    radius = 0.01

    def cb(v):
        return float(capsule_box_distance(v[:3], v[3:6], radius, rotation, center, v[6:9]))

    direction = center - 0.5 * (a0 + b0)
    direction /= np.linalg.norm(direction)
    x = np.concatenate([a0, b0, half])
    for _ in range(60):  # move to the target distance (Newton on a line)
        x[:6] += np.tile(direction, 2) * (cb(x) - target)
    assert cb(x) == pytest.approx(target, abs=1e-6)
    grad = np.asarray(jax.grad(lambda v: capsule_box_distance(v[:3], v[3:6], radius, rotation, center, v[6:9]))(x))
    np.testing.assert_allclose(grad, _fd_gradient(cb, x), atol=1e-6)

    # Capsule against capsule.
    a2, b2 = np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.3, 0.1])
    v0 = np.concatenate([np.array([0.2, 0.1, 0.0]), np.array([0.25, 0.2, 0.3]), a2, b2])
    gap = float(capsule_capsule_distance(v0[:3], v0[3:6], 0.0, v0[6:9], v0[9:12], 0.0))
    r = 0.5 * (gap - target)

    def cc(v):
        return float(capsule_capsule_distance(v[:3], v[3:6], r, v[6:9], v[9:12], r))

    grad = np.asarray(jax.grad(lambda v: capsule_capsule_distance(v[:3], v[3:6], r, v[6:9], v[9:12], r))(v0))
    assert cc(v0) == pytest.approx(target, abs=1e-9)
    np.testing.assert_allclose(grad, _fd_gradient(cc, v0), atol=1e-6)

    # Box against box (smoothed maximum over the separating axes).
    r2, h2 = rpy_to_matrix_np(np.array([0.1, 0.4, -0.3])), np.array([0.05, 0.1, 0.08])
    c2 = center + np.array([0.0, 0.0, 1.0])

    def bb(c):
        return float(box_box_distance(rotation, center, half, r2, c, h2))

    for _ in range(60):
        c2 = c2 - np.array([0.0, 0.0, 1.0]) * (bb(c2) - target)
    grad = np.asarray(jax.grad(lambda c: box_box_distance(rotation, center, half, r2, c, h2))(c2))
    np.testing.assert_allclose(grad, _fd_gradient(bb, c2), atol=1e-5)


def test_fitted_capsule_contains_every_point():
    points = rng.normal(size=(400, 3)) * np.array([0.3, 0.05, 0.08]) + np.array([0.1, 0.2, 0.3])
    a, b, radius = fit_capsule(points)
    d = np.array([float(capsule_capsule_distance(p, p, 0.0, a, b, radius)) for p in points[::7]])
    assert np.all(d <= 1e-9)
    assert radius < 0.35  # much thinner than the long axis


@pytest.mark.parametrize("name", ["ur5", "panda", "kinova", "kinova_mobile"])
def test_collision_model_covers_the_collision_meshes(name):
    """Every collision-mesh vertex of every link lies inside its fitted primitive."""
    import trimesh
    import yourdfpy

    model = get_builtin_model(name)
    cm = collision_model(model)
    assert cm.self_pairs, "no self-collision pairs selected"
    urdf = yourdfpy.URDF.load(str(model.urdf_path), load_meshes=False, build_collision_scene_graph=False)
    for k, link in enumerate(cm.capsule_link):
        if link == "dtamp_gripper":
            continue
        (a, b), radius = cm.capsule_in_link[k], cm.capsule_radius[k]
        for element in urdf.link_map[link].collisions:
            if element.geometry.mesh is None:
                continue
            from dtamp._robot import resolve_mesh_filename

            path = resolve_mesh_filename(element.geometry.mesh.filename, model.urdf_path.parent)
            vertices = np.asarray(trimesh.load(str(path), force="mesh").vertices)
            origin = element.origin if element.origin is not None else np.eye(4)
            vertices = vertices @ origin[:3, :3].T + origin[:3, 3]
            ab = b - a
            t = np.clip((vertices - a) @ ab / max(ab @ ab, 1e-18), 0.0, 1.0)
            distance = np.linalg.norm(vertices - (a + t[:, None] * ab), axis=1)
            assert distance.max() <= radius + 1e-9, link


def test_collision_linearization_matches_finite_differences():
    """The chain-rule Jacobians of the collision families equal finite differences."""
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / "wall.yaml")
    problem = dtamp.build_problem(scene)
    x = initial_guess(problem) + np.random.default_rng(3).normal(0.0, 0.05, problem.size)
    seen = set()
    for fam in problem.families:
        if fam.linearize is None:
            continue
        seen.add(fam.name)
        local, params = instances_of(fam, x, np.random.default_rng(4).choice(fam.instances, size=2, replace=False))
        value, jac = compiled_batch(fam.linearize)(local, params)
        expected, fd = finite_differences(fam.residual, local, params)
        np.testing.assert_allclose(np.asarray(value), expected, atol=1e-12)
        np.testing.assert_allclose(np.asarray(jac), fd, atol=1e-5, err_msg=fam.name)
    assert {
        "self_collision",
        "environment_collision",
        "robot_collision",
        "object_collision",
        "object_environment_collision",
    } <= seen


def test_closed_form_geometry_jacobians_equal_autodiff():
    """The robots' geometry Jacobians and the capsule pairs' gradients equal forward / reverse mode.

    wall.yaml's Kinova has prismatic base joints and a box (the platform).
    """
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / "wall.yaml")
    builder = collision_terms._Builder(dtamp.build_problem(scene).context)
    for i, robot in enumerate(scene.robots):
        q, mount = jnp.asarray(rng.normal(size=robot.model.dof)), jnp.asarray(robot.mount.matrix())
        geometry, jacobian = builder.robot_geometry_jacobian(i, q, mount)
        np.testing.assert_allclose(geometry, builder.robot_geometry(i, q, mount), atol=1e-14)
        reference = jax.jacfwd(lambda v, i=i, mount=mount: builder.robot_geometry(i, v, mount))(q)
        np.testing.assert_allclose(jacobian, reference, atol=1e-12, err_msg=robot.name)
    # Capsule pairs, with spheres (a == b) and parallel axes among them.
    ends = rng.normal(scale=0.3, size=(300, 12))
    ends[:40, 3:6] = ends[:40, 0:3]
    ends[40:80, 9:12] = ends[40:80, 6:9] + ends[40:80, 3:6] - ends[40:80, 0:3]
    radii = rng.uniform(0.01, 0.1, size=(300, 2))
    value, gradient = collision_terms._cc_gradient(jnp.asarray(ends).T, jnp.asarray(radii).T)

    def distance(v, c):
        return jnp.atleast_1d(collision_terms._cc(v, c))

    np.testing.assert_allclose(value, jax.vmap(distance)(ends, radii), atol=1e-14)
    np.testing.assert_allclose(gradient, jax.vmap(jax.jacrev(distance))(ends, radii), atol=1e-12)


def test_active_set_linearization_equals_the_full_one(monkeypatch):
    """Differentiating only violated collision instances gives the same cost, J^T r and J^T J.

    Checked at a point where few instances are violated (one chunk of
    ``ACTIVE_FRACTION``) and at points where many are (several chunks), both
    right after a cost evaluation at another point (the violated instances
    must be found anew), after one at the same point (they are reused) and
    after a bounded one there that stopped early (they are not known). The
    bounded cost itself: the whole cost when it is below the bound, a lower
    bound above it otherwise.
    """
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / "chain_1.yaml")
    # chain_1's families have 8-17 rows: blocks of 4 rows take J^T J's
    # violated-row path, with several blocks and a padded last one.
    monkeypatch.setattr(transcription, "ROW_BLOCK", 4)
    active = dtamp.build_problem(scene)
    assert max(active._rows_per_instance[id(f)] for f in active.families if f.active_fraction) >= 8
    monkeypatch.setattr(collision_terms, "ACTIVE_FRACTION", None)
    full = dtamp.build_problem(scene)
    assert any(f.active_fraction for f in active.families)
    assert not any(f.active_fraction for f in full.families)
    rng = np.random.default_rng(5)
    x0 = initial_guess(active)
    branches = set()
    stopped_after_environment = False
    stages = transcription._cost_stages(active.families, active._tables[1])
    assert set(stages) >= {0, 1, 2}
    for scale in (0.01, 0.3, 1.0):
        x = x0 + rng.normal(0.0, scale, x0.size)
        violated = 0
        for fam, (idx, params, _) in zip(active.families, active._data, strict=True):
            if fam.active_fraction:
                values = np.asarray(compiled_batch(fam.residual)(jnp.asarray(x)[idx], params))
                count = int((values.min(axis=1) < 0).sum())
                violated += count
                if count:
                    branches.add(count <= np.ceil(fam.active_fraction * fam.instances))
        cost_f, grad_f, hess_f, viol_f = full.linearize(x, (1e3, 1e6))
        # Bounded (the line search): complete below the bound; a lower bound
        # above it when the families evaluated so far already exceed it.
        total, objective = active.cost(x, (1e3, 1e6))
        full_total, full_objective = full.cost(x, (1e3, 1e6))
        np.testing.assert_allclose([total, objective], [full_total, full_objective], rtol=1e-12)
        assert active.cost(x, (1e3, 1e6), bound=total) == (total, objective)
        partial, no_objective = active.cost(x, (1e3, 1e6), bound=-1.0)  # stops after stage 0
        assert -1.0 < partial <= total and np.isnan(no_objective)
        # Stage 0 is the cheap inequality families: their parts' sum.
        first_stage = 0.0
        for fam, (idx, params, weight), stage in zip(active.families, active._data, stages, strict=True):
            if stage == 0:
                assert fam.kind == "inequality" and not fam.active_fraction
                values = np.asarray(compiled_batch(fam.residual)(jnp.asarray(x)[idx], params))
                first_stage += weight * 1e6 * float(np.sum(np.maximum(0.0, -values) ** 3))
        assert partial == pytest.approx(first_stage, rel=1e-12, abs=1e-300)
        # Past stage 0: it stops at a later stage or completes.
        later, later_objective = active.cost(x, (1e3, 1e6), bound=partial)
        if np.isnan(later_objective):
            stopped_after_environment = True
            assert partial < later <= total
        else:
            assert (later, later_objective) == (total, objective)
        # Last, a partial evaluation at x: its missing masks must not be reused.
        for last_cost_at, bound in ((x0, np.inf), (x, np.inf), (x, -1.0)):
            active.cost(last_cost_at, (1e3, 1e6), bound=bound)
            cost_a, grad_a, hess_a, viol_a = active.linearize(x, (1e3, 1e6))
            np.testing.assert_allclose(cost_a, cost_f, rtol=1e-12)
            np.testing.assert_allclose(grad_a, grad_f, rtol=1e-10, atol=1e-10 * np.abs(grad_f).max())
            np.testing.assert_allclose(hess_a, hess_f, rtol=1e-10, atol=1e-10 * np.abs(hess_f).max())
            assert viol_a == pytest.approx(viol_f)
    assert branches == {True, False}
    assert stopped_after_environment


def _chain_1_twins(seed: int, scale: float):
    """Two problems of chain_1 (one checked, one the reference), its initial guess and a random step."""
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / "chain_1.yaml")
    problem, reference = dtamp.build_problem(scene), dtamp.build_problem(scene)
    x = initial_guess(problem)
    return problem, reference, x, np.random.default_rng(seed).normal(0.0, scale, x.size)


def _same_linearization(a, b) -> bool:
    """Bitwise equal ``Problem.linearize`` results (cost, J^T r, J^T J data, violations)."""
    return a[0] == b[0] and np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2]) and a[3] == b[3]


def test_line_search_kernel_takes_the_trial_the_cost_calls_would_take():
    """One ``Problem.line_search`` call accepts the first trial that one ``cost`` call per trial would.

    Trials ``x + 2^-k step`` against bounds that reject none, the first two,
    all but the last, and all of them; the accepted trial's cost and
    objective are those of an unbounded evaluation there, and the
    linearization at it (reusing its evaluation) equals the one after a
    fresh cost evaluation.
    """
    problem, reference, x, step = _chain_1_twins(seed=11, scale=0.3)
    penalty = (1e3, 1e6)
    fractions = np.array(transcription.LINE_SEARCH_FRACTIONS)
    costs = np.array([reference.cost(x + f * step, penalty) for f in fractions])
    assert len(set(costs[:, 0])) == len(fractions)  # distinct trials, so the index is checked
    below = costs[:, 0] - 1e-9 * np.abs(costs[:, 0])
    for accept in (0, 2, len(fractions) - 1, None):
        bounds = costs[:, 0] + 1.0
        if accept is None:
            bounds = below.copy()
        else:
            bounds[:accept] = below[:accept]
        k, point, total, objective = problem.line_search(x, step, bounds, penalty)
        if accept is None:
            assert k == -1 and point is None and np.isnan(total) and np.isnan(objective)
            continue
        assert k == accept
        np.testing.assert_allclose([total, objective], costs[accept], rtol=1e-12)
        trial = x + fractions[accept] * step
        np.testing.assert_array_equal(point, trial)
        cost_a, grad_a, hess_a, viol_a = problem.linearize(trial, penalty)
        reference.cost(trial, penalty)
        cost_r, grad_r, hess_r, viol_r = reference.linearize(trial, penalty)
        np.testing.assert_allclose(cost_a, cost_r, rtol=1e-12)
        np.testing.assert_allclose(grad_a, grad_r, rtol=1e-10, atol=1e-10 * np.abs(grad_r).max())
        np.testing.assert_allclose(hess_a, hess_r, rtol=1e-10, atol=1e-10 * np.abs(hess_r).max())
        assert viol_a == pytest.approx(viol_r)


def test_linearization_queued_behind_the_line_search_is_the_plain_one():
    """``line_search(..., linearize_after=True)`` queues the linearization at its
    accepted trial; ``linearize`` there returns it, bitwise what a problem
    without the queue computes after a cost evaluation at that point. It is
    not used for other penalty weights, nor after a search that accepts none.
    """
    problem, reference, x, step = _chain_1_twins(seed=17, scale=0.3)
    penalty, grown = (1e3, 1e6), (3e3, 3e6)
    fractions = np.array(transcription.LINE_SEARCH_FRACTIONS)
    costs = np.array([reference.cost(x + f * step, penalty)[0] for f in fractions])
    below = costs - 1e-9 * np.abs(costs)

    calls = []
    kernel = problem._linearize

    def counting(*args):
        calls.append(args)
        return kernel(*args)

    problem._linearize = counting
    for accept in (0, 3):
        bounds = costs + 1.0
        bounds[:accept] = below[:accept]
        k, point, _, _ = problem.line_search(x, step, bounds, penalty, linearize_after=True)
        assert k == accept and len(calls) == 1
        reference.discard_reuse()
        reference.cost(point, penalty)
        expected = reference.linearize(point, penalty)
        found = problem.linearize(point, penalty)
        assert len(calls) == 1  # the queued linearization, no other
        assert _same_linearization(found, expected)
        calls.clear()
    # Other weights at the accepted point: linearized anew.
    problem.line_search(x, step, costs + 1.0, penalty, linearize_after=True)
    reference.discard_reuse()
    assert _same_linearization(problem.linearize(x + step, grown), reference.linearize(x + step, grown))
    assert len(calls) == 2
    # No trial accepted: the next linearization evaluates the cost and linearizes.
    calls.clear()
    k, _, _, _ = problem.line_search(x, step, below, penalty, linearize_after=True)
    assert k == -1
    reference.discard_reuse()
    assert _same_linearization(problem.linearize(x, penalty), reference.linearize(x, penalty))
    assert len(calls) == 2
    # Without the flag nothing is queued.
    calls.clear()
    problem.line_search(x, step, costs + 1.0, penalty)
    assert not calls
    # Plain and queued calls share one executable (a second one doubled the
    # memory maps of a test process, which then crashed inside XLA).
    assert kernel._cache_size() == 1


def test_evaluations_are_reused_only_at_the_same_point_weights_and_near_distance():
    """``Problem.cost`` and ``Problem.linearize`` return their last numbers again
    only for the same point, penalty weights (and ``near``): bitwise those of a
    fresh problem's evaluation; a change of any of them evaluates anew."""
    problem, reference, x, step = _chain_1_twins(seed=5, scale=0.1)
    penalty, grown = (1e3, 1e6), (3e3, 3e6)
    bounds = np.full(transcription.LINE_SEARCH_TRIALS, np.inf)
    k, point, total, objective = problem.line_search(x, step, bounds, penalty)
    assert k == 0
    # The accepted trial's evaluation, reused: bitwise a fresh one.
    assert problem.cost(point, penalty) == reference.cost(point, penalty) == (total, objective)
    assert problem.cost(point, grown) == reference.cost(point, grown) != (total, objective)
    assert problem.cost(point, penalty, 0.005) == reference.cost(point, penalty, 0.005)
    moved = point.copy()
    moved[0] = np.nextafter(moved[0], np.inf)
    assert problem.cost(moved, penalty) == reference.cost(moved, penalty)

    first = problem.linearize(point, penalty)
    assert problem.linearize(point, penalty)[1] is first[1]  # reused
    problem.discard_reuse(cost=False)
    fresh = problem.linearize(point, penalty)
    assert fresh[1] is not first[1] and _same_linearization(fresh, first)
    assert _same_linearization(first, reference.linearize(point, penalty))
    other = problem.linearize(point, grown)
    assert _same_linearization(other, reference.linearize(point, grown)) and not _same_linearization(other, first)
    assert _same_linearization(problem.linearize(moved, penalty), reference.linearize(moved, penalty))


def test_shared_robot_geometry_gives_the_same_cost():
    """The cost reads each robot's world geometry from one table per model
    (``SharedTable``); a wrong row would give another robot's or another
    time's geometry. On chain_3 (neighbours' families merged across robots)
    each family's values equal those it computes itself; on wall.yaml (two
    models, two tables) the whole cost equals that of the same problem
    without tables."""
    rng = np.random.default_rng(8)
    problem = dtamp.build_problem(dtamp.load_scene(REPO / "scenes" / "paper" / "chain_3.yaml"))
    x = jnp.asarray(initial_guess(problem) + rng.normal(0.0, 0.2, problem.size))
    merged = [f for f in problem.families if f.shared and len({s.split("/")[0] for s in f.subjects}) > 1]
    assert merged
    # Each table once, as the cost kernel does; every family reads its rows of it.
    tables = {
        table.key: compiled_batch(table.function)(x[table.indices], table.params)
        for fam in problem.families
        for table, _ in fam.shared
    }
    for fam in problem.families:
        if not fam.shared:
            continue
        values = tuple(tables[table.key][rows] for table, rows in fam.shared)
        with_tables = np.asarray(jax.jit(fam.batch_residual)(x[fam.indices], fam.params, values))
        alone = np.asarray(jax.jit(fam.batch_residual)(x[fam.indices], fam.params))
        np.testing.assert_allclose(with_tables, alone, rtol=1e-12, atol=1e-12, err_msg=fam.name)
    problem = dtamp.build_problem(dtamp.load_scene(REPO / "scenes" / "paper" / "wall.yaml"))
    assert len({t.key for f in problem.families for t, _ in f.shared}) == 2
    x = initial_guess(problem) + rng.normal(0.0, 0.2, problem.size)
    unshared = Problem(problem.scene, [dataclasses.replace(f, shared=()) for f in problem.families], problem.context)
    assert problem.cost(x, (1e3, 1e6))[0] == pytest.approx(unshared.cost(x, (1e3, 1e6))[0], rel=1e-12)


def test_broad_phase_keeps_every_violated_row_exact(monkeypatch):
    """The cost's collision values (bounding spheres, then exact distances of the near pairs)
    equal the exact residual on every violated row and are >= 0 on the others.

    Checked with few near pairs (one chunk) and with many (several chunks,
    ``NEAR_FRACTION`` small), on chain_2 (capsules against capsules and
    the block's box) and wall.yaml (the mobile base's box).
    """
    chunks = set()
    default_fraction = collision_terms.NEAR_FRACTION
    for name, fraction in (("chain_2", default_fraction), ("wall", 0.002)):
        monkeypatch.setattr(collision_terms, "NEAR_FRACTION", fraction)
        problem = dtamp.build_problem(dtamp.load_scene(REPO / "scenes" / "paper" / f"{name}.yaml"))
        rng = np.random.default_rng(6)
        x = initial_guess(problem) + rng.normal(0.0, 0.3, problem.size)
        checked = 0
        for fam, (idx, params, _) in zip(problem.families, problem._data, strict=True):
            if fam.batch_residual is None or not fam.name.endswith("collision"):
                continue
            exact = np.asarray(compiled_batch(fam.residual)(jnp.asarray(x)[idx], params))
            culled = np.asarray(jax.jit(fam.batch_residual)(jnp.asarray(x)[idx], params))
            violated = exact < 0
            np.testing.assert_allclose(culled[violated], exact[violated], rtol=1e-12, atol=1e-12, err_msg=fam.name)
            assert np.all(culled[~violated] >= 0), fam.name
            # Rows the broad phase cleared carry their bound, not the distance.
            checked += int(np.sum(culled != exact))
            spec = fam.batch_residual.__self__
            geometry = compiled_batch(spec.geometry)(jnp.asarray(x)[idx], params)
            for kernel, gather in spec.pairs.gathers.items():
                # Families without a hand switch: there every pair near by its bound is computed.
                if kernel in collision_terms._BOUNDS and not spec.switch_weights:
                    bounds = jax.jit(functools.partial(collision_terms.pair_bounds, kernel))
                    bound = bounds(geometry[:, gather], spec.pairs.constants[kernel])
                    near = int(np.sum(np.asarray(bound) <= spec.margin))
                    # More near pairs than one chunk holds: the loop's other chunks ran.
                    chunks.add(near > np.ceil(fraction * bound.size))
        assert checked > 0
        if fraction == default_fraction:
            # The whole cost kernel with the broad phase (the other fraction's
            # kernel would compile for half a minute for the same check).
            cost = problem.cost(x, (1e3, 1e6))[0]
            assert np.isfinite(cost) and cost > 0
    assert True in chunks


def test_hand_pairs_switch_off_while_holding():
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / "chain_2.yaml")
    problem = dtamp.build_problem(scene)
    fam = next(f for f in problem.families if f.name == "object_collision" and f.linearize.__self__.switch_weights == 3)
    spec = fam.linearize.__self__
    local = jnp.asarray(initial_guess(problem)[fam.indices[0]])
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[0], fam.params)
    width = spec.switch_weights
    held = local.at[-width:].set(jnp.array([0.0, 0.6, 0.0]))
    free = local.at[-width:].set(0.0)
    switched = spec.pairs.switched
    assert switched.any() and not switched.all()
    v_held, v_free = np.asarray(fam.residual(held, params)), np.asarray(fam.residual(free, params))
    np.testing.assert_allclose(v_held[switched], 0.0, atol=1e-15)
    np.testing.assert_allclose(v_held[~switched], v_free[~switched])
    assert np.all(v_free[switched] != 0.0)
    # Below a weight of 1/4 the hand's constraint is whole.
    low = local.at[-width:].set(0.2)
    np.testing.assert_allclose(np.asarray(fam.residual(low, params)), v_free)


def test_mobile_base_joints_are_ordinary_joints(tmp_path):
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / "no_wall.yaml")
    kinova = next(r for r in scene.robots if r.name == "kinova")
    assert kinova.model.joint_names[:3] == ("base_x", "base_y", "base_yaw")
    assert kinova.model.joint_types[:3] == ("prismatic", "prismatic", "revolute")
    assert collision_model(kinova.model).box_link == ("platform",)
    kinova.model.write_urdf(tmp_path / "kinova.urdf", kinova.mount.matrix(), "dtamp_ee")
    import yourdfpy

    urdf = yourdfpy.URDF.load(str(tmp_path / "kinova.urdf"), load_meshes=False, build_collision_scene_graph=False)
    assert urdf.joint_map["base_x"].type == "prismatic"
    # Moving the base joint moves the end effector by as much, in the mount frame.
    q = dict(zip(kinova.model.joint_names, kinova.rest, strict=True))
    urdf.update_cfg(q)
    before = urdf.get_transform("dtamp_ee", "world")[:3, 3]
    urdf.update_cfg({**q, "base_x": 0.3})
    after = urdf.get_transform("dtamp_ee", "world")[:3, 3]
    np.testing.assert_allclose(after - before, kinova.mount.rotation @ np.array([0.3, 0.0, 0.0]), atol=1e-9)


def test_check_finds_penetration_when_collisions_are_off(tmp_path):
    """The mesh check can fail: without collision avoidance the block passes through the box."""
    scene = dtamp.load_scene(REPO / "scenes" / "obstacle.yaml")
    scene = scene.replace(collision=dataclasses.replace(scene.collision, enabled=False))
    result = dtamp.solve(scene)
    assert result.report.converged
    result.save(tmp_path)
    worst, failures = check_collisions(tmp_path)
    assert worst > 0.02
    assert any("box" in f.subject and "block" in f.subject for f in failures)
    report = check_result(tmp_path)
    assert not report.ok and report.worst["collision"] == pytest.approx(worst)


def test_chain_4_with_collisions_hands_over_three_times(tmp_path):
    """Four arms, collisions on: three handovers between neighbours, a plan the mesh check passes.

    With every grasp starting at the block's centre this scene stalled at
    2.3 mm (two neighbours' grippers on one end); it ships with
    ``solver.grasp_init: alternate``.
    """
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / "chain_4.yaml")
    assert scene.collision.enabled
    result = dtamp.solve(scene)
    assert result.report.converged, result.report.status
    assert [(h.source, h.target) for h in result.handovers] == [
        ("ur5_1", "ur5_2"),
        ("ur5_2", "ur5_3"),
        ("ur5_3", "ur5_4"),
    ]
    result.save(tmp_path)
    report = check_result(tmp_path)
    assert report.ok, report.describe()


def test_chain_3_with_collisions_passes_the_mesh_check(tmp_path):
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / "chain_3.yaml")
    assert scene.collision.enabled
    result = dtamp.solve(scene)
    assert result.report.converged
    result.save(tmp_path)
    report = check_result(tmp_path)
    assert report.ok, report.describe()
    assert report.worst["collision"] <= 5e-3
    # The check needs only the folder: a copy elsewhere gives the same verdict.
    copy = tmp_path.parent / "copy"
    shutil.copytree(tmp_path, copy)
    assert check_result(copy).ok
