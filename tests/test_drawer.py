"""Drawers (V-C): the scene, the handle constraints, the events and the check, without a full solve."""

from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

import dtamp
from dtamp._plan import Event, drawer_events
from dtamp._transcription import initial_guess

from .conftest import SCENES, compiled_batch, finite_differences, instances_of

BASE = yaml.safe_load((SCENES / "paper" / "drawer.yaml").read_text())


@pytest.fixture(scope="module")
def drawer_problem():
    scene = dtamp.load_scene(SCENES / "paper" / "drawer.yaml", overrides=["collision.enabled=false"])
    return dtamp.build_problem(scene)


def test_drawer_is_a_one_joint_robot_with_a_cabinet(drawer_problem):
    scene = drawer_problem.scene
    (drawer,) = scene.drawers
    robot = scene.robots[drawer.robot]
    assert robot.name == "drawer" and robot.model.joint_types == ("prismatic",)
    assert robot.model.lower.tolist() == [0.0] and robot.model.upper.tolist() == [0.3]
    assert drawer.contents == (0,)
    names = {o.name for o in scene.obstacles}
    assert {"drawer_top", "drawer_left", "drawer_right", "drawer_back"} <= names
    assert any(s.name == "drawer_top" and abs(s.height - 0.25) < 1e-9 for s in scene.surfaces)
    # The drawer holds its content at first (V-C: weight initialized to 1), the robot actuates the handle.
    x = initial_guess(drawer_problem)
    layout = drawer_problem.layout
    assert np.all(x[layout.weight[drawer.robot, 0]] == 1.0)
    assert layout.handle_weight.shape == (1, 1, scene.segments)
    # Opening moves the tray and the held block's frame along the cabinet's x (world -y here).
    model, mount = robot.model, robot.mount.matrix()
    closed = model.forward_kinematics(jnp.zeros(1), mount)
    opened = model.forward_kinematics(jnp.array([0.2]), mount)
    np.testing.assert_allclose(np.asarray(opened[:3, 3] - closed[:3, 3]), [0.0, -0.2, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.asarray(closed[:3, 3]), scene.objects[0].start.position, atol=1e-9)


def test_handle_families_match_finite_differences(drawer_problem):
    rng = np.random.default_rng(3)
    x = initial_guess(drawer_problem) + rng.normal(0.0, 0.05, drawer_problem.size)
    names = set()
    for fam in drawer_problem.families:
        if not fam.name.startswith("handle") and fam.name not in ("capacity", "velocity", "position"):
            continue
        names.add(fam.name)
        local, params = instances_of(fam, x, rng.choice(fam.instances, size=min(2, fam.instances), replace=False))
        jac = np.asarray(compiled_batch(jax.jacrev(fam.residual))(local, params))
        np.testing.assert_allclose(jac, finite_differences(fam.residual, local, params)[1], atol=2e-6, rtol=1e-5)
    assert {"handle_position", "handle_velocity", "handle_weight_bounds", "capacity"} <= names


def test_drawer_holds_still_unless_its_handle_is_held(drawer_problem):
    """The handle velocity residual: zero for a still drawer, and for a drawer pulled by a robot at the handle."""
    fam = next(f for f in drawer_problem.families if f.name == "handle_velocity")
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[0], fam.params)
    local = np.zeros(fam.indices.shape[1])
    local[1] = local[3] = 0.1  # drawer travel rate 0.1 m/s at both nodes, no robot holding
    value = np.asarray(fam.residual(jnp.asarray(local), params))
    assert np.abs(value).max() == pytest.approx(0.1)  # the handle moves with nobody pulling it


def test_drawer_events_read_picks_from_drawers_and_openings():
    events = [
        Event("pick", 0.0, "block", robot="drawer"),
        Event("handover", 4.0, "block", source="drawer", target="ur5"),
    ]
    events.append(Event("place", 9.0, "block", robot="ur5"))
    handle = np.array([[[0, 1, 1, 0, 0, 0, 0, 0, 0]]], dtype=float)
    travel = np.array([[0, 0, 0.1, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2]])
    out = drawer_events(events, handle, travel, 9.0, ["ur5"], ["drawer"])
    assert [(e.type, e.t, e.object, e.robot) for e in out] == [
        ("open", 1.0, "drawer", "ur5"),
        ("pick", 4.0, "block", "ur5"),
        ("place", 9.0, "block", "ur5"),
    ]
    assert out[1].source == "drawer" and "out of drawer" in out[1].describe()
    assert out[0].until == 3.0 and out[0].to_dict()["until"] == 3.0 and out[1].to_dict()["from"] == "drawer"


@pytest.mark.parametrize(
    "change,field,reason",
    [
        (lambda d: d["drawers"][0].update(travel=0.5), "drawers[0].travel", "at most 0.9 x the depth"),
        (lambda d: d["drawers"][0]["pose"].update(rpy=[0.3, 0, 0]), "drawers[0].pose", "upright"),
        (
            lambda d: d["objects"][0]["start"].update(rpy=[1.5707963267948966, 0, 0]),
            "objects[0].start",
            "across the drawer",
        ),
        (lambda d: d["drawers"][0].update(color="red"), "drawers[0].color", "unknown key"),
    ],
)
def test_bad_drawers_name_the_field(change, field, reason):
    doc = copy.deepcopy(BASE)
    change(doc)
    with pytest.raises(dtamp.SceneError) as info:
        dtamp.parse_scene(doc, file="drawer.yaml")
    assert info.value.field == field and reason in info.value.reason
