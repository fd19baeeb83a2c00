"""The exported-kernel cache: a second problem of the same structure loads, a different one does not."""

import json

import numpy as np

import dtamp
from dtamp import _kernel_cache
from dtamp import _transcription as transcription

from .conftest import SCENES


def test_exported_kernels_are_reused_and_agree(tmp_path, monkeypatch):
    monkeypatch.setenv("DTAMP_CACHE_DIR", str(tmp_path / "jax"))
    scene = dtamp.load_scene(SCENES / "paper" / "chain_1.yaml")
    first = dtamp.build_problem(scene)
    first.compile()
    stored = sorted(p.name for p in (tmp_path / "jax" / "dtamp-kernels").iterdir())
    # The linearization and the cost (which is also the line search), and the families' row counts.
    key = first._kernel_key()
    assert stored == [f"{key}-cost.bin", f"{key}-linearize.bin", f"{key}-rows.json"]

    second = dtamp.build_problem(scene)
    assert second._kernel_key() == key
    # From disk, not from the kernels this process keeps.
    _kernel_cache.forget_compiled()
    second.compile()
    assert second._linearize is not first._linearize
    assert sorted(p.name for p in (tmp_path / "jax" / "dtamp-kernels").iterdir()) == stored  # loaded, not re-exported
    x = np.random.default_rng(0).normal(0.0, 0.1, first.size)
    a, b = first.linearize(x, (1e3, 1e6)), second.linearize(x, (1e3, 1e6))
    np.testing.assert_allclose(a[0], b[0])
    np.testing.assert_allclose(a[2], b[2])
    assert first.cost(x, (1e3, 1e6)) == second.cost(x, (1e3, 1e6))
    step, bounds = -0.5 * x, np.full(transcription.LINE_SEARCH_TRIALS, np.inf)
    k_a, point_a, *costs_a = first.line_search(x, step, bounds, (1e3, 1e6))
    k_b, point_b, *costs_b = second.line_search(x, step, bounds, (1e3, 1e6))
    assert k_a == k_b == 0 and costs_a == costs_b
    np.testing.assert_array_equal(point_a, point_b)


def test_key_changes_with_baked_constants():
    scene = dtamp.load_scene(SCENES / "paper" / "chain_1.yaml")
    base = dtamp.build_problem(scene)._kernel_key()
    assert dtamp.build_problem(scene.replace(horizon=7.0))._kernel_key() != base  # segment duration is baked in
    moved = dtamp.load_scene(SCENES / "paper" / "chain_2.yaml")
    assert dtamp.build_problem(moved)._kernel_key() != base


def test_user_terms_are_not_cached():
    scene = dtamp.load_scene(SCENES / "paper" / "chain_1.yaml")

    def extra(ctx):
        fam = next(f for f in dtamp.build_problem(scene).families if f.name == "capacity")
        return [
            dtamp.ResidualFamily(
                name="mine",
                kind="objective",
                residual=lambda local, p: local * 1.0,
                indices=fam.indices,
                params=fam.params,
            )
        ]

    assert dtamp.build_problem(scene, [extra])._kernel_key() is None
    assert _kernel_cache.load_or_export(None, {}) is None


def test_objective_weights_are_arguments_not_baked_constants(tmp_path, monkeypatch):
    """A sweep over objective weights reuses one compiled kernel, and the weight still acts."""
    monkeypatch.setenv("DTAMP_CACHE_DIR", str(tmp_path / "jax"))
    base = dtamp.load_scene(SCENES / "paper" / "chain_1.yaml", overrides=["collision.enabled=false"])
    heavier = dtamp.load_scene(
        SCENES / "paper" / "chain_1.yaml",
        overrides=["collision.enabled=false", f"objective.joint_velocity={3.0 * base.objective.joint_velocity}"],
    )
    first, second = dtamp.build_problem(base), dtamp.build_problem(heavier)
    assert second._kernel_key() == first._kernel_key()
    first.compile()
    second.compile()
    stored = [p.name for p in (tmp_path / "jax" / "dtamp-kernels").iterdir()]
    assert sum(name.endswith(".bin") for name in stored) == 2  # one linearize, one cost
    x = np.random.default_rng(1).normal(0.0, 0.2, first.size)
    name = "joint_velocity"
    only = [f for f in first.families if f.name == name]
    assert only, "the scene has a joint-velocity term"
    # Objective parts: the heavier scene's joint-velocity part is three times the base's.
    _, objective_base = first.cost(x, (1e3, 1e6))
    _, objective_heavy = second.cost(x, (1e3, 1e6))
    import jax

    values = [np.asarray(jax.jit(jax.vmap(f.residual))(x[f.indices], f.params)) for f in only]
    part = sum(float(f.weight) * float(np.sum(v**2)) for f, v in zip(only, values, strict=True))
    np.testing.assert_allclose(objective_heavy - objective_base, 2.0 * part, rtol=1e-9)


