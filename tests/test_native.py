"""The native (Numba, XLA FFI) kernels, the default on the CPU, against their JAX reference (``DTAMP_NATIVE=off``)."""

from __future__ import annotations

import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import dtamp
from dtamp import _collision_native, _config
from dtamp._transcription import _accumulate, _active_capacity, _active_set_terms, _family_terms, initial_guess
from dtamp.terms import collision as collision_terms

REPO = Path(__file__).resolve().parents[1]
THRESHOLD = 0.01


def _rotations(rng, count: int) -> np.ndarray:
    return Rotation.random(count, random_state=rng).as_matrix().reshape(count, 9)


def _pairs(kernel: str, rng, instances: int, count: int) -> tuple[np.ndarray, np.ndarray]:
    """[I, P, k] geometry and [P, c] constants of random pairs, many of them in contact."""
    shape = (instances, count)

    def points(k):
        return rng.normal(size=(*shape, k)) * 0.25

    def rotations():
        return _rotations(rng, instances * count).reshape(*shape, 9)

    if kernel == "cc":
        geometry = points(12)
        # Spheres (a == b) and parallel axes among them.
        geometry[:, ::7, 3:6] = geometry[:, ::7, 0:3]
        geometry[:, 1::7, 9:12] = geometry[:, 1::7, 6:9] + (geometry[:, 1::7, 3:6] - geometry[:, 1::7, 0:3])
        radii = rng.uniform(0.01, 0.1, (count, 2))
        # The half lengths are rigid-body constants: here those of the first sample.
        half = 0.5 * np.stack(
            [
                np.linalg.norm(geometry[0, :, 3:6] - geometry[0, :, 0:3], axis=-1),
                np.linalg.norm(geometry[0, :, 9:12] - geometry[0, :, 6:9], axis=-1),
            ],
            axis=1,
        )
        geometry[1:, :, 3:6] = geometry[1:, :, 0:3] + (geometry[0, :, 3:6] - geometry[0, :, 0:3])
        geometry[1:, :, 9:12] = geometry[1:, :, 6:9] + (geometry[0, :, 9:12] - geometry[0, :, 6:9])
        return geometry, np.concatenate([radii, half], axis=1)
    if kernel == "cb":
        geometry = np.concatenate([points(6), rotations(), points(3)], axis=-1)
        return geometry, np.c_[rng.uniform(0.01, 0.1, count), rng.uniform(0.02, 0.3, (count, 3))]
    if kernel == "bb":
        geometry = np.concatenate([rotations(), points(3), rotations(), points(3)], axis=-1)
        return geometry, rng.uniform(0.02, 0.3, (count, 6))
    if kernel == "cf":
        return points(6), np.c_[rng.uniform(0.01, 0.1, count), rng.normal(size=count) * 0.1]
    geometry = np.concatenate([rotations(), points(3)], axis=-1)
    return geometry, np.c_[rng.uniform(0.02, 0.3, (count, 3)), rng.normal(size=count) * 0.1]


def _exact(kernel: str, geometry: np.ndarray, constants: np.ndarray) -> np.ndarray:
    fn = collision_terms._KERNELS[kernel]
    out = jax.jit(jax.vmap(jax.vmap(fn), in_axes=(0, None)))(jnp.asarray(geometry), jnp.asarray(constants))
    return np.asarray(out).reshape(geometry.shape[0], -1)


