"""Physics scenes: a table with background (floor, walls, furniture-like blocks), objects
dropped onto it with pybullet and simulated until they rest, touching, leaning and stacked.

World z is up; the support (the table top, or the floor in floor scenes) is the plane z = 0.
One pybullet client per process (DIRECT mode, no GUI), reset for every scene.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from ..appearance import Appearance
from . import assets
from .distractors import add_arm, add_table_distractors, add_wall, check_distractors
from .textures import random_appearance

_FAR_AWAY = (0.0, 0.0, -100.0)  # where hidden bodies wait (under the floor, out of every view)
# the yaw range of the views of a scene whose table stands against a wall (they stay in front of it)
WALL_AZIMUTH_RANGE_DEG = 60.0


def _pybullet():
    try:
        import pybullet
    except ImportError:
        raise ImportError('the physics generator needs pybullet; install the "sim" extra: '
                          'pip install "msm_plugin[sim]" (or pip install pybullet)') from None
    return pybullet


@dataclass
class Body:
    """A rigid body of the scene. label: 0 background (walls, furniture), 1 floor, 2 table,
    3 + k object k; mesh: local-frame shape; appearance: its surface."""

    uid: int
    label: int
    mesh: assets.Mesh
    appearance: Appearance
    position: np.ndarray = None
    rotation: np.ndarray = None  # (3, 3) local -> world


@dataclass
class PhysicsScene:
    """A settled scene. objects: the bodies still on the support, in drop order (object k has
    label 3 + k); background: floor, walls, furniture and the table (its top and legs)."""

    client: int
    objects: List[Body]
    background: List[Body]
    table: Optional[dict]
    focus: np.ndarray
    azimuth: float
    light_dir: np.ndarray
    ambient: float
    camera: object = None  # the DepthCamera its views use (PhysicsSource.scene sets it)
    steps: int = 0
    removed: int = 0
    info: dict = field(default_factory=dict)

    def bodies(self) -> List[Body]:
        return self.background + self.objects

    def describe(self) -> dict:
        return {
            "generator": "pybullet",
            "table": self.table,
            "physics_steps": self.steps,
            "objects_removed": self.removed,
            "arrangement": self.info.get("arrangement"),
            "camera_model": getattr(self.camera, "name", None),
            **({"distractors": self.info["distractors"]} if self.info.get("distractors") else {}),
            "object_descriptions": [{"shape": b.mesh.name, "position": b.position.round(5).tolist(),
                                     "rotation": b.rotation.round(6).tolist(),
                                     "half_extents": b.mesh.half_extents.round(5).tolist(),
                                     **b.appearance.describe()} for b in self.objects],
        }


class World:
    """A pybullet client (DIRECT) that builds and settles scenes; reset for every scene."""

    def __init__(self):
        self.p = _pybullet()
        self.client = self.p.connect(self.p.DIRECT)

    def close(self) -> None:
        if self.client is not None and self.p.isConnected(self.client):
            self.p.disconnect(self.client)
        self.client = None

    # ------------------------------------------------------------ bodies
    def _add(self, mesh: assets.Mesh, *, mass: float, position, orientation=(0, 0, 0, 1),
             collide: bool = True) -> int:
        p, c = self.p, self.client
        he = mesh.half_extents
        col, pieces = -1, []
        if collide:
            if mesh.collision == "box":
                col = p.createCollisionShape(p.GEOM_BOX, halfExtents=he.tolist(), physicsClientId=c)
            elif mesh.collision == "cylinder":
                col = p.createCollisionShape(p.GEOM_CYLINDER, radius=float(he[0]), height=float(2 * he[2]),
                                             physicsClientId=c)
            elif mesh.collision == "sphere":
                col = p.createCollisionShape(p.GEOM_SPHERE, radius=float(he[0]), physicsClientId=c)
            elif mesh.collision == "pieces" and (parts := list(mesh.pieces) or assets.convex_pieces(mesh)):
                pieces = [p.createCollisionShape(p.GEOM_MESH, vertices=x.tolist(), physicsClientId=c) for x in parts]
                col = pieces[0]
            else:
                col = p.createCollisionShape(p.GEOM_MESH, vertices=mesh.vertices.tolist(), physicsClientId=c)
        vis = p.createVisualShape(p.GEOM_MESH, vertices=mesh.vertices.tolist(),
                                  indices=mesh.faces.reshape(-1).tolist(), physicsClientId=c)
        if len(pieces) > 1:
            # pybullet builds no compound from vertex lists: one fixed link per further piece,
            # all in the body's frame; the mass is shared out
            n = len(pieces) - 1
            share = mass / (n + 1)
            return p.createMultiBody(
                baseMass=share, baseCollisionShapeIndex=pieces[0], baseVisualShapeIndex=vis,
                basePosition=list(position), baseOrientation=list(orientation),
                linkMasses=[share] * n, linkCollisionShapeIndices=pieces[1:], linkVisualShapeIndices=[-1] * n,
                linkPositions=[[0, 0, 0]] * n, linkOrientations=[[0, 0, 0, 1]] * n,
                linkInertialFramePositions=[[0, 0, 0]] * n, linkInertialFrameOrientations=[[0, 0, 0, 1]] * n,
                linkParentIndices=[0] * n, linkJointTypes=[p.JOINT_FIXED] * n, linkJointAxis=[[0, 0, 1]] * n,
                physicsClientId=c)
        return p.createMultiBody(baseMass=mass, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis,
                                 basePosition=list(position), baseOrientation=list(orientation), physicsClientId=c)

    def static_body(self, mesh: assets.Mesh, *, label: int, position, rotation: np.ndarray,
                    appearance: Appearance, collide: bool = True) -> Body:
        """A fixed body (mass 0) at ``position`` turned by ``rotation`` (3, 3); ``collide``
        False: seen by the cameras, never touched by the objects."""
        q = Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_quat().tolist()
        uid = self._add(mesh, mass=0.0, position=[float(x) for x in position], orientation=q, collide=collide)
        b = Body(uid, label, mesh, appearance)
        b.position, b.rotation = self.pose_of(uid)
        return b

    def pose_of(self, uid: int) -> Tuple[np.ndarray, np.ndarray]:
        pos, orn = self.p.getBasePositionAndOrientation(uid, physicsClientId=self.client)
        rot = np.asarray(self.p.getMatrixFromQuaternion(orn), dtype=np.float64).reshape(3, 3)
        return np.asarray(pos, dtype=np.float64), rot

    def hide(self, bodies: List[Body]) -> None:
        for b in bodies:
            self.p.resetBasePositionAndOrientation(b.uid, _FAR_AWAY, (0, 0, 0, 1), physicsClientId=self.client)

    def show(self, bodies: List[Body]) -> None:
        for b in bodies:
            q = Rotation.from_matrix(b.rotation).as_quat().tolist()  # (x, y, z, w), as pybullet
            self.p.resetBasePositionAndOrientation(b.uid, b.position.tolist(), q, physicsClientId=self.client)

    # ------------------------------------------------------------ scenes
    def build(self, rng: np.random.Generator, *, num_objects: int, on_floor: bool = False,
              max_steps: int = 1200, rest_speed: float = 0.01, ycb_p: float = 0.5,
              primitive_p: float = 0.35, flat_p: float = 0.12,
              arrangement: Optional[str] = None, distractors: Sequence[str] = (),
              flat_kinds: Optional[Sequence[str]] = None) -> PhysicsScene:
        """Build and settle a scene with ``num_objects`` objects (those that fall off the
        support or are still moving after ``max_steps`` steps of 1/240 s are removed): the
        first few arranged as ``arrangement`` (one of ``ALL_ARRANGEMENTS``; None: drawn with
        the probabilities of ``ARRANGEMENTS``), the others dropped over the cluster, ``flat_p``
        of them flat objects (``flat_kinds`` of FLAT_KINDS; None: all). ``distractors``: kinds
        of distractors.DISTRACTORS, in view and labelled background (0)."""
        distractors = check_distractors(distractors)
        if flat_kinds is not None:
            flat_kinds = tuple(flat_kinds)
            if any(k not in FLAT_KINDS for k in flat_kinds):
                raise ValueError(f"unknown flat kind in {flat_kinds}; expected some of {FLAT_KINDS}")
            if not flat_kinds:
                flat_p = 0.0
        p, c = self.p, self.client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setPhysicsEngineParameter(fixedTimeStep=1.0 / 240, numSolverIterations=30, physicsClientId=c)
        background: List[Body] = []

        def static(mesh, label, pos, app, yaw=0.0):
            q = p.getQuaternionFromEuler([0, 0, yaw])
            uid = self._add(mesh, mass=0.0, position=pos, orientation=q)
            b = Body(uid, label, mesh, app)
            b.position, b.rotation = self.pose_of(uid)
            background.append(b)
            return b

        # table top at z = 0 (or no table: objects on the floor at z = 0)
        table = None
        if on_floor:
            floor_z = 0.0
            half = np.array([1.2, 1.2])
        else:
            height = rng.uniform(0.55, 0.9)
            floor_z = -height
            half = np.array([rng.uniform(0.3, 0.8), rng.uniform(0.25, 0.55)])
            thick = rng.uniform(0.02, 0.06)
            top_app = random_appearance(rng, period=(0.1, 0.6), gloss_p=0.3, dark_p=0.05)
            static(assets.box(half[0], half[1], thick / 2, "table"), 2, (0, 0, -thick / 2), top_app)
            leg_app = random_appearance(rng, period=(0.1, 0.5), gloss_p=0.2, dark_p=0.15)
            leg = rng.uniform(0.015, 0.04)
            leg_h = (height - thick) / 2
            inset = rng.uniform(0.02, 0.1)
            if rng.uniform() < 0.3:  # a panel below the edge (desk) instead of legs
                static(assets.box(half[0], 0.01, leg_h, "table_panel"), 2, (0, half[1] - inset, -thick - leg_h),
                       leg_app)
            for sx in (-1, 1):
                for sy in (-1, 1):
                    static(assets.box(leg, leg, leg_h, "table_leg"), 2,
                           (sx * (half[0] - inset), sy * (half[1] - inset), -thick - leg_h), leg_app)
            table = {"half_size": half.round(4).tolist(), "height": round(float(height), 4),
                     "thickness": round(float(thick), 4), "texture": top_app.texture}
        floor_app = random_appearance(rng, period=(0.2, 1.0), gloss_p=0.2, dark_p=0.05)
        static(assets.box(6.0, 6.0, 0.01, "floor"), 1, (0, 0, floor_z - 0.01), floor_app)
        azimuth = rng.uniform(0, 2 * np.pi)  # the side the cameras look from
        # the room: four walls 2.5-5 m away, so that every ray meets something
        room = rng.uniform(2.5, 5.0, 4)
        room_app = random_appearance(rng, period=(0.3, 2.0), gloss_p=0.0, dark_p=0.0,
                                     kinds=("solid", "noise", "patches", "stripes"))
        room_yaw = rng.uniform(0, np.pi / 2)
        for k in range(4):
            ang = room_yaw + k * np.pi / 2
            static(assets.box(6.0, 0.02, 2.0, "room_wall"), 0,
                   (room[k] * np.cos(ang), room[k] * np.sin(ang), floor_z + 2.0), room_app, yaw=ang + np.pi / 2)
        # walls and furniture-like blocks behind or beside the table
        for k in range(int(rng.integers(0, 3))):
            ang = azimuth + np.pi + rng.uniform(-0.7, 0.7)  # behind the table, never behind a camera
            dist = rng.uniform(1.2, 2.5)
            app = random_appearance(rng, period=(0.2, 1.5), gloss_p=0.05, dark_p=0.03)
            static(assets.box(3.0, 0.02, 1.4, "wall"), 0,
                   (dist * np.cos(ang), dist * np.sin(ang), floor_z + 1.4), app, yaw=ang + np.pi / 2)
        for _ in range(int(rng.integers(0, 5))):
            ang = azimuth + np.pi + rng.uniform(-0.5, 0.5) * np.pi  # on the far side of the cameras
            dist = np.linalg.norm(half) + rng.uniform(0.2, 1.0)
            pos = np.array([dist * np.cos(ang), dist * np.sin(ang)])
            app = random_appearance(rng, period=(0.1, 0.8), gloss_p=0.2, dark_p=0.15)
            yaw = rng.uniform(0, np.pi)
            if rng.uniform() < 0.5:  # a box, cabinet or crate
                he = np.array([rng.uniform(0.15, 0.5), rng.uniform(0.15, 0.5), rng.uniform(0.2, 0.7)])
                static(assets.box(*he, name="furniture"), 0, (pos[0], pos[1], floor_z + he[2]), app, yaw)
            else:  # a chair-like block: seat and back
                seat_h = rng.uniform(0.4, 0.5)
                w = rng.uniform(0.18, 0.25)
                static(assets.box(w, w, seat_h / 2, "chair_seat"), 0, (pos[0], pos[1], floor_z + seat_h / 2), app, yaw)
                back = np.array([-np.sin(yaw), np.cos(yaw)]) * w
                static(assets.box(w, 0.02, 0.25, "chair_back"), 0,
                       (pos[0] + back[0], pos[1] + back[1], floor_z + seat_h + 0.25), app, yaw)

        # objects dropped over a cluster on the support
        limit = half - 0.04
        spread = rng.uniform(0.08, 0.3)
        focus_xy = rng.uniform(-1, 1, 2) * np.maximum(limit - spread, 0.0)
        if rng.uniform() < 0.2:  # sometimes the objects crowd an edge of the table
            side = int(rng.integers(2))
            focus_xy[side] = np.sign(rng.uniform(-1, 1)) * max(limit[side] - spread * 0.5, 0.0)
        info = {}
        table_aabbs = []
        if "wall" in distractors and not on_floor:  # a wall at the table's far edge, with fixtures
            background.extend(add_wall(self, rng, half=half, floor_z=floor_z, azimuth=float(azimuth)))
            info["azimuth_range_deg"] = WALL_AZIMUTH_RANGE_DEG
        if any(k in distractors for k in ("keyboard", "board", "paper")):
            flat, table_aabbs = add_table_distractors(self, rng, distractors, limit=limit, focus_xy=focus_xy,
                                                      spread=spread)
            background.extend(flat)
        keep: List[Body] = []
        steps = removed = 0
        if arrangement is None:
            arrangement = _pick_arrangement(rng) if num_objects >= 2 else "scatter"
        for _attempt in range(3):  # drop again in the rare case that everything fell off
            dropped: List[Body] = []
            aabbs = list(table_aabbs)  # dropped objects start above the distractors lying on the table
            placed = _arrange(rng, arrangement, num_objects, focus_xy, limit) if _attempt == 0 else []
            items = [(m, q, np.asarray(pos)) for m, q, pos in placed]
            for mesh, q, pos in items:  # the arrangement's objects, placed just above their rest
                rot = np.asarray(p.getMatrixFromQuaternion(q)).reshape(3, 3)
                ext = np.abs(rot) @ mesh.half_extents
                aabbs.append((pos - ext, pos + ext))
            for _ in range(num_objects - len(items)):  # the others dropped over the cluster
                mesh = _random_object(rng, ycb_p=ycb_p, primitive_p=primitive_p, flat_p=flat_p, flat_kinds=flat_kinds)
                he = mesh.half_extents
                if mesh.name == "marker" or rng.uniform() < 0.5:
                    q = p.getQuaternionFromEuler([0, 0, rng.uniform(0, 2 * np.pi)])  # as it stands
                else:
                    v = rng.normal(size=4)
                    q = tuple(v / np.linalg.norm(v))
                rot = np.asarray(p.getMatrixFromQuaternion(q)).reshape(3, 3)
                ext = np.abs(rot) @ he  # world half extents of the rotated box
                r = spread * np.sqrt(rng.uniform())
                ang = rng.uniform(0, 2 * np.pi)
                xy = np.clip(focus_xy + r * np.array([np.cos(ang), np.sin(ang)]), -limit, limit)
                z = 0.0
                for (lo, hi) in aabbs:  # above everything already dropped that overlaps in x, y
                    if np.all(xy + ext[:2] > lo[:2]) and np.all(xy - ext[:2] < hi[:2]):
                        z = max(z, hi[2])
                z += ext[2] + 0.003
                aabbs.append((np.r_[xy - ext[:2], z - ext[2]], np.r_[xy + ext[:2], z + ext[2]]))
                items.append((mesh, q, np.array([xy[0], xy[1], z])))
            for mesh, q, pos in items:
                vol = float(np.prod(2 * mesh.half_extents))
                mass = float(np.clip(vol * rng.uniform(150, 700), 0.01, 2.0))
                uid = self._add(mesh, mass=mass, position=tuple(pos), orientation=q)
                friction = float(rng.uniform(0.5, 1.0))
                for link in range(-1, p.getNumJoints(uid, physicsClientId=c)):  # the base and any pieces
                    p.changeDynamics(uid, link, lateralFriction=friction, rollingFriction=0.002,
                                     spinningFriction=0.002, restitution=0.0, linearDamping=0.1,
                                     angularDamping=0.3, physicsClientId=c)
                dropped.append(Body(uid, 0, mesh, random_appearance(rng, period=(0.02, 0.2))))
            moving = dropped
            start = steps
            while steps - start < max_steps:
                for _ in range(24):
                    p.stepSimulation(physicsClientId=c)
                steps += 24
                moving = [b for b in dropped if self._speed(b.uid) > rest_speed]
                if not moving:
                    break
            still_moving = {b.uid for b in moving}
            for b in dropped:
                b.position, b.rotation = self.pose_of(b.uid)
                lowest = float((b.mesh.vertices @ b.rotation.T)[:, 2].min() + b.position[2])
                off = lowest < -0.02 or np.any(np.abs(b.position[:2]) > half)  # fell off the support
                if off or b.uid in still_moving:
                    p.removeBody(b.uid, physicsClientId=c)
                    removed += 1
                    continue
                b.label = 3 + len(keep)
                keep.append(b)
            if keep:
                break
        el, az = np.deg2rad(rng.uniform(30, 85)), rng.uniform(0, 2 * np.pi)
        light = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        centre = np.mean([b.position for b in keep], 0) if keep else np.r_[focus_xy, 0.0]
        focus = np.array([centre[0], centre[1], 0.0])
        ambient = float(rng.uniform(0.2, 0.5))
        if "arm" in distractors and not on_floor:  # after the objects rest: it reaches over them
            top = max([float((b.mesh.vertices @ b.rotation.T)[:, 2].max() + b.position[2]) for b in keep] or [0.0])
            background.extend(add_arm(self, rng, limit=limit, focus_xy=focus[:2], azimuth=float(azimuth), top=top))
        if distractors:
            info["distractors"] = list(distractors)
        return PhysicsScene(c, keep, background, table, focus, float(azimuth), light, ambient, steps=steps,
                            removed=removed, info={"spread": float(spread), "arrangement": arrangement, **info})

    def _speed(self, uid: int) -> float:
        lin, ang = self.p.getBaseVelocity(uid, physicsClientId=self.client)
        # angular speed weighted by a 5 cm lever: what a point on the surface moves
        return max(float(np.linalg.norm(lin)), 0.05 * float(np.linalg.norm(ang)))


# ---------------------------------------------------------------- arrangements
# what a scene's first objects are arranged as (the others are dropped over the cluster)
ARRANGEMENTS = {"scatter": 0.35, "row": 0.2, "cluster": 0.15, "stack": 0.15, "lean": 0.15}
# arrangements only drawn when asked for (SceneOptions.arrangements), so that the random draw
# of ARRANGEMENTS, and the sets made with it, stay as they were
EXTRA_ARRANGEMENTS = ("tower", "large")
ALL_ARRANGEMENTS = tuple(ARRANGEMENTS) + EXTRA_ARRANGEMENTS
FLAT_KINDS = ("paper", "book", "marker")  # the generator's own flat objects (labelled)
_LIFT = 0.002  # arranged objects start this far above where they rest


def _pick_arrangement(rng: np.random.Generator) -> str:
    names = list(ARRANGEMENTS)
    return names[int(rng.choice(len(names), p=list(ARRANGEMENTS.values())))]


def _yaw(theta: float) -> np.ndarray:
    return Rotation.from_euler("z", theta).as_matrix()


def _quat(rot: np.ndarray) -> tuple:
    return tuple(Rotation.from_matrix(rot).as_quat().tolist())  # (x, y, z, w), as pybullet


def _arrange(rng: np.random.Generator, arrangement: str, num_objects: int, focus_xy: np.ndarray,
             limit: np.ndarray) -> list:
    """The arranged objects of a scene: a list of (mesh, quaternion, position (3,)), each
    placed ``_LIFT`` above where it rests, none overlapping another, centres within ``limit``.
    "row": 3-6 objects side by side along a line, 0-1 cm apart (mostly boxes and cans);
    "cluster": 3-6 boxes and cans pushed together (0-3 mm apart); "stack": 2-3 boxes and
    books on top of each other; "lean": a board, book or can tilted 12-35 degrees against a box;
    "tower": a tin on a can on a bowl; "large": a large box with 2-3 bottles lying flat beside
    it; "scatter": none."""
    if arrangement == "scatter":
        return []
    theta = rng.uniform(0, np.pi)
    frame = _yaw(theta)
    if arrangement == "row":
        local = _row(rng, min(num_objects, int(rng.integers(3, 7))))
    elif arrangement == "cluster":
        local = _cluster(rng, min(num_objects, int(rng.integers(3, 7))))
    elif arrangement == "stack":
        local = _stack(rng, min(num_objects, int(rng.integers(2, 4))))
    elif arrangement == "lean":
        local = _lean(rng)
    elif arrangement == "tower":
        local = _tower(rng)[:num_objects]
    elif arrangement == "large":
        local = _large(rng, min(num_objects, int(rng.integers(3, 5))))
    else:
        raise ValueError(f"unknown arrangement {arrangement!r}; expected one of {ALL_ARRANGEMENTS}")
    centre = np.mean([pos[:2] for _, _, pos in local], 0)
    out = []
    for mesh, rot, pos in local:  # the group's frame: centred, turned by theta, moved to the focus
        world_pos = frame @ (pos - np.r_[centre, 0.0]) + np.r_[focus_xy, 0.0]
        if np.any(np.abs(world_pos[:2]) > limit):
            continue  # beyond the support's edge: left out
        out.append((mesh, _quat(frame @ rot), world_pos))
    return out


def _resting(mesh: assets.Mesh, rot: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (3,) of the mesh's vertices turned by ``rot``, about its centre."""
    v = mesh.vertices.astype(np.float64) @ rot.T
    return v.min(0), v.max(0)