def test_a_resized_obstacle_gets_its_own_kernels(tmp_path, monkeypatch):
    """Obstacle sizes are baked into the collision kernels: a cached kernel of another size must not load.

    Before the pair constants were part of the family key, the scene with a
    taller box loaded the shipped scene's kernels and measured the block
    against the 0.25 m box: a block inside the 0.35 m box counted as clear.
    """
    import dataclasses

    from dtamp._scene import Pose

    monkeypatch.setenv("DTAMP_CACHE_DIR", str(tmp_path / "jax"))
    shipped = dtamp.load_scene(SCENES / "obstacle.yaml", overrides=["solver.lift_over_obstacles=false"])
    box = shipped.obstacles[0]
    taller = shipped.replace(
        obstacles=(
            dataclasses.replace(
                box, size=box.size + [0.0, 0.0, 0.1], pose=Pose(box.pose.position + [0.0, 0.0, 0.05], box.pose.rotation)
            ),
        )
    )
    first, second = dtamp.build_problem(shipped), dtamp.build_problem(taller)
    assert second._kernel_key() != first._kernel_key()
    first.compile()
    second.compile()
    # The block carried 0.27 m above the floor (its centre at 0.3 m): clear of the 0.25 m box, 8 cm inside the other.
    x = transcription.initial_guess(first)
    x[first.layout.pose[0][:, 2]] = 0.3
    name = "object_environment_collision"
    for problem, expected in ((first, 0.0), (second, 0.08)):
        from_kernel = problem.linearize(x, (1e3, 1e6))[3][name]
        direct = max((d["amount"] for d in problem.violation_details(x) if d["family"] == name), default=0.0)
        np.testing.assert_allclose(from_kernel, direct, atol=1e-9)
        # Within the smoothing of the box-box distance (0.3 mm here).
        np.testing.assert_allclose(from_kernel, expected, atol=1e-3)


def test_key_follows_the_fitted_collision_model(monkeypatch):
    """A robot's capsules are baked into its world geometry: another fit (a URDF's collision
    meshes edited in place, the chain unchanged) must give another key."""
    import dataclasses

    from dtamp.terms import collision as collision_terms

    scene = dtamp.load_scene(SCENES / "obstacle.yaml")
    base = dtamp.build_problem(scene)._kernel_key()
    assert dtamp.build_problem(scene)._kernel_key() == base
    fitted = collision_terms.collision_model

    def reversed_capsules(model):
        # The same capsules with their ends swapped: every bound and pair list stays, only the fit differs.
        cm = fitted(model)
        return dataclasses.replace(cm, capsule_a=cm.capsule_b, capsule_b=cm.capsule_a)

    monkeypatch.setattr(collision_terms, "collision_model", reversed_capsules)
    assert dtamp.build_problem(scene)._kernel_key() != base


def test_fit_cache_key_follows_the_gripper_and_the_collision_meshes(tmp_path, monkeypatch):
    """The fitted collision model is cached on disk: a new end-effector offset (the gripper capsule
    hangs from it) or an edited collision mesh must be fitted again, not read back."""
    import dataclasses

    from dtamp import _collision_model as fit
    from dtamp._robot import get_builtin_model

    monkeypatch.setenv("DTAMP_CACHE_DIR", str(tmp_path / "cache"))
    ur5 = get_builtin_model("ur5")
    text = ur5.urdf_path.read_bytes()
    base = fit._fit_key(ur5, text)
    assert fit._fit_key(ur5, text) == base
    offset = np.array(ur5.ee_offset, dtype=float)
    offset[:3, 3] += offset[:3, :3] @ [0.0, 0.0, 0.05]  # the gripper 5 cm further out
    longer = dataclasses.replace(ur5, ee_offset=offset)
    assert fit._fit_key(longer, text) != base
    gripper = [fit.collision_model(m) for m in (ur5, longer)]
    ends = [cm.capsule_b[cm.capsule_link.index("dtamp_gripper")] for cm in gripper]
    np.testing.assert_allclose(np.linalg.norm(ends[1] - ends[0]), 0.05, atol=1e-9)
    # A collision mesh rewritten in place.
    mesh = tmp_path / "link.stl"
    mesh.write_bytes(b"solid a\nendsolid a\n")
    monkeypatch.setattr(fit, "_collision_meshes", lambda model, text: [mesh])
    before = fit._fit_key(ur5, text)
    mesh.write_bytes(b"solid b, another mesh\nendsolid b\n")
    assert fit._fit_key(ur5, text) != before


