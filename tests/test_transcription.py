import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse

import dtamp
from dtamp._transcription import initial_guess

from .conftest import SCENES, compiled_batch, finite_differences, instances_of

TABLE_I = {1: 305, 2: 436, 3: 567, 4: 698, 5: 829}


@pytest.mark.parametrize("arms", sorted(TABLE_I))
def test_variable_count_reproduces_table_1(arms):
    scene = dtamp.load_scene(SCENES / "paper" / f"chain_{arms}.yaml")
    assert scene.nodes == 10
    problem = dtamp.build_problem(scene)
    assert problem.size == TABLE_I[arms]


def _table_scene(**extra):
    """Two robots, one object resting on a table: every family, table blending included."""
    doc = {
        "horizon": 4.0,
        "nodes": 4,
        "robots": [
            {"name": "a", "model": "ur5", "mount": {"position": [0, 0, 0]}},
            {"name": "b", "model": "panda", "mount": {"position": [1.0, 0, 0], "rpy": [0, 0, 3.14159]}},
        ],
        "objects": [
            {
                "name": "box",
                "size": [0.05, 0.07, 0.2],
                "start": {"position": [0.5, 0.3, 0.435], "rpy": [1.5707963267948966, 0, 0]},
                "goal": {"position": [0.5, -0.3, 0.025], "rpy": [0, 1.5707963267948966, 0]},
            }
        ],
        "surfaces": [
            {"name": "floor", "height": 0.0},
            {"name": "table", "height": 0.4, "center": [0.5, 0.3], "extent": [0.4, 0.3]},
        ],
        "objective": {"object_acceleration": 0.1},
        # Collision families have their own Jacobian tests (test_collision.py);
        # without them the dense reference assembly compiles in seconds.
        "collision": {"enabled": False},
    }
    return dtamp.parse_scene({**doc, **extra}, file="table.yaml")


@pytest.fixture(scope="module")
def table_problem():
    return dtamp.build_problem(_table_scene())


def test_every_family_jacobian_matches_finite_differences(table_problem):
    assert {"position", "velocity", "ee_velocity"} <= _check_family_jacobians(table_problem)


def test_custom_linearizations_with_grasp_orientations():
    """V-D (four grasps per pair): the velocity constraint's linearize takes another path."""
    problem = dtamp.build_problem(_table_scene(grasp_orientations=4))
    assert {"position", "velocity", "ee_velocity"} <= _check_family_jacobians(problem)


def _check_family_jacobians(problem) -> set[str]:
    """Autodiff against central differences for a few instances of every family, and each
    family's own linearize against autodiff; returns the names of the families with one."""
    checked = set()
    rng = np.random.default_rng(0)
    x = initial_guess(problem) + rng.normal(0.0, 0.05, problem.size)
    names = set()
    for fam in problem.families:
        names.add(fam.name)
        local, params = instances_of(fam, x, rng.choice(fam.instances, size=min(3, fam.instances), replace=False))
        jac = np.asarray(compiled_batch(jax.jacrev(fam.residual))(local, params))
        expected, fd = finite_differences(fam.residual, local, params)
        np.testing.assert_allclose(jac, fd, atol=2e-6, rtol=1e-5, err_msg=fam.name)
        if fam.linearize is not None:
            # A family's own linearization (the velocity constraint's
            # per-robot blocks) must agree with autodiff of its residual.
            value, custom = compiled_batch(fam.linearize)(local, params)
            np.testing.assert_allclose(np.asarray(value), expected, atol=1e-12)
            np.testing.assert_allclose(np.asarray(custom), jac, atol=1e-9, rtol=1e-7, err_msg=fam.name)
            checked.add(fam.name)
    expected = {
        "position",
        "velocity",
        "resting",
        "resting_sum",
        "resting_bounds",
        "joint_limits",
        "delta_bounds",
        "weight_bounds",
        "capacity",
        "object_boundary",
        "robot_boundary",
        "joint_velocity",
        "joint_acceleration",
        "ee_velocity",
        "object_acceleration",
    }
    assert expected <= names
    return checked