def _upright_box_or_can(rng: np.random.Generator, *, ycb_p: float = 0.2) -> assets.Mesh:
    u = rng.uniform()
    if u < 0.5:
        return assets.box(rng.uniform(0.02, 0.07), rng.uniform(0.02, 0.07), rng.uniform(0.025, 0.12))
    if u < 1.0 - ycb_p:
        return assets.cylinder(rng.uniform(0.02, 0.05), rng.uniform(0.05, 0.22))
    return _random_object(rng, ycb_p=1.0, primitive_p=0.0)


def _row(rng: np.random.Generator, k: int) -> list:
    """k objects along local x, upright (yaw within a few degrees), 0-1 cm apart."""
    out, x = [], 0.0
    for i in range(k):
        mesh = _upright_box_or_can(rng)
        rot = _yaw(rng.normal(0.0, 0.05))
        lo, hi = _resting(mesh, rot)
        if i:
            x += rng.uniform(0.0, 0.01)
        out.append((mesh, rot, np.array([x - lo[0], rng.normal(0.0, 0.004), _LIFT - lo[2]])))
        x += hi[0] - lo[0]
    return out


def _cluster(rng: np.random.Generator, k: int) -> list:
    """k boxes and cans, each set against a side of one already placed, 0-3 mm apart."""
    out, rects = [], []  # rects: (lo (2,), hi (2,)) in the group's frame
    for i in range(k):
        mesh = _upright_box_or_can(rng, ycb_p=0.0)
        rot = _yaw(0.5 * np.pi * int(rng.integers(2)))
        lo, hi = _resting(mesh, rot)
        for _ in range(12):
            if not rects:
                xy = -(lo[:2] + hi[:2]) / 2
                break
            nlo, nhi = rects[int(rng.integers(len(rects)))]
            axis, side = int(rng.integers(2)), int(rng.choice([-1, 1]))
            xy = np.zeros(2)
            gap = rng.uniform(0.0, 0.003)
            xy[axis] = nhi[axis] + gap - lo[axis] if side > 0 else nlo[axis] - gap - hi[axis]
            other = 1 - axis  # slid along the side, still facing the neighbour
            xy[other] = rng.uniform(nlo[other] - hi[other] + 0.01, nhi[other] - lo[other] - 0.01)
            if all(np.any(xy + hi[:2] <= r_lo + 1e-4) or np.any(xy + lo[:2] >= r_hi - 1e-4) for r_lo, r_hi in rects):
                break
        else:
            continue  # no free side found: one object fewer
        rects.append((xy + lo[:2], xy + hi[:2]))
        out.append((mesh, rot, np.array([xy[0], xy[1], _LIFT - lo[2]])))
    return out