@pytest.mark.parametrize("kernel", _collision_native.KERNELS)
def test_native_pair_values_equal_the_jax_distances(kernel):
    """Exact where a pair is near; elsewhere a lower bound that clears the threshold; switched pairs ignored."""
    rng = np.random.default_rng(3)
    instances, count = 40, 60
    geometry, constants = _pairs(kernel, rng, instances, count)
    width = geometry.shape[2]
    flat = geometry.reshape(instances, count * width)
    gather = np.arange(count * width).reshape(count, width)
    switched = rng.uniform(size=count) < 0.3
    factor = np.where(rng.uniform(size=instances) < 0.3, 0.0, 1.0)
    _collision_native.ensure_registered()
    native = jax.jit(
        lambda g, f: collision_terms._native_values(kernel, g, gather, jnp.asarray(constants), switched, f, THRESHOLD)
    )
    out = np.asarray(native(jnp.asarray(flat), jnp.asarray(factor)))
    exact = _exact(kernel, geometry, constants)
    assert out.shape == exact.shape
    if kernel in ("cf", "bf"):
        np.testing.assert_allclose(out, exact, rtol=0, atol=1e-14)
        return
    near = exact <= THRESHOLD + 1e-6
    if kernel in ("cb", "bb"):
        # The JAX broad phase: the same bounds, thresholds and ignored (switched-off) pairs.
        ignored = switched[None, :] & (factor[:, None] == 0.0)
        reference = collision_terms._culled_distances(
            kernel, jnp.asarray(geometry), jnp.asarray(constants), THRESHOLD, jnp.asarray(ignored)
        )
        np.testing.assert_allclose(out, reference, rtol=0, atol=1e-13)
        np.testing.assert_array_equal(out[ignored], THRESHOLD)
        near &= ~ignored
    else:
        # Capsule pairs (exact in the JAX path): a lower bound stands in only where it clears the threshold.
        bounded = np.abs(out - exact) > 1e-13
        assert bounded.sum() > 20
        assert np.all(out[bounded] > THRESHOLD + 1e-6)
        assert np.all(out[bounded] <= exact[bounded] + 1e-12)
    # Every pair within the threshold is computed exactly, and there are such pairs.
    assert near.sum() > 20
    np.testing.assert_allclose(out[near], exact[near], rtol=0, atol=1e-13)


def test_native_robot_tables_equal_the_jax_forward_kinematics(monkeypatch):
    """wall.yaml's robots: the Kinova's prismatic base joints and box platform, the Panda's capsules."""
    monkeypatch.setenv("DTAMP_NATIVE", "on")
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / "wall.yaml")
    problem = dtamp.build_problem(scene)
    x = initial_guess(problem) + np.random.default_rng(0).normal(size=problem.size) * 0.3
    tables = {table.key: table for family in problem.families for table, _ in family.shared}
    assert len(tables) == 2
    for table in tables.values():
        assert table.batch_function is not None
        local = jnp.asarray(x)[table.indices]
        params = jax.tree_util.tree_map(jnp.asarray, table.params)
        reference = jax.jit(jax.vmap(table.function))(local, params)
        native = jax.jit(table.batch_function)(local, params)
        np.testing.assert_allclose(native, reference, rtol=0, atol=1e-13)


def test_native_cost_equals_the_jax_cost(monkeypatch):
    """Cost, gradient and Hessian at a point with many pairs in contact, native kernels on and off.

    The linearization differentiates the instances the cost evaluation found
    violated, so equal gradients also mean equal active sets.
    """
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / "wall.yaml")
    penalty = (scene.penalty.equality, scene.penalty.inequality)
    out = []
    for flag in ("on", "off"):
        monkeypatch.setenv("DTAMP_NATIVE", flag)
        problem = dtamp.build_problem(scene)
        x = initial_guess(problem) + np.random.default_rng(1).normal(size=problem.size) * 0.2
        cost = problem.cost(x, penalty)
        total, gradient, hessian, violations = problem.linearize(x, penalty)
        out.append((cost, total, gradient, hessian, violations))
    (native, reference) = out
    np.testing.assert_allclose(native[0], reference[0], rtol=1e-12)
    np.testing.assert_allclose(native[1], reference[1], rtol=1e-12)
    np.testing.assert_allclose(native[2], reference[2], rtol=1e-10, atol=1e-10 * np.abs(reference[2]).max())
    np.testing.assert_allclose(native[3], reference[3], rtol=1e-10, atol=1e-10 * np.abs(reference[3]).max())
    assert native[4] == pytest.approx(reference[4], rel=1e-12)
    assert reference[4]["environment_collision"] > 0


def test_native_kernels_are_the_default_on_the_cpu(monkeypatch):
    cpu = jax.default_backend() == "cpu"
    monkeypatch.setattr(_config, "_WARNED", set())
    for value in (None, "", "auto", " On ", "1"):
        if value is None:
            monkeypatch.delenv("DTAMP_NATIVE", raising=False)
        else:
            monkeypatch.setenv("DTAMP_NATIVE", value)
        assert _config.native_kernels() == cpu
    for value in ("off", "0", "false", "no"):
        monkeypatch.setenv("DTAMP_NATIVE", value)
        assert not _config.native_kernels()
    monkeypatch.setenv("DTAMP_NATIVE", "sometimes")
    with pytest.warns(RuntimeWarning, match="DTAMP_NATIVE='sometimes'"):
        assert _config.native_kernels() == cpu


