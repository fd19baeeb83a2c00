import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yourdfpy

import dtamp
from dtamp._robot import get_builtin_model
from dtamp._rotations import rpy_to_matrix_np


def _random_q(model, rng):
    lower = np.where(np.isfinite(model.lower), model.lower, -math.pi)
    upper = np.where(np.isfinite(model.upper), model.upper, math.pi)
    return rng.uniform(np.maximum(lower, -3.0), np.minimum(upper, 3.0))


@pytest.mark.parametrize("name", ["ur5", "panda", "kinova"])
def test_forward_kinematics_matches_yourdfpy(name, tmp_path):
    model = get_builtin_model(name)
    mount = np.eye(4)
    mount[:3, :3] = rpy_to_matrix_np(np.array([0.1, -0.2, 0.7]))
    mount[:3, 3] = [0.3, -1.2, 0.5]
    path = tmp_path / f"{name}.urdf"
    model.write_urdf(path, mount, "dtamp_ee")
    reference = yourdfpy.URDF.load(str(path), load_meshes=False, load_collision_meshes=False)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = _random_q(model, rng)
        cfg = {n: v for n, v in zip(model.joint_names, q, strict=True)}
        # Joints outside the chain (fingers) keep their zero position.
        reference.update_cfg(cfg)
        expected = reference.get_transform("dtamp_ee", "world")
        ours = np.asarray(model.forward_kinematics(jnp.asarray(q), jnp.asarray(mount)))
        np.testing.assert_allclose(ours, expected, atol=1e-10)


def test_forward_kinematics_jit_vmap_grad():
    model = get_builtin_model("ur5")
    mount = jnp.eye(4)
    qs = jnp.asarray(np.random.default_rng(1).uniform(-2, 2, size=(8, 6)))
    batched = jax.jit(jax.vmap(lambda q: model.forward_kinematics(q, mount)))(qs)
    assert batched.shape == (8, 4, 4)
    grad = jax.grad(lambda q: model.forward_kinematics(q, mount)[2, 3])(qs[0])
    eps = 1e-6
    fd = [
        (
            model.forward_kinematics(qs[0].at[k].add(eps), mount)[2, 3]
            - model.forward_kinematics(qs[0].at[k].add(-eps), mount)[2, 3]
        )
        / (2 * eps)
        for k in range(6)
    ]
    np.testing.assert_allclose(grad, np.array(fd), atol=1e-7)
    # Shoulder pan does not change the height.
    assert abs(float(grad[0])) < 1e-12


def test_ur5_model_from_example_robot_data():
    model = get_builtin_model("ur5")
    assert model.dof == 6
    assert model.joint_names[0] == "shoulder_pan_joint"
    assert "example-robot-data" in str(model.urdf_path)
    np.testing.assert_allclose(model.upper[2], math.pi, atol=1e-9)  # elbow limit from the URDF


def test_user_urdf_works_like_a_builtin(tmp_path):
    ur5 = get_builtin_model("ur5")
    scene_doc = {
        "horizon": 4.0,
        "nodes": 4,
        "robots": [
            {
                "name": "custom",
                "urdf": str(ur5.urdf_path),
                "flange_link": "wrist_3_link",
                "ee_offset": {"xyz": [0.0, 0.0823 + 0.15, 0.0], "rpy": [-math.pi / 2, 0.0, 0.0]},
                "mount": {"position": [0.0, 0.0, 0.0]},
                "rest": ur5.default_rest.tolist(),
            }
        ],
        "objects": [
            {
                "name": "block",
                "size": [0.06, 0.06, 0.2],
                "start": {"position": [0.4, 0.2, 0.03], "rpy": [math.pi / 2, 0, 0]},
                "goal": {"position": [0.4, -0.2, 0.03], "rpy": [math.pi / 2, 0, 0]},
            }
        ],
    }
    scene = dtamp.parse_scene(scene_doc, file="inline.yaml")
    custom = scene.robots[0].model
    q = jnp.asarray(ur5.default_rest + 0.3)
    np.testing.assert_allclose(
        custom.forward_kinematics(q, jnp.eye(4)), ur5.forward_kinematics(q, jnp.eye(4)), atol=1e-12
    )


def test_malformed_urdf_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'/><joint name='j' type='revolute'>")
    with pytest.raises(dtamp.RobotModelError, match="bad.urdf"):
        dtamp.load_robot_model(bad, flange_link="a")
    good = get_builtin_model("ur5").urdf_path
    with pytest.raises(dtamp.RobotModelError, match="no_such_link"):
        dtamp.load_robot_model(good, flange_link="no_such_link")


def test_parsed_models_are_cached_by_file_contents(tmp_path, monkeypatch):
    """A second load reads the cache; an edited URDF is parsed again, a broken entry too."""
    import dataclasses

    from dtamp._robot import _model_cache_file, _model_cache_key, load_robot_model

    monkeypatch.setenv("DTAMP_CACHE_DIR", str(tmp_path / "cache"))
    source = get_builtin_model("ur5").urdf_path
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(source.read_text())
    first = load_robot_model(urdf, flange_link="tool0")
    entry = _model_cache_file(_model_cache_key(urdf, "tool0", None, None, None, None))
    assert entry is not None and entry.is_file()
    second = load_robot_model(urdf, flange_link="tool0")
    for field in dataclasses.fields(first):
        a, b = getattr(first, field.name), getattr(second, field.name)
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b, err_msg=field.name)
        else:
            assert a == b, field.name
    # Narrow one joint's limits in the file: the cached chain must not be used.
    text = urdf.read_text()
    marker = 'name="shoulder_pan_joint"'
    head, tail = text.split(marker, 1)
    limit_start = tail.index("<limit")
    limit_end = tail.index("/>", limit_start) + 2
    tail = tail[:limit_start] + '<limit effort="1" lower="-1.0" upper="1.0" velocity="1"/>' + tail[limit_end:]
    urdf.write_text(head + marker + tail)
    edited = load_robot_model(urdf, flange_link="tool0")
    assert edited.lower[0] == -1.0 and edited.upper[0] == 1.0
    # A corrupted entry is ignored and parsed again.
    entry = _model_cache_file(_model_cache_key(urdf, "tool0", None, None, None, None))
    assert entry is not None
    entry.write_text("{not json")
    again = load_robot_model(urdf, flange_link="tool0")
    assert again.upper[0] == 1.0