def _stack(rng: np.random.Generator, k: int) -> list:
    """k boxes and books on top of each other, each smaller than the one below it."""
    out, z = [], 0.0
    hx, hy = rng.uniform(0.05, 0.12), rng.uniform(0.04, 0.09)
    for i in range(k):
        if i and rng.uniform() < 0.3:
            mesh = _upright_box_or_can(rng)
            if np.any(mesh.half_extents[:2] > [hx, hy]):
                mesh = assets.box(hx * rng.uniform(0.5, 0.9), hy * rng.uniform(0.5, 0.9), rng.uniform(0.015, 0.05))
        else:
            thick = rng.uniform(0.006, 0.03) if rng.uniform() < 0.6 else rng.uniform(0.02, 0.06)
            mesh = assets.box(hx, hy, thick, "book" if thick < 0.03 else "box")
        rot = _yaw(rng.normal(0.0, 0.15))
        lo, hi = _resting(mesh, rot)
        slack = np.maximum(np.array([hx, hy]) - mesh.half_extents[:2], 0.0)
        xy = rng.uniform(-0.5, 0.5, 2) * slack
        out.append((mesh, rot, np.array([xy[0], xy[1], z + _LIFT - lo[2]])))
        z += _LIFT + hi[2] - lo[2]
        hx, hy = hx * rng.uniform(0.6, 1.0), hy * rng.uniform(0.6, 1.0)
    return out