def test_a_problem_says_which_kernels_it_runs(monkeypatch):
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / "chain_1.yaml")
    monkeypatch.setenv("DTAMP_NATIVE", "off")
    assert dtamp.build_problem(scene).kernels == "jax"
    monkeypatch.delenv("DTAMP_NATIVE")
    assert dtamp.build_problem(scene).kernels == ("native" if jax.default_backend() == "cpu" else "jax")


def test_without_a_numba_cache_the_jax_code_runs(monkeypatch):
    """Numba refuses cached functions where it can write no cache: a warning, and the JAX code."""
    import numba

    if jax.default_backend() != "cpu":
        pytest.skip("the native kernels are CPU-only")

    def refuse(*args, **kwargs):
        raise RuntimeError("cannot cache function '_cache_probe': no locator available")

    monkeypatch.setattr(numba, "njit", refuse)
    monkeypatch.setattr(_config, "_WARNED", set())
    monkeypatch.delenv("DTAMP_NATIVE", raising=False)
    _config._numba_problem.cache_clear()
    try:
        with pytest.warns(RuntimeWarning, match="cannot cache the kernels"):
            assert not _config.native_kernels()
    finally:
        _config._numba_problem.cache_clear()


def test_without_numba_the_jax_code_runs(monkeypatch):
    if jax.default_backend() != "cpu":
        pytest.skip("the native kernels are CPU-only")
    real = _config.importlib.util.find_spec
    monkeypatch.setattr(_config.importlib.util, "find_spec", lambda name: None if name == "numba" else real(name))
    monkeypatch.setattr(_config, "_WARNED", set())
    _config._numba_problem.cache_clear()
    try:
        # By default silently; asked for, with a warning.
        monkeypatch.delenv("DTAMP_NATIVE", raising=False)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert not _config.native_kernels()
        monkeypatch.setenv("DTAMP_NATIVE", "on")
        with pytest.warns(RuntimeWarning, match="Numba not installed"):
            assert not _config.native_kernels()
    finally:
        _config._numba_problem.cache_clear()


def test_first_compilation_is_announced_once(monkeypatch, tmp_path, capsys):
    """The command line says when the native kernels are about to be compiled, until they have been."""
    from dtamp import cli

    monkeypatch.setenv("DTAMP_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("DTAMP_NATIVE", raising=False)
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / "wall.yaml")
    assert scene.collision.enabled
    assert not _config.native_compiled("blocks") and not _config.native_compiled("collisions")
    cli._announce_native_compilation(scene)
    assert ("compiling the native kernels" in capsys.readouterr().err) == _config.native_kernels()
    _config.record_native_compiled("blocks")
    _config.record_native_compiled("kinematics")
    assert _config.native_compiled("blocks") and not _config.native_compiled("collisions")
    cli._announce_native_compilation(scene)
    assert ("compiling the native kernels" in capsys.readouterr().err) == _config.native_kernels()
    _config.record_native_compiled("collisions")
    cli._announce_native_compilation(scene)
    assert "compiling the native kernels" not in capsys.readouterr().err
    # Numba's cache elsewhere: compiled again.
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "numba"))
    assert not _config.native_compiled("blocks")
    # Nothing is recorded without dtamp's cache, and nothing announced.
    monkeypatch.setenv("DTAMP_CACHE_DIR", "off")
    assert _config.native_compiled("collisions")
    cli._announce_native_compilation(scene)
    assert "compiling the native kernels" not in capsys.readouterr().err


