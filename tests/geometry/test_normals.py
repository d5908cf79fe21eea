import numpy as np
import pytest

from msm_plugin.geometry import facing_top, fit_table_plane, smoothed_normals, surface_normals
from msm_plugin.modeling.test_time import TableRefiner
from helpers.box_scene import make_scene


def test_surface_normals_of_a_plane_are_its_normal_where_valid():
    s = make_scene(boxes=(), height=120, width=160)
    normals, ok = surface_normals(s.xyz, step=2)
    table = (s.surface == 1) & ok
    assert table.sum() > 1000 and not ok[:2].any() and not ok[:, -2:].any()
    assert np.allclose(np.abs(normals[table] @ s.normal), 1.0, atol=1e-4)
    smooth, known = smoothed_normals(s.xyz)
    inner = (s.surface == 1) & known & ok
    assert np.median(np.abs(smooth[inner] @ s.normal)) > 0.999


def test_facing_top_keeps_the_table_and_leaves_out_a_walls_band_at_its_height():
    """A wall wider than the table stands on its far edge: the inlier band where it crosses the
    table's height, image-connected to the top, stretches the table's hull past the table's
    sides; the facing top is the table itself (its side faces the other way)."""
    s = make_scene(height=240, width=320, boxes=((0.0, 0.0, 0.05, 0.04, 0.08), (0.0, 0.28, 0.6, 0.02, 0.3)),
                   table_half=(0.35, 0.3))
    plane = fit_table_plane(s.xyz, distance_threshold=0.01, seed=0)
    table = (plane.height(s.xyz[s.surface == 1]) ** 2 < 1e-6)
    assert table.all()
    extent = np.ptp((s.xyz[s.surface == 1] - plane.origin) @ plane.axes.T, axis=0)
    assert np.ptp(plane.hull, axis=0).max() > extent.max() + 0.2  # the band's reach
    top = facing_top(plane, s.xyz)
    assert np.array_equal(top.inliers, plane.inliers) and top.normal is not None
    spans = np.ptp(top.hull, axis=0)
    assert np.all(spans <= extent + 0.05) and np.all(spans >= extent - 0.02)
    assert top.support.sum() >= 0.98 * (s.surface == 1).sum() - (s.label == 1).sum()
    # the wall beyond the table's sides is no longer "over the table" (its face lies on the
    # hull's back edge: within a centimetre of it); the box on the table still is
    u = (s.xyz - s.origin) @ s.axes[0]
    wall = (s.label == 2) & (np.abs(u) > 0.37)
    assert wall.sum() > 500
    assert plane.region(s.xyz, margin=0.01)[wall].mean() > 0.9 and top.region(s.xyz, margin=0.01)[wall].mean() < 0.05
    assert top.region(s.xyz)[s.label == 1].all()
    with pytest.raises(ValueError, match="max_angle"):
        facing_top(plane, s.xyz, max_angle=0.0)


def test_the_table_refiner_takes_the_facing_top_by_default():
    s = make_scene(height=240, width=320, boxes=((0.0, 0.0, 0.05, 0.04, 0.08), (0.0, 0.28, 0.6, 0.02, 0.3)),
                   table_half=(0.35, 0.3))
    objects = (s.label == 1).astype(np.int64)
    wide = TableRefiner(facing_angle=None).fit_plane(s.xyz, objects=objects)
    facing = TableRefiner().fit_plane(s.xyz, objects=objects)
    assert np.ptp(facing.hull, axis=0).max() < np.ptp(wide.hull, axis=0).max() - 0.2
    with pytest.raises(ValueError, match="facing_angle"):
        TableRefiner(facing_angle=120.0)