def _lean(rng: np.random.Generator) -> list:
    """A box standing, and a board, book or can tilted towards its +x face, the top against it."""
    support = assets.box(rng.uniform(0.03, 0.08), rng.uniform(0.04, 0.1), rng.uniform(0.06, 0.13))
    s_he = support.half_extents
    alpha = rng.uniform(np.deg2rad(12), np.deg2rad(35))
    for _ in range(10):
        if rng.uniform() < 0.7:
            c = rng.uniform(0.6, 1.0) * s_he[2] / np.cos(alpha)
            leaner = assets.box(rng.uniform(0.003, 0.015), rng.uniform(0.03, 0.08), max(c, 0.03), "board")
        else:
            c = rng.uniform(0.6, 1.0) * s_he[2] / np.cos(alpha)
            leaner = assets.cylinder(rng.uniform(0.012, 0.03), 2 * max(c, 0.03))
        rot = Rotation.from_euler("y", -alpha).as_matrix()  # its top towards -x, the support
        lo, hi = _resting(leaner, rot)
        if hi[2] - lo[2] < 2 * s_he[2] * 0.95:
            break
    x = s_he[0] + 0.001 - lo[0]
    y = rng.uniform(-0.4, 0.4) * max(s_he[1] - leaner.half_extents[1], 0.0)
    return [(support, np.eye(3), np.array([0.0, 0.0, _LIFT + s_he[2]])),
            (leaner, rot, np.array([x, y, _LIFT - lo[2]]))]