def _jax_pair_gradients(kernel: str, geometry: np.ndarray, constants: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Values [N] and gradients [N, k] of one kernel's pairs as the JAX linearization computes them."""
    if kernel == "cc":
        value, grad = collision_terms._cc_gradient(jnp.asarray(geometry).T, jnp.asarray(constants).T)
        return np.asarray(value)[:, 0], np.asarray(grad)[:, 0]
    fn = collision_terms._KERNELS[kernel]
    differentiate = collision_terms._PAIR_GRADIENT_MODE.get(kernel, jax.jacrev)
    grad = jax.jit(jax.vmap(differentiate(lambda v, c: jnp.atleast_1d(fn(v, c)))))(geometry, constants)
    return np.asarray(jax.vmap(fn)(geometry, constants)).reshape(-1), np.asarray(grad)[:, 0]


def _rigid_tangents(geometry: np.ndarray) -> np.ndarray:
    """[N, 24, 12] derivatives of two boxes' (R1, c1, R2, c2) along rotations [w]_x R and translations of each."""
    out = np.zeros((geometry.shape[0], 24, 12))
    for box, base in ((0, 0), (1, 12)):
        rotation = geometry[:, base : base + 9].reshape(-1, 3, 3)
        for axis in range(3):
            skew = np.cross(np.eye(3)[axis], np.eye(3))  # rows: e_axis x e_i, so skew.T = [e_axis]_x
            out[:, base : base + 9, 6 * box + axis] = (skew.T @ rotation).reshape(-1, 9)
            out[:, base + 9 + axis, 6 * box + 3 + axis] = 1.0
    return out


@pytest.mark.parametrize("kernel", ["cc", "cb", "bb", "bf"])
def test_native_pair_gradients_equal_the_jax_gradients(kernel):
    """The closed-form gradients of the native linearization, near contact and in penetration.

    (Capsule-floor rows are a coordinate of the geometry: the family test covers them.)
    """
    from dtamp import _collision_native_jacobian as native

    rng = np.random.default_rng(5)
    geometry, constants = _pairs(kernel, rng, 1, 400)
    geometry = geometry[0]
    if kernel == "cc":
        constants = constants[:, :2]
    values, reference = _jax_pair_gradients(kernel, geometry, constants)
    if kernel == "bb":
        # A face axis is orthogonal to its box's other axes, a cross axis to both of
        # its edges: |axis . column| sits on its kink, where the gradient over raw
        # matrix entries depends on rounding. Rigid motions keep these products at
        # zero, so compare derivatives along them (the only ones the chain reads).
        reference = np.einsum("pk,pkd->pd", reference, _rigid_tangents(geometry))
    gradient_of = {
        "cc": native._cc_gradient,
        "cb": native._cb_gradient,
        "bb": native._bb_gradient,
        "bf": native._bf_gradient,
    }[kernel]
    out = np.empty(24)
    checked = 0
    for v, c, value, grad in zip(geometry, constants, values, reference, strict=True):
        got = gradient_of(np.ascontiguousarray(v), np.ascontiguousarray(c), out)
        assert got == pytest.approx(value, abs=1e-13)
        if value < THRESHOLD:
            got_grad = out[: geometry.shape[1]]
            if kernel == "bb":
                got_grad = got_grad @ _rigid_tangents(v[None])[0]
            np.testing.assert_allclose(got_grad, grad, rtol=0, atol=1e-10)
            checked += 1
    # Pairs in penetration and near contact, not only far ones.
    assert checked > 40
    assert (values < -0.01).sum() > 10


@pytest.mark.parametrize("kernel", ["bb", "bf"])
def test_native_box_gradients_on_their_kinks(kernel):
    """Boxes axis-aligned with each other or lying flat: the JAX path's one-sided derivative of |x| at 0.

    There ``|axis . column|`` (box-box) and ``|R^T n|`` (box-floor) are exactly
    0, where JAX differentiates ``|x|`` as 1 and ``sign(0)`` would give 0; a
    block resting on a table, or a platform square to a wall, sits there.
    """
    from dtamp import _collision_native_jacobian as native

    rng = np.random.default_rng(11)
    count = 60
    # Signed permutation matrices: rotations by multiples of 90 degrees.
    turns = []
    for _ in range(count):
        matrix = np.eye(3)[rng.permutation(3)] * rng.choice([-1.0, 1.0], 3)
        turns.append(matrix * np.linalg.det(matrix))
    turns = np.array(turns).reshape(count, 9)
    if kernel == "bb":
        half = rng.uniform(0.02, 0.3, (count, 6))
        # Centres about touching, apart along one axis: penetrating and separate.
        offset = np.zeros((count, 3))
        offset[np.arange(count), rng.integers(0, 3, count)] = rng.uniform(-0.6, 0.6, count)
        centre = rng.normal(size=(count, 3)) * 0.2
        geometry = np.concatenate([np.tile(np.eye(3).reshape(9), (count, 1)), centre, turns, centre + offset], axis=1)
        constants = half
    else:
        half = rng.uniform(0.02, 0.3, (count, 3))
        geometry = np.concatenate(
            [turns, rng.normal(size=(count, 2)) * 0.2, rng.uniform(-0.3, 0.3, (count, 1))], axis=1
        )
        constants = np.c_[half, np.zeros(count)]
    values, reference = _jax_pair_gradients(kernel, geometry, constants)
    gradient_of = native._bb_gradient if kernel == "bb" else native._bf_gradient
    out = np.empty(24)
    for v, c, value, grad in zip(geometry, constants, values, reference, strict=True):
        got = gradient_of(np.ascontiguousarray(v), np.ascontiguousarray(c), out)
        assert got == pytest.approx(value, abs=1e-13)
        np.testing.assert_allclose(out[: geometry.shape[1]], grad, rtol=0, atol=1e-10)
    assert (values < 0).sum() > 5 and (values > 0).sum() > 5


def test_native_object_geometry_jacobian_equals_autodiff():
    """Rodrigues' formula and its derivative, on both sides of the small-angle branch."""
    from dtamp import _collision_native_jacobian as native
    from dtamp._rotations import rotvec_to_matrix

    def geometry(pose):
        return jnp.concatenate([rotvec_to_matrix(pose[3:]).reshape(-1), pose[:3]])

    rng = np.random.default_rng(2)
    poses = rng.normal(size=(30, 6))
    poses[:10, 3:] *= 1e-5  # below dtamp._rotations' small angle
    for pose in poses:
        out, jac = np.empty(12), np.empty((12, 6))
        native._object_geometry(pose, out, 0, jac)
        np.testing.assert_allclose(out, geometry(jnp.asarray(pose)), rtol=0, atol=1e-14)
        np.testing.assert_allclose(jac, jax.jacfwd(geometry)(jnp.asarray(pose)), rtol=0, atol=1e-12)


def _accumulations(problem, k, penalty, grad0, hess0):
    """Family ``k``'s active-set linearization, (x, violated instances) -> (cost, grad, hess, worst): JAX, native."""
    family, keep, run = problem.families[k], problem._scatter_keep[k], problem._runs[k]
    # Device arrays, as the kernels read them.
    idx, params, weight = jax.tree_util.tree_map(jnp.asarray, problem._data[k])
    target = jnp.asarray(problem._scatter[k][1])

    def reference(x, violated):
        return _active_set_terms(
            family.residual, "inequality", weight, jax.vmap(family.linearize), _active_capacity(family), run, violated,
            x, penalty, idx, params, grad0, hess0, target, keep,
        )  # fmt: skip

    def native(x, violated):
        scale = jnp.sqrt(weight * penalty[1])
        return family.batch_accumulate(x, idx, params, violated, scale, grad0, hess0, target, keep, run)

    return jax.jit(reference), jax.jit(native)


def test_native_linearization_equals_the_jax_linearization(monkeypatch):
    """Every wall.yaml collision family's active-set linearization, at points with many rows violated.

    The native call (``batch_accumulate``) against the JAX path
    (``_active_set_terms`` over ``linearize``): the cubic penalty's cost,
    ``J^T r``, ``J^T J`` and the largest violation, added to a gradient and
    ``J^T J`` that are not zero. The rows violated there cover every kernel
    but box-floor (no robot box of wall.yaml is paired with the floor: the
    Kinova's platform stands on it) and the hand's switched rows between 0
    and 1, whose Jacobian includes the switch's derivative.
    """
    monkeypatch.setenv("DTAMP_NATIVE", "on")
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / "wall.yaml")
    problem = dtamp.build_problem(scene)
    rng = np.random.default_rng(0)
    start = initial_guess(problem)
    points = [start + scale * rng.normal(size=start.shape) for scale in (0.3, 0.6, 1.0)]
    # Weights between 1/4 and 1/2, where the hand's switch is between 0 and 1.
    points.append(np.where(rng.uniform(size=start.shape) < 0.5, 0.4, points[0]))
    penalty = jnp.array([1e3, 1e6])
    grad0 = jnp.asarray(rng.normal(size=problem.size))
    hess0 = jnp.asarray(rng.normal(size=problem.hessian_nnz + 1))
    covered: dict[int, int] = {}
    switched_rows = instances = 0
    active = [k for k, f in enumerate(problem.families) if f.active_fraction]
    assert active and all(problem.families[k].batch_accumulate is not None for k in active)
    for k in active:
        family, (idx, params, _) = problem.families[k], problem._data[k]
        spec = family.linearize.__self__  # type: ignore[union-attr]
        *_, pairs, _ = spec.native_linearization_inputs()
        kernel_of_row = np.zeros(spec.pairs.switched.shape[0], dtype=int)  # a flag per row
        for kernel, row in pairs[:, :2]:
            kernel_of_row[row : row + (2 if kernel == 3 else 1)] = kernel

        reference, native = _accumulations(problem, k, penalty, grad0, hess0)
        values = jax.jit(jax.vmap(family.linearize))
        for x in points:
            x = jnp.asarray(x)
            value = np.asarray(values(x[idx], params)[0])
            violated = jnp.asarray(np.any(value < 0, axis=1))
            (cost, grad, hess, worst), (got_cost, got_grad, got_hess, got_worst) = (
                jax.tree_util.tree_map(np.asarray, f(x, violated)) for f in (reference, native)
            )
            np.testing.assert_allclose(got_cost, cost, rtol=1e-12)
            np.testing.assert_allclose(got_worst, worst, rtol=1e-12)
            # Where an instance is violated, the family adds to the gradient.
            assert (np.max(np.abs(grad - grad0)) > 1.0) == bool(cost > 0.0)
            instances += int(np.sum(violated))
            np.testing.assert_allclose(got_grad, grad, rtol=0, atol=1e-9 * np.max(np.abs(grad)))
            np.testing.assert_allclose(got_hess, hess, rtol=0, atol=1e-9 * np.max(np.abs(hess)))
            rows_violated = value < 0
            for kernel in np.unique(kernel_of_row):
                covered[kernel] = covered.get(kernel, 0) + int(rows_violated[:, kernel_of_row == kernel].sum())
            if spec.switch_weights:
                switched = rows_violated[:, spec.pairs.switched]
                switched_rows += int(switched.sum())
    assert all(covered.get(k, 0) > 0 for k in range(4)), covered
    assert switched_rows > 0
    assert instances > 400


