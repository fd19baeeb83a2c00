"""Collision avoidance (section IV-C): C_collision >= 0 with the cubic penalty.

The constraint is sampled at ``collision.samples_per_segment`` equally spaced
points of every segment (11, both ends included, as in IV-F). One family per
kind of pair, each instance one sample time, each row one pair of
primitives, so the work grows linearly with pairs x samples:

* ``self_collision``: non-adjacent bodies of one robot (pairs chosen in
  :mod:`dtamp._collision_model`);
* ``environment_collision``: robot primitives against obstacles and the floor;
* ``robot_collision``: primitives of two different robots;
* ``object_collision``: robot primitives against an object's box. The
  primitives on a robot's last body (the hand, which must touch what it
  grasps) are switched off smoothly by the association weights: their rows
  are ``(1 - omega) (d - margin)`` with ``omega = 1 - prod(1 - w)`` over the
  segment's weight and its neighbours', so the hand may close on an object
  during the segment before a pick, while it holds it, and the segment after
  a place. Every other link keeps clear of every object at all times.
* ``object_environment_collision`` and ``object_object_collision``: object
  boxes against obstacles, the floor and each other (``object_margin``,
  default 0: objects may touch, not penetrate).

Pairs that can never come close are pruned when the problem is built: a
primitive can be no farther from its robot's root than the chain's reach to
its body plus its own extent (:meth:`CollisionModel.bound`), and
robot-floor pairs closer than the margin in 95% of random configurations
(a base standing on the floor) are structural and dropped.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dtamp._collision import (
    box_box_distance,
    box_halfspace_distance,
    capsule_box_distance,
    capsule_capsule_distance,
    capsule_halfspace_distance,
)
from dtamp._collision_model import (
    CollisionModel,
    _random_configurations,
    collision_model,
    point_box_distance_np,
)
from dtamp._robot import RobotModel
from dtamp._transcription import ResidualFamily, TranscriptionContext, register_term
from dtamp.terms._common import object_frame, spline_point

Prim = tuple[str, int]


def robot_geometry(model: RobotModel, cm: CollisionModel, q: jax.Array, mount: jax.Array) -> dict[str, jax.Array]:
    """World capsules and boxes of a robot at configuration ``q``."""
    frames = model.body_frames(q, mount)
    rot = jnp.stack([r for r, _ in frames])
    pos = jnp.stack([p for _, p in frames])
    cb, bb = cm.capsule_body, cm.box_body
    return {
        "a": jnp.einsum("kij,kj->ki", rot[cb], cm.capsule_a) + pos[cb],
        "b": jnp.einsum("kij,kj->ki", rot[cb], cm.capsule_b) + pos[cb],
        "r": jnp.asarray(cm.capsule_radius),
        "R": rot[bb] @ cm.box_rotation,
        "p": jnp.einsum("kij,kj->ki", rot[bb], cm.box_center) + pos[bb],
        "h": jnp.asarray(cm.box_half),
    }


def box_geometry(rotation: jax.Array, center: jax.Array, half: Any) -> dict[str, jax.Array]:
    """Geometry of one box (an object or an obstacle)."""
    empty = jnp.zeros((0, 3))
    return {"a": empty, "b": empty, "r": jnp.zeros(0), "R": rotation[None], "p": center[None], "h": jnp.asarray(half)[None]}


def pair_distances(g1: dict, g2: dict, pairs: tuple[tuple[Prim, Prim], ...]) -> jax.Array:
    """Signed distances of the given primitive pairs, one per pair, in order."""
    by_kind: dict[tuple[str, str], list[int]] = {}
    for n, (p1, p2) in enumerate(pairs):
        by_kind.setdefault((p1[0], p2[0]), []).append(n)
    values, order = [], []
    for (k1, k2), rows in by_kind.items():
        i = np.array([pairs[n][0][1] for n in rows])
        j = np.array([pairs[n][1][1] for n in rows])
        if k1 == "capsule" and k2 == "capsule":
            d = jax.vmap(capsule_capsule_distance)(g1["a"][i], g1["b"][i], g1["r"][i], g2["a"][j], g2["b"][j], g2["r"][j])
        elif k1 == "capsule":
            d = jax.vmap(capsule_box_distance)(g1["a"][i], g1["b"][i], g1["r"][i], g2["R"][j], g2["p"][j], g2["h"][j])
        elif k2 == "capsule":
            d = jax.vmap(capsule_box_distance)(g2["a"][j], g2["b"][j], g2["r"][j], g1["R"][i], g1["p"][i], g1["h"][i])
        else:
            d = jax.vmap(box_box_distance)(g1["R"][i], g1["p"][i], g1["h"][i], g2["R"][j], g2["p"][j], g2["h"][j])
        values.append(d)
        order.extend(rows)
    stacked = jnp.concatenate(values)
    return stacked[np.argsort(np.array(order))]


def floor_distances(g: dict, prims: tuple[Prim, ...], height: float) -> jax.Array:
    """Signed distances of primitives above the plane z = height (capsules give two rows)."""
    up = jnp.array([0.0, 0.0, 1.0])
    rows = []
    for kind, k in prims:
        if kind == "capsule":
            rows.append(capsule_halfspace_distance(g["a"][k], g["b"][k], g["r"][k], up, height))
        else:
            rows.append(box_halfspace_distance(g["R"][k], g["p"][k], g["h"][k], up, height)[None])
    return jnp.concatenate(rows)


def _model_key(model: RobotModel) -> tuple:
    return (model.signature(), str(model.urdf_path), model.gripper_capsule)


@register_term("collision")
def build(ctx: TranscriptionContext) -> list[ResidualFamily]:
    """All collision families of a scene (none when ``collision.enabled`` is false)."""
    scene = ctx.scene
    settings = scene.collision
    if not settings.enabled:
        return []
    samples = np.linspace(0.0, 1.0, settings.samples_per_segment)
    models = [collision_model(r.model) for r in scene.robots]
    builder = _Builder(ctx, samples, models)
    families: list[ResidualFamily] = []
    for i in range(len(scene.robots)):
        if settings.self_collision:
            families += builder.self_family(i)
        families += builder.environment_family(i)
        for i2 in range(i + 1, len(scene.robots)):
            families += builder.robot_pair_family(i, i2)
        for j in range(len(scene.objects)):
            families += builder.robot_object_families(i, j)
    for j in range(len(scene.objects)):
        families += builder.object_environment_family(j)
        for j2 in range(j + 1, len(scene.objects)):
            families += builder.object_pair_family(j, j2)
    return merge_families(families)


def merge_families(families: list[ResidualFamily]) -> list[ResidualFamily]:
    """Concatenate the instances of families with the same name and key.

    Such families run the same residual code (everything subject-specific is
    in ``params``), so one vmapped kernel serves them: fewer programs to
    compile, larger batches to run.
    """
    merged: dict[tuple[str, str], list[ResidualFamily]] = {}
    for family in families:
        merged.setdefault((family.name, family.key), []).append(family)
    out = []
    for group in merged.values():
        first = group[0]
        if len(group) == 1:
            out.append(first)
            continue
        out.append(
            dataclasses.replace(
                first,
                indices=np.concatenate([f.indices for f in group]),
                params=jax.tree_util.tree_map(lambda *a: np.concatenate(a), *[f.params for f in group]),
                subjects=tuple(s for f in group for s in f.subjects),
                times=np.concatenate([f.times for f in group if f.times is not None]),
            )
        )
    return out


class _Builder:
    def __init__(self, ctx: TranscriptionContext, samples: np.ndarray, models: list[CollisionModel]):
        self.ctx, self.samples, self.models = ctx, samples, models
        self.scene = ctx.scene
        self.h = ctx.segment_duration
        self.margin = self.scene.collision.margin
        self.object_margin = self.scene.collision.object_margin
        floors = [s for s in self.scene.surfaces if not s.bounded]
        self.floor = float(floors[0].height) if floors else None

    # -- instance layout -------------------------------------------------
    def _instances(self, parts_of_segment, subject: str, extra_params=None, segments=None):
        indices, s_values, times = [], [], []
        for k in range(self.scene.segments) if segments is None else segments:
            local = np.concatenate(parts_of_segment(k))
            for s in self.samples:
                indices.append(local)
                s_values.append(s)
                times.append(self.ctx.segment_times(k, s))
        params = {"s": np.array(s_values)}
        if extra_params:
            params.update({key: np.broadcast_to(v, (len(indices), *np.shape(v))).copy() for key, v in extra_params.items()})
        return np.array(indices), params, (subject,) * len(indices), np.array(times)

    def _family(self, name, residual, parts_of_segment, subject, key, extra_params=None, segments=None) -> ResidualFamily:
        indices, params, subjects, times = self._instances(parts_of_segment, subject, extra_params, segments)
        return ResidualFamily(
            name=name,
            kind="inequality",
            residual=residual,
            indices=indices,
            params=params,
            subjects=subjects,
            times=times,
            key=key,
        )

    def _robot_q(self, local, offset, i, s):
        dof = self.scene.robots[i].model.dof
        q, _, _ = spline_point(local[offset : offset + 4 * dof], dof, s, self.h)
        return q, offset + 4 * dof

    def _object_box(self, local, offset, j, s):
        pose, _, _ = spline_point(local[offset : offset + 24], 6, s, self.h)
        rot, pos = object_frame(pose)
        return box_geometry(rot, pos, 0.5 * self.scene.objects[j].size), offset + 24

    def _obstacles_geometry(self, params) -> dict:
        return {"a": jnp.zeros((0, 3)), "b": jnp.zeros((0, 3)), "r": jnp.zeros(0), "R": params["obstacle_R"],
                "p": params["obstacle_p"], "h": params["obstacle_h"]}

    def _obstacle_params(self) -> dict:
        obstacles = self.scene.obstacles
        return {
            "obstacle_R": np.array([o.pose.rotation for o in obstacles]).reshape(-1, 3, 3),
            "obstacle_p": np.array([o.pose.position for o in obstacles]).reshape(-1, 3),
            "obstacle_h": np.array([o.half for o in obstacles]).reshape(-1, 3),
        }

    # -- robot families --------------------------------------------------
    def self_family(self, i: int) -> list[ResidualFamily]:
        robot, cm = self.scene.robots[i], self.models[i]
        pairs = cm.self_pairs
        if not pairs:
            return []
        model, mount, margin = robot.model, robot.mount.matrix(), self.margin
        layout = self.ctx.layout

        def residual(local, p):
            q, _ = self._robot_q(local, 0, i, p["s"])
            g = robot_geometry(model, cm, q, p["mount"])
            return pair_distances(g, g, pairs) - margin

        return [
            self._family(
                "self_collision", residual, lambda k: [layout.robot_segment(i, k)], robot.name,
                key=repr(("self", _model_key(model), pairs, margin)), extra_params={"mount": mount},
            )
        ]

    def environment_family(self, i: int) -> list[ResidualFamily]:
        robot, cm = self.scene.robots[i], self.models[i]
        model, mount, margin = robot.model, robot.mount.matrix(), self.margin
        reach = model.body_reach()
        obstacle_pairs = []
        for o, obstacle in enumerate(self.scene.obstacles):
            local = obstacle.pose.rotation.T @ (robot.mount.position - obstacle.pose.position)
            gap = float(point_box_distance_np(local[None], np.eye(3), np.zeros(3), obstacle.half)[0])
            for prim in cm.primitives:
                if gap <= cm.bound(prim, reach) + margin:
                    obstacle_pairs.append((prim, ("box", o)))
        floor_prims = self._floor_primitives(i) if self.floor is not None else ()
        if not obstacle_pairs and not floor_prims:
            return []
        pairs, floor = tuple(obstacle_pairs), self.floor
        layout = self.ctx.layout

        def residual(local, p):
            q, _ = self._robot_q(local, 0, i, p["s"])
            g = robot_geometry(model, cm, q, p["mount"])
            rows = []
            if pairs:
                rows.append(pair_distances(g, self._obstacles_geometry(p), pairs))
            if floor_prims:
                rows.append(floor_distances(g, floor_prims, floor))  # type: ignore[arg-type]
            return jnp.concatenate(rows) - margin

        params = {"mount": mount, **self._obstacle_params()}
        return [
            self._family(
                "environment_collision", residual, lambda k: [layout.robot_segment(i, k)], robot.name,
                key=repr(("environment", _model_key(model), len(self.scene.obstacles), pairs, floor_prims, floor, margin)), extra_params=params,
            )
        ]

    def _floor_primitives(self, i: int) -> tuple[Prim, ...]:
        robot, cm = self.scene.robots[i], self.models[i]
        model, mount = robot.model, robot.mount.matrix()
        configs = _random_configurations(model, 200, seed=1)
        close = np.zeros(len(cm.primitives))
        for q in configs:
            geom = cm.world(model.body_frames(q, mount, xp=np))
            for n, (kind, k) in enumerate(cm.primitives):
                if kind == "capsule":
                    low = min(geom["a"][k][2], geom["b"][k][2]) - cm.capsule_radius[k]
                else:
                    low = geom["box_center"][k][2] - np.abs(geom["box_rotation"][k][2]) @ cm.box_half[k]
                close[n] += low - self.floor < self.margin  # type: ignore[operator]
        return tuple(p for p, c in zip(cm.primitives, close, strict=True) if c < 0.95 * len(configs))

    def robot_pair_family(self, i1: int, i2: int) -> list[ResidualFamily]:
        r1, r2 = self.scene.robots[i1], self.scene.robots[i2]
        cm1, cm2 = self.models[i1], self.models[i2]
        reach1, reach2 = r1.model.body_reach(), r2.model.body_reach()
        gap = float(np.linalg.norm(r1.mount.position - r2.mount.position))
        margin = self.margin
        pairs = tuple(
            (p, q)
            for p in cm1.primitives
            for q in cm2.primitives
            if gap <= cm1.bound(p, reach1) + cm2.bound(q, reach2) + margin
        )
        if not pairs:
            return []
        m1, m2 = r1.model, r2.model
        layout = self.ctx.layout

        def residual(local, p):
            q1, offset = self._robot_q(local, 0, i1, p["s"])
            q2, _ = self._robot_q(local, offset, i2, p["s"])
            g1 = robot_geometry(m1, cm1, q1, p["mount1"])
            g2 = robot_geometry(m2, cm2, q2, p["mount2"])
            return pair_distances(g1, g2, pairs) - margin

        return [
            self._family(
                "robot_collision", residual,
                lambda k: [layout.robot_segment(i1, k), layout.robot_segment(i2, k)], f"{r1.name}/{r2.name}",
                key=repr(("robots", _model_key(m1), _model_key(m2), pairs, margin)),
                extra_params={"mount1": r1.mount.matrix(), "mount2": r2.mount.matrix()},
            )
        ]

    def robot_object_families(self, i: int, j: int) -> list[ResidualFamily]:
        robot, cm, obj = self.scene.robots[i], self.models[i], self.scene.objects[j]
        model, margin = robot.model, self.margin
        hand_body = model.dof
        prims = tuple(cm.primitives)
        pairs = tuple((p, ("box", 0)) for p in prims)
        switched = np.array([cm.body_of(p) == hand_body for p in prims])
        layout, n_seg = self.ctx.layout, self.scene.segments
        name = self.ctx.pair_names[i][j]

        def make_residual(weights: int):
            def residual(local, p):
                q, offset = self._robot_q(local, 0, i, p["s"])
                box, offset = self._object_box(local, offset, j, p["s"])
                g = robot_geometry(model, cm, q, p["mount"])
                d = pair_distances(g, box, pairs) - margin
                w = local[offset : offset + weights]
                omega = 1.0 - jnp.prod(1.0 - w)
                return jnp.where(switched, (1.0 - omega) * d, d)

            return residual

        # Segments gather their own weight and their neighbours'; the first
        # and last segments have one neighbour, so they form their own families.
        groups: dict[int, list[int]] = {}
        for k in range(n_seg):
            neighbours = [m for m in (k - 1, k, k + 1) if 0 <= m < n_seg]
            groups.setdefault(len(neighbours), []).append(k)
        families = []
        for count, segments in groups.items():

            def parts(k: int) -> list:
                neighbours = [m for m in (k - 1, k, k + 1) if 0 <= m < n_seg]
                return [layout.robot_segment(i, k), layout.object_segment(j, k), layout.weight[i, j, neighbours]]

            families.append(
                self._family(
                    "object_collision", make_residual(count), parts, name,
                    key=repr(("robot_object", _model_key(model), tuple(obj.size), count, margin)),
                    extra_params={"mount": robot.mount.matrix()},
                    segments=segments,
                )
            )
        return families

    # -- object families -------------------------------------------------
    def object_environment_family(self, j: int) -> list[ResidualFamily]:
        obj = self.scene.objects[j]
        obstacles = self.scene.obstacles
        if not obstacles and self.floor is None:
            return []
        pairs = tuple((("box", 0), ("box", o)) for o in range(len(obstacles)))
        floor, margin = self.floor, self.object_margin
        layout = self.ctx.layout

        def residual(local, p):
            box, _ = self._object_box(local, 0, j, p["s"])
            rows = []
            if pairs:
                rows.append(pair_distances(box, self._obstacles_geometry(p), pairs))
            if floor is not None:
                rows.append(floor_distances(box, (("box", 0),), floor))
            return jnp.concatenate(rows) - margin

        return [
            self._family(
                "object_environment_collision", residual, lambda k: [layout.object_segment(j, k)], obj.name,
                key=repr(("object_environment", tuple(obj.size), pairs, floor, margin)),
                extra_params=self._obstacle_params(),
            )
        ]

    def object_pair_family(self, j1: int, j2: int) -> list[ResidualFamily]:
        o1, o2 = self.scene.objects[j1], self.scene.objects[j2]
        margin = self.object_margin
        layout = self.ctx.layout
        pair = ((("box", 0), ("box", 0)),)

        def residual(local, p):
            b1, offset = self._object_box(local, 0, j1, p["s"])
            b2, _ = self._object_box(local, offset, j2, p["s"])
            return pair_distances(b1, b2, pair) - margin

        return [
            self._family(
                "object_object_collision", residual,
                lambda k: [layout.object_segment(j1, k), layout.object_segment(j2, k)], f"{o1.name}/{o2.name}",
                key=repr(("objects", tuple(o1.size), tuple(o2.size), margin)),
            )
        ]