def _ycb_or(name: str, fallback: assets.Mesh, rng: np.random.Generator, p: float) -> assets.Mesh:
    """YCB mesh ``name`` with probability ``p`` (when the package has it), else ``fallback``."""
    if rng.uniform() < p and name in assets.ycb_names():
        return assets.ycb_mesh(name)
    return fallback


def _tower(rng: np.random.Generator) -> list:
    """A tin on a can on a bowl, centred on one axis: the bowl upright with the can standing
    inside it on its floor, or upside down with the can on its foot; YCB's bowl, soup can and
    tuna tin half of the time each, else procedural ones of similar sizes."""
    r = rng.uniform(0.065, 0.09)
    bowl = _ycb_or("024_bowl", assets.bowl(r, r * rng.uniform(0.4, 0.6), max(0.003, r * 0.06)), rng, 0.5)
    can = _ycb_or("005_tomato_soup_can", assets.cylinder(rng.uniform(0.026, 0.034), rng.uniform(0.08, 0.12)), rng, 0.5)
    tin = _ycb_or("007_tuna_fish_can", assets.cylinder(rng.uniform(0.035, 0.045), rng.uniform(0.02, 0.035)), rng, 0.5)
    upside_down = rng.uniform() < 0.5
    rot_bowl = Rotation.from_euler("x", np.pi).as_matrix() if upside_down else np.eye(3)
    lo, hi = _resting(bowl, rot_bowl)
    out = [(bowl, rot_bowl, np.array([0.0, 0.0, _LIFT - lo[2]]))]
    # the can's bottom: on the bowl's foot (upside down), or 1.2 cm above the table inside it
    # (just above the bowl's floor; it drops onto it)
    floor = _LIFT + (hi[2] - lo[2] if upside_down else 0.012)
    rot = _yaw(rng.uniform(0, 2 * np.pi))
    lo_c, hi_c = _resting(can, rot)
    out.append((can, rot, np.array([0.0, 0.0, floor - lo_c[2]])))
    top = floor + hi_c[2] - lo_c[2] + _LIFT
    lo_t, _ = _resting(tin, rot)
    out.append((tin, rot, np.array([0.0, 0.0, top - lo_t[2]])))
    return out