def test_row_counts_are_stored_by_key_and_counted_again_when_unusable(tmp_path, monkeypatch):
    """Building a problem traces no residual when its row counts are stored; a bad entry is recounted."""
    monkeypatch.setenv("DTAMP_CACHE_DIR", str(tmp_path / "jax"))
    monkeypatch.setattr(_kernel_cache, "_ROWS", {})
    scene = dtamp.load_scene(SCENES / "paper" / "chain_1.yaml")
    counted = dtamp.build_problem(scene)
    path = tmp_path / "jax" / "dtamp-kernels" / f"{counted._kernel_key()}-rows.json"
    assert path.is_file()
    expected = [counted._rows_per_instance[id(f)] for f in counted.families]
    assert json.loads(path.read_text()) == expected and counted.rows == sum(
        f.instances * n for f, n in zip(counted.families, expected, strict=True)
    )

    traced = []
    original = transcription.Problem._family_rows

    def counting(fam):
        traced.append(fam.name)
        return original(fam)

    monkeypatch.setattr(transcription.Problem, "_family_rows", staticmethod(counting))
    # Another process: nothing in memory, the file read back.
    monkeypatch.setattr(_kernel_cache, "_ROWS", {})
    again = dtamp.build_problem(scene)
    assert traced == [] and again.rows == counted.rows
    # Malformed entries (a count missing, a negative or a non-number) are counted again and rewritten.
    malformed = [json.dumps(expected[:-1]), json.dumps([-1] * len(expected)), json.dumps(["3"] * len(expected))]
    for bad in ["[1, 2", *malformed]:
        path.write_text(bad)
        monkeypatch.setattr(_kernel_cache, "_ROWS", {})
        traced.clear()
        rebuilt = dtamp.build_problem(scene)
        assert len(traced) == len(expected) and rebuilt.rows == counted.rows
        assert json.loads(path.read_text()) == expected


def test_a_problem_of_the_same_structure_reuses_the_compiled_kernels(tmp_path, monkeypatch):
    """Within a process the kernels of a key are compiled (or loaded) once; another cache folder gets its own."""
    monkeypatch.setenv("DTAMP_CACHE_DIR", str(tmp_path / "a"))
    # Without collisions: small kernels, compiled three times from an empty cache here.
    scene = dtamp.load_scene(SCENES / "paper" / "chain_1.yaml", overrides=["collision.enabled=false"])
    first = dtamp.build_problem(scene)
    first.compile()
    second = dtamp.build_problem(scene)
    second.compile()
    assert second._linearize is first._linearize and second._cost is first._cost
    # The reused kernels read the second problem's own buffers: the same numbers at the same point.
    x = np.random.default_rng(2).normal(0.0, 0.1, first.size)
    np.testing.assert_array_equal(first.linearize(x, (1e3, 1e6))[2], second.linearize(x, (1e3, 1e6))[2])
    # A problem of another structure finds none kept (the segment duration is baked in).
    other = dtamp.build_problem(scene.replace(horizon=7.0))
    assert other._kernel_key() != first._kernel_key() and _kernel_cache.compiled(other._kernel_key()) is None
    # Another cache folder: exported there, not taken from memory.
    monkeypatch.setenv("DTAMP_CACHE_DIR", str(tmp_path / "b"))
    third = dtamp.build_problem(scene)
    third.compile()
    assert third._linearize is not first._linearize
    assert sum(p.name.endswith(".bin") for p in (tmp_path / "b" / "dtamp-kernels").iterdir()) == 2
    # Only the last few keys are kept.
    for n in range(_kernel_cache.COMPILED_KEPT + 1):
        _kernel_cache.remember_compiled(f"key-{n}", object())
    assert _kernel_cache.compiled("key-0") is None
    assert _kernel_cache.compiled(f"key-{_kernel_cache.COMPILED_KEPT}") is not None
