"""Scene geometry on organised point clouds, the package's ground floor (it imports nothing else
of msm_plugin but utils): the table plane (and which candidate is the table), the points above
the table and their 3-D connected components, and the filter of masks off the table."""
from .components import above_table, components_3d, min_pixels
from .table_filter import filter_instances_off_table, filter_label_map_off_table
from .table_choice import PlaneEvidence, beyond_hull_ids, choose_table, explained_objects, plane_evidence
from .table_plane import (TablePlane, check_xyz, fit_table_plane, objects_standing, refit_tolerance, residual_scale,
                          table_plane_candidates, table_top, valid_points)
from .normals import facing_top, smoothed_normals, surface_normals

__all__ = ["PlaneEvidence", "TablePlane", "above_table", "check_xyz", "choose_table", "components_3d",
           "explained_objects", "beyond_hull_ids", "facing_top", "fit_table_plane", "filter_instances_off_table", "filter_label_map_off_table",
           "min_pixels", "objects_standing", "plane_evidence", "refit_tolerance", "residual_scale",
           "smoothed_normals", "surface_normals", "table_plane_candidates", "table_top", "valid_points"]