def _large(rng: np.random.Generator, k: int) -> list:
    """A large box (18-32 cm long, 6-16 cm high) lying flat, and k - 1 bottles lying flat
    beside its long sides (YCB's mustard, bleach and glass-cleaner bottles, or cylinders 18-28
    cm long), 0-3 cm apart: close up, they cover much of the view."""
    box = assets.box(rng.uniform(0.09, 0.16), rng.uniform(0.06, 0.11), rng.uniform(0.03, 0.08), "large_box")
    he = box.half_extents
    out = [(box, np.eye(3), np.array([0.0, 0.0, _LIFT + he[2]]))]
    offset = {1: he[1], -1: he[1]}  # how far out each long side is taken
    for i in range(k - 1):
        name = ("006_mustard_bottle", "021_bleach_cleanser", "022_windex_bottle")[int(rng.integers(3))]
        bottle = _ycb_or(name, assets.cylinder(rng.uniform(0.03, 0.045), rng.uniform(0.18, 0.28)), rng, 0.5)
        bottle = assets.lying(bottle)  # its axis along x, parallel to the box
        rot = _yaw(rng.normal(0.0, 0.1))
        lo, hi = _resting(bottle, rot)
        side = 1 if i % 2 == 0 else -1
        y = offset[side] + rng.uniform(0.0, 0.03) + (hi[1] - lo[1]) / 2
        offset[side] = y + (hi[1] - lo[1]) / 2
        x = rng.uniform(-1, 1) * max(he[0] - (hi[0] - lo[0]) / 2, 0.0) * 0.5
        out.append((bottle, rot, np.array([x, side * y, _LIFT - lo[2]])))
    return out