def test_assembled_gradient_and_gauss_newton_matrix(table_problem):
    """J^T r and J^T J from the scattered blocks equal a dense assembly."""
    problem = table_problem
    rng = np.random.default_rng(1)
    x = initial_guess(problem) + rng.normal(0.0, 0.05, problem.size)
    penalty = (1e2, 1e4)
    cost, grad, hess, _ = problem.linearize(x, penalty)

    # Dense reference: stack scaled residuals of all families and differentiate.
    def all_residuals(xx):
        parts = []
        for fam, (idx, params, _) in zip(problem.families, problem._data, strict=True):
            value = jax.vmap(fam.residual)(xx[idx], params).reshape(-1)
            if fam.kind == "objective":
                parts.append(jnp.sqrt(fam.weight) * value)
            elif fam.kind == "equality":
                parts.append(jnp.sqrt(fam.weight * penalty[0]) * value)
            else:
                parts.append(jnp.sqrt(fam.weight * penalty[1]) * jnp.maximum(0.0, -value) ** 1.5)
        return jnp.concatenate(parts)

    # Compiled: eager forward mode over every variable took minutes in CI.
    r = np.asarray(jax.jit(all_residuals)(jnp.asarray(x)))
    jac = np.asarray(jax.jit(jax.jacfwd(all_residuals))(jnp.asarray(x)))
    assert r.shape[0] == problem.rows
    np.testing.assert_allclose(cost, r @ r, rtol=1e-10)
    np.testing.assert_allclose(grad, jac.T @ r, rtol=1e-8, atol=1e-8)
    dense = scipy.sparse.csc_matrix((hess, problem.hessian_rows, problem.hessian_indptr), shape=(problem.size,) * 2)
    np.testing.assert_allclose(dense.toarray(), np.tril(jac.T @ jac), rtol=1e-8, atol=1e-8)
    # The penalized cost agrees with the residual vector.
    np.testing.assert_allclose(problem.cost(x, penalty)[0], r @ r, rtol=1e-10)


def test_residuals_are_finite_at_random_points(table_problem):
    rng = np.random.default_rng(2)
    for scale in (0.1, 1.0, 10.0):
        x = rng.normal(0.0, scale, table_problem.size)
        cost, grad, hess, _ = table_problem.linearize(x, (1e3, 1e6))
        assert np.isfinite(cost) and np.all(np.isfinite(grad)) and np.all(np.isfinite(hess))


def test_orientation_residual_smooth_through_half_turn(table_problem):
    """The object-boundary residual stays smooth for rotations near pi (no log map)."""
    fam = next(f for f in table_problem.families if f.name == "object_boundary")
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[0], fam.params)
    angles = np.linspace(np.pi - 0.01, np.pi + 0.01, 21)
    values = []
    for angle in angles:
        local = jnp.zeros(12).at[3].set(angle)
        values.append(np.asarray(fam.residual(local, params)))
    values = np.array(values)
    second_difference = np.abs(values[2:] - 2 * values[1:-1] + values[:-2]).max()
    assert second_difference < 1e-4
    jac = jax.jacrev(fam.residual)(jnp.zeros(12).at[3].set(np.pi), params)
    assert np.all(np.isfinite(np.asarray(jac)))


def test_workspace_points_are_forward_kinematics_at_joint_values_within_limits():
    from dtamp._robot import get_builtin_model, random_configurations

    model = get_builtin_model("ur5")
    points = model.workspace_points(count=64, seed=3)
    q = random_configurations(model, 64, seed=3)
    assert np.isfinite(q).all() and (q >= model.lower).all() and (q <= model.upper).all()
    for k in (0, 17, 63):
        _, position = model.forward_kinematics_frame(q[k], np.eye(4), xp=np)
        np.testing.assert_allclose(points[k], position, atol=1e-12)
    # A UR5 reaches less than its summed link lengths, and never its own base axis far below.
    assert np.linalg.norm(points, axis=1).max() < model.reach()


def test_reach_weight_initialization_gives_each_segment_to_the_arms_that_reach_it():
    """``solver.weight_init: reach`` on chain_2: the block starts by ur5_1 and ends by ur5_2."""
    scene = dtamp.load_scene(SCENES / "paper" / "chain_2.yaml", overrides=["solver.weight_init=reach"])
    problem = dtamp.build_problem(scene)
    weights = initial_guess(problem)[problem.layout.weight][:, 0]  # [robot, segment]
    uniform = initial_guess(dtamp.build_problem(dtamp.load_scene(SCENES / "paper" / "chain_2.yaml")))
    assert np.allclose(uniform[problem.layout.weight], 0.5)
    # The block moves in every segment of the linear initialization: it is shared out in full.
    np.testing.assert_allclose(weights.sum(axis=0), 1.0, atol=1e-12)
    assert weights.min() >= 0.0
    # Near the start only the first arm reaches it, near the goal only the second.
    assert weights[0, 0] == 1.0 and weights[1, 0] == 0.0
    assert weights[1, -1] == 1.0 and weights[0, -1] == 0.0
    # In between the share moves from the first arm to the second.
    assert (np.diff(weights[1]) >= -1e-12).all()


def test_reach_weight_initialization_leaves_resting_objects_unheld():
    scene = dtamp.load_scene(SCENES / "paper" / "two_blocks.yaml", overrides=["solver.weight_init=reach"])
    problem = dtamp.build_problem(scene)
    x = initial_guess(problem)
    weights = x[problem.layout.weight][0]  # [object, segment]
    moving = np.linalg.norm(np.diff(x[problem.layout.pose][:, :, :3], axis=1), axis=2) > 1e-9
    assert moving.any() and (~moving).any()
    np.testing.assert_allclose(weights[~moving], 0.0)
    np.testing.assert_allclose(weights[moving], 1.0)  # one robot, one moving block per segment