def test_native_rotation_rates_equal_autodiff():
    """Rodrigues' rotation, its derivatives, its rate and the rate's derivatives (the velocity
    constraint's object term), through zero, the series' range and past its end at |r| = 1."""
    from dtamp import _kinematic_native
    from dtamp._rotations import rotvec_to_matrix

    def rate(r, rd):
        return jax.jvp(rotvec_to_matrix, (r,), (rd,))[1]

    rng = np.random.default_rng(4)
    directions = rng.normal(size=(24, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    lengths = np.array([0.0, 1e-6, 1e-3, 0.3, 0.999, 1.0, 1.001, 2.5] * 3)
    checked = 0
    for r, rd in zip(directions * lengths[:, None], rng.normal(size=(24, 3)), strict=True):
        rot, d_rot, rot_rate, d_rot_rate = np.empty((3, 3)), np.empty((3, 3, 3)), np.empty((3, 3)), np.empty((3, 3, 3))
        _kinematic_native.rotation_and_rates(r, rd, np.empty(6), rot, d_rot, rot_rate, d_rot_rate, 2)
        r_j, rd_j = jnp.asarray(r), jnp.asarray(rd)
        np.testing.assert_allclose(rot, rotvec_to_matrix(r_j), rtol=0, atol=1e-14)
        np.testing.assert_allclose(d_rot, np.moveaxis(jax.jacfwd(rotvec_to_matrix)(r_j), 2, 0), rtol=0, atol=1e-12)
        np.testing.assert_allclose(rot_rate, rate(r_j, rd_j), rtol=0, atol=1e-12)
        expected = np.moveaxis(jax.jacfwd(rate)(r_j, rd_j), 2, 0)
        # JAX's small-angle branch (|r|^2 < 1e-8) drops the second-order terms the series keeps,
        # and just above it its closed forms cancel (about 3e-11 at |r| = 1e-3).
        tolerance = 1e-7 if np.dot(r, r) < 1e-8 else 1e-10 if np.dot(r, r) < 1e-4 else 1e-12
        np.testing.assert_allclose(d_rot_rate, expected, rtol=0, atol=tolerance * max(1.0, np.abs(expected).max()))
        checked += 1
    assert checked == 24


@pytest.mark.parametrize("name", ["wall", "reorient", "chain_3", "drawer"])
def test_native_kinematic_families_equal_the_jax_code(monkeypatch, name):
    """The position and velocity constraints' and the end-effector velocity's values and Jacobians,
    native against ``vmap`` of their JAX code.

    wall.yaml has two robot groups and the Kinova's prismatic base joints,
    reorient.yaml grasp orientations (the gammas), chain_3 three robots of
    one group, drawer.yaml a drawer handle; at the initial guess (objects at
    rest: zero rotation vectors) and at points far from it (rotation vectors
    on both sides of the series' range).
    """
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / f"{name}.yaml")
    monkeypatch.setenv("DTAMP_NATIVE", "on")
    native = dtamp.build_problem(scene)
    monkeypatch.setenv("DTAMP_NATIVE", "off")
    reference = dtamp.build_problem(scene)
    start = initial_guess(reference)
    rng = np.random.default_rng(5)
    compared = set()
    for scale in (0.0, 0.3, 2.0):
        x = jnp.asarray(start + scale * rng.normal(size=start.shape))
        for got, want in zip(native.families, reference.families, strict=True):
            if want.name not in ("position", "velocity", "ee_velocity"):
                continue
            assert got.batch_linearize is not None and got.batch_residual is not None
            local, params = x[got.indices], jax.tree_util.tree_map(jnp.asarray, got.params)
            value, jacobian = jax.jit(got.batch_linearize)(local, params)
            expected_value, expected_jacobian = jax.jit(jax.vmap(want.linearize))(local, params)
            size = max(1.0, float(np.abs(expected_jacobian).max()))
            np.testing.assert_allclose(value, expected_value, rtol=0, atol=1e-13 * size)
            np.testing.assert_allclose(jacobian, expected_jacobian, rtol=0, atol=1e-13 * size)
            residual = jax.jit(got.batch_residual)(local, params)
            np.testing.assert_allclose(residual, jax.vmap(want.residual)(local, params), rtol=0, atol=1e-13 * size)
            compared.add((want.name, value.shape[1]))
    assert {family for family, _ in compared} == {"position", "velocity", "ee_velocity"}
    if name == "reorient":
        assert any(family == "position" and rows > 9 for family, rows in compared)


def test_native_block_sums_equal_the_jax_sums(monkeypatch):
    """Every wall.yaml family outside the active set: its blocks' J^T r and J^T J, native against XLA.

    At points where the joint limits and bounds are violated in some runs
    and satisfied in others, so the native loop's sparse rows (a limit reads
    four of a block's tens of variables), its dense rows and its runs with
    no nonzero row are all taken; added to a gradient and ``J^T J`` that are
    not zero.
    """
    from dtamp import _block_native

    monkeypatch.setenv("DTAMP_NATIVE", "on")
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / "wall.yaml")
    problem = dtamp.build_problem(scene)
    rng = np.random.default_rng(3)
    start = initial_guess(problem)
    penalty = jnp.array([1e3, 1e6])
    grad0 = jnp.asarray(rng.normal(size=problem.size))
    hess0 = jnp.asarray(rng.normal(size=problem.hessian_nnz + 1))
    rows = {"sparse": 0, "dense": 0}
    empty_runs = families = 0
    for k, family in enumerate(problem.families):
        residual, kind, mode, capacity, *_ = problem._spec[k]
        if capacity:
            continue
        families += 1
        idx, params, weight = jax.tree_util.tree_map(jnp.asarray, problem._data[k])
        run_idx, target = (jnp.asarray(a) for a in problem._scatter[k])
        keep = problem._scatter_keep[k]
        entries = _block_native.lower_entries(keep, family.indices.shape[1])

        @jax.jit
        def both(
            x, idx=idx, params=params, weight=weight, run_idx=run_idx, target=target, keep=keep, k=k, entries=entries
        ):
            residual, kind, mode = problem._spec[k][:3]
            terms = _family_terms(residual, kind, weight, mode, x, penalty, idx, params)
            reference = _accumulate(terms, grad0, hess0, run_idx, target, keep)
            native = _accumulate(terms, grad0, hess0, run_idx, target, keep, native_entries=entries)
            return reference, native, terms[2]

        for scale in (0.3, 1.0):
            x = jnp.asarray(start + scale * rng.normal(size=start.shape))
            (cost, grad, hess), (got_cost, got_grad, got_hess), jacobian = jax.tree_util.tree_map(np.asarray, both(x))
            np.testing.assert_allclose(got_cost, cost, rtol=1e-12)
            np.testing.assert_allclose(got_grad, grad, rtol=0, atol=1e-12 * np.max(np.abs(grad)))
            np.testing.assert_allclose(got_hess, hess, rtol=0, atol=1e-12 * np.max(np.abs(hess)))
            block = jacobian.reshape(run_idx.shape[0], -1, family.indices.shape[1])
            nonzero = np.count_nonzero(block, axis=2)
            rows["sparse"] += int(np.sum((nonzero > 0) & (4 * nonzero <= block.shape[2])))
            rows["dense"] += int(np.sum(4 * nonzero > block.shape[2]))
            empty_runs += int(np.sum(~nonzero.any(axis=1)))
    assert families > 10
    assert rows["sparse"] > 0 and rows["dense"] > 0 and empty_runs > 0, (rows, empty_runs)