def _flat_object(rng: np.random.Generator, kinds: Optional[Sequence[str]] = None) -> assets.Mesh:
    """A sheet of paper or card (1-5 mm), a book, or a marker (a thin cylinder lying down);
    ``kinds``: only these of FLAT_KINDS (drawn uniformly)."""
    if kinds is not None:
        u = {"paper": 0.0, "book": 0.5, "marker": 1.0}[kinds[int(rng.integers(len(kinds)))]]
    else:
        u = rng.uniform()
    if u < 0.35:
        return assets.box(rng.uniform(0.05, 0.15), rng.uniform(0.04, 0.11), rng.uniform(0.0005, 0.0025), "paper")
    if u < 0.65:
        return assets.box(rng.uniform(0.06, 0.13), rng.uniform(0.045, 0.1), rng.uniform(0.006, 0.025), "book")
    return assets.lying(assets.cylinder(rng.uniform(0.005, 0.011), rng.uniform(0.09, 0.15), segments=12),
                        "marker")


def _random_object(rng: np.random.Generator, *, ycb_p: float, primitive_p: float,
                   flat_p: float = 0.0, flat_kinds: Optional[Sequence[str]] = None) -> assets.Mesh:
    """A flat object (``flat_p``; of ``flat_kinds``, None: any), a YCB mesh, a primitive or a
    random mesh, scaled to a tabletop size (longest side 3-30 cm)."""
    if flat_p > 0 and rng.uniform() < flat_p:
        return _flat_object(rng, flat_kinds)
    u = rng.uniform()
    if u < ycb_p:
        names = assets.ycb_names()
        mesh = assets.ycb_mesh(names[int(rng.integers(len(names)))])
        longest = float(2 * mesh.half_extents.max())
        target = np.clip(longest * np.exp(rng.uniform(np.log(0.6), np.log(1.6))), 0.03, 0.30)
        return mesh.scaled(target / max(longest, 1e-6))
    if u < ycb_p + primitive_p:
        kind = int(rng.integers(7))
        if kind == 0:  # box
            return assets.box(*rng.uniform(0.015, 0.12, 3))
        if kind == 1:  # thin board, book, packet lying flat
            return assets.box(rng.uniform(0.04, 0.15), rng.uniform(0.03, 0.11), rng.uniform(0.004, 0.02), "board")
        if kind == 2:  # can, bottle, plate
            if rng.uniform() < 0.25:
                return assets.cylinder(rng.uniform(0.05, 0.13), rng.uniform(0.008, 0.02))
            return assets.cylinder(rng.uniform(0.015, 0.06), rng.uniform(0.03, 0.25))
        if kind == 3:
            r = rng.uniform(0.015, 0.07)
            if rng.uniform() < 0.5:
                return assets.ellipsoid(r, r, r)
            return assets.ellipsoid(r, r * rng.uniform(0.5, 1.0), r * rng.uniform(0.4, 1.0))
        if kind == 4:
            r = rng.uniform(0.04, 0.12)
            return assets.bowl(r, r * rng.uniform(0.35, 0.7), max(0.003, r * 0.06))
        if kind == 5:
            return assets.frustum(rng.uniform(0.02, 0.07), rng.uniform(0.0, 0.06), rng.uniform(0.03, 0.2))
        return assets.box(*(rng.uniform(0.015, 0.05, 3) * [1, 1, 1]))  # small cube-ish block
    size = rng.uniform(0.015, 0.09, 3)
    if rng.uniform() < 0.5:
        return assets.blob(rng, size)
    return assets.random_hull(rng, size)
