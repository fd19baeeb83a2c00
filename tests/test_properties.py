"""Property-based tests: the loader only ever raises SceneError; residuals stay finite."""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import dtamp

from .conftest import SCENES

BASE = yaml.safe_load((SCENES / "paper" / "chain_2.yaml").read_text())

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-10, 10),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
)
documents = st.recursive(
    scalars,
    lambda children: st.one_of(
        st.lists(children, max_size=4),
        st.dictionaries(
            st.sampled_from(["name", "robots", "objects", "size", "x", "horizon", "nodes"]), children, max_size=4
        ),
    ),
    max_leaves=20,
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(documents)
def test_random_documents_raise_only_scene_errors(document):
    try:
        dtamp.parse_scene(document, file="random.yaml")
    except dtamp.SceneError as exc:
        assert exc.file == "random.yaml" and exc.reason


def _leaf_paths(node, prefix=()):
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _leaf_paths(value, (*prefix, key))
    elif isinstance(node, list):
        for k, value in enumerate(node):
            yield from _leaf_paths(value, (*prefix, k))
    else:
        yield prefix


LEAVES = list(_leaf_paths(BASE))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.sampled_from(LEAVES),
    scalars | st.lists(scalars, max_size=4) | st.dictionaries(st.text(max_size=5), scalars, max_size=2),
)
def test_random_values_in_a_valid_document_raise_only_scene_errors(path, value):
    doc = copy.deepcopy(BASE)
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    try:
        dtamp.parse_scene(doc, file="mutated.yaml")
    except dtamp.SceneError as exc:
        assert exc.file == "mutated.yaml" and exc.reason


@pytest.fixture(scope="module")
def families():
    scene = dtamp.load_scene(SCENES / "paper" / "chain_2.yaml")
    problem = dtamp.build_problem(scene)
    return [(f, jax.jit(jax.vmap(f.residual)), jax.jit(jax.vmap(jax.jacrev(f.residual)))) for f in problem.families]


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
)
@given(seed=st.integers(0, 2**31 - 1), scale=st.sampled_from([1e-6, 1e-2, 1.0, 10.0, 1e3]))
def test_residuals_and_jacobians_finite_for_finite_inputs(families, seed, scale):
    rng = np.random.default_rng(seed)
    for fam, value_fn, jac_fn in families:
        local = jnp.asarray(rng.normal(0.0, scale, fam.indices.shape))
        params = jax.tree_util.tree_map(jnp.asarray, fam.params)
        values, jacobian = np.asarray(value_fn(local, params)), np.asarray(jac_fn(local, params))
        assert np.all(np.isfinite(values)), fam.name
        assert np.all(np.isfinite(jacobian)), fam.name