@pytest.mark.parametrize("flag", ["on", "off"])
def test_both_codes_find_the_wall_plan(monkeypatch, tmp_path, flag):
    """V-A with the native kernels (the default on the CPU) and with the JAX code (every other
    backend): the UR5 hands the block to the Kinova, and the check passes."""
    from dtamp.check import check_result

    monkeypatch.setenv("DTAMP_NATIVE", flag)
    scene = dtamp.load_scene(REPO / "scenes" / "paper" / "wall.yaml")
    problem = dtamp.build_problem(scene)
    native = flag == "on" and jax.default_backend() == "cpu"
    assert problem.kernels == ("native" if native else "jax")
    accumulated = [f.batch_accumulate is not None for f in problem.families if f.active_fraction]
    assert accumulated and all(a == native for a in accumulated)
    kinematic = [f.batch_linearize is not None for f in problem.families if f.name in ("position", "velocity")]
    assert len(kinematic) == 3 and all(g == native for g in kinematic)
    result = dtamp.solve(scene, problem=problem)
    assert result.report.kernels == problem.kernels
    assert result.converged
    kinds = [(e.type, e.robot or e.source, e.target) for e in result.events]
    assert kinds[0][:2] == ("pick", "ur5")
    assert [(e.source, e.target) for e in result.events if e.type == "handover"] == [("ur5", "kinova")]
    assert kinds[-1][:2] == ("place", "kinova")
    result.save(tmp_path)
    report = check_result(tmp_path)
    assert report.ok, report.describe()
    assert report.worst["collision"] <= 5e-3