def test_alternate_grasp_initialization_spreads_neighbours_along_the_block():
    """``solver.grasp_init: alternate``: arms in scene order start at +1/2, -1/2, ... of the offset
    bound on every object; a drawer holds its contents without a grasp offset."""
    from dtamp.terms.grasp import delta_bounds

    scene = dtamp.load_scene(SCENES / "paper" / "chain_4.yaml")
    assert scene.solver.grasp_init == "alternate"
    problem = dtamp.build_problem(scene)
    delta = initial_guess(problem)[problem.layout.delta][:, 0]
    half = delta_bounds(scene.objects[0])[1]
    np.testing.assert_allclose(delta, [0.5 * half, -0.5 * half, 0.5 * half, -0.5 * half])
    centred = dtamp.build_problem(dtamp.load_scene(SCENES / "paper" / "chain_4.yaml", ["solver.grasp_init=center"]))
    assert not initial_guess(centred)[centred.layout.delta].any()
    drawer = dtamp.load_scene(SCENES / "paper" / "drawer.yaml", ["solver.grasp_init=alternate"])
    problem = dtamp.build_problem(drawer)
    delta = initial_guess(problem)[problem.layout.delta]
    (cabinet,) = drawer.drawers
    assert not delta[cabinet.robot].any()
    assert delta[1 - cabinet.robot].min() > 0


@pytest.mark.parametrize("violated_per_instance", [(0, 3, 16, 100), (40, 1, 0, 17)])
def test_violated_row_blocks_sum_exactly_the_violated_rows(violated_per_instance):
    """J^T J over the violated rows, ROW_BLOCK at a time: one block, several, the padded last one, none."""
    from dtamp._transcription import ROW_BLOCK, _violated_row_blocks

    rng = np.random.default_rng(3)
    rows, width = 100, 7  # not a multiple of ROW_BLOCK: the last block is padded
    jac = rng.normal(size=(len(violated_per_instance), rows, width))
    violated = np.zeros((len(violated_per_instance), rows), dtype=bool)
    for i, count in enumerate(violated_per_instance):
        violated[i, rng.choice(rows, size=count, replace=False)] = True
    assert max(violated_per_instance) > ROW_BLOCK  # more than one block
    # The satisfied rows are not zero here: they must be left out, not merely add nothing.
    blocks = jax.jit(_violated_row_blocks)(jnp.asarray(jac), jnp.asarray(violated))
    kept = np.where(violated[:, :, None], jac, 0.0)
    expected = np.einsum("iml,imk->ilk", kept, kept)
    np.testing.assert_allclose(np.asarray(blocks), expected, rtol=1e-13, atol=1e-13)


def test_gauss_newton_matrix_when_instances_gather_in_different_orders():
    """A block entry below the diagonal for one instance and above it for another still lands once.

    The kernels scatter only the block entries on or below the diagonal for
    some run; a user family whose instances gather their variables in
    different orders has entries of both kinds at one block position.
    """
    from dtamp._transcription import Problem, ResidualFamily

    base = dtamp.build_problem(dtamp.load_scene(SCENES / "paper" / "chain_1.yaml"))

    def residual(local, p):
        return jnp.stack([local[0] * local[1] + p, jnp.sin(local[2]) - local[0] ** 2, local[1] * local[2]])

    family = ResidualFamily(
        name="mixed_order",
        kind="objective",
        residual=residual,
        indices=np.array([[0, 5, 9], [9, 5, 0], [3, 11, 7]]),
        params=np.array([0.5, -1.0, 2.0]),
        weight=2.0,
    )
    problem = Problem(base.scene, [family], base.context)
    # Every position of the 3 x 3 block is below the diagonal for some instance.
    assert problem._scatter_keep[0].size == 9
    x = np.random.default_rng(3).normal(size=problem.size)
    _, grad, hess, _ = problem.linearize(x, (1.0, 1.0))

    def stacked(xx):
        return jnp.sqrt(2.0) * jax.vmap(residual)(xx[family.indices], jnp.asarray(family.params)).reshape(-1)

    r = np.asarray(stacked(jnp.asarray(x)))
    jac = np.asarray(jax.jacfwd(stacked)(jnp.asarray(x)))
    np.testing.assert_allclose(grad, jac.T @ r, rtol=1e-12, atol=1e-12)
    dense = scipy.sparse.csc_matrix((hess, problem.hessian_rows, problem.hessian_indptr), shape=(problem.size,) * 2)
    np.testing.assert_allclose(dense.toarray(), np.tril(jac.T @ jac), rtol=1e-12, atol=1e-12)
