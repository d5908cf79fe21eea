"""The ray caster: random scenes of primitives (boxes, ellipsoids, cylinders, cones, bowls)
on a table, rendered by exact ray casting."""
from .render import render_view
from .scene import Scene, SceneObject, sample_scene
from .source import RaycastSource, sample_pose

__all__ = ["render_view", "Scene", "SceneObject", "sample_scene", "RaycastSource", "sample_pose"]