def test_native_capsule_pairs_sharing_capsules():
    """Pairs among a few capsules (a robot's links): midpoints once per capsule, the values as if per pair."""
    rng = np.random.default_rng(7)
    instances, capsules = 50, 7
    ends = rng.normal(size=(instances, capsules, 2, 3)) * 0.3
    # Rigid capsules: the same axis length at every instance.
    ends[:, :, 1] = ends[:, :, 0] + (ends[0, :, 1] - ends[0, :, 0])
    radii = rng.uniform(0.02, 0.08, capsules)
    half = 0.5 * np.linalg.norm(ends[0, :, 1] - ends[0, :, 0], axis=-1)
    # The layout of a source: every a, then every b.
    flat = np.concatenate([ends[:, :, 0].reshape(instances, -1), ends[:, :, 1].reshape(instances, -1)], axis=1)
    pairs = [(i, j) for i in range(capsules) for j in range(i + 1, capsules)]
    gather = np.array(
        [
            [
                *(3 * i + np.arange(3)),
                *(3 * (capsules + i) + np.arange(3)),
                *(3 * j + np.arange(3)),
                *(3 * (capsules + j) + np.arange(3)),
            ]
            for i, j in pairs
        ]  # fmt: skip
    )
    constants = np.array([[radii[i], radii[j], half[i], half[j]] for i, j in pairs])
    _collision_native.ensure_registered()
    out = np.asarray(
        jax.jit(
            lambda g: collision_terms._native_values(
                "cc", g, gather, jnp.asarray(constants), np.zeros(len(pairs), bool), None, THRESHOLD
            )
        )(jnp.asarray(flat))
    )
    exact = _exact("cc", flat[:, gather], constants)
    near = exact <= THRESHOLD + 1e-6
    assert near.sum() > 10 and (~near).sum() > 100
    np.testing.assert_allclose(out[near], exact[near], rtol=0, atol=1e-13)
    bounded = np.abs(out - exact) > 1e-13
    assert bounded.sum() > 100
    assert np.all(out[bounded] > THRESHOLD + 1e-6) and np.all(out[bounded] <= exact[bounded] + 1e-12)
