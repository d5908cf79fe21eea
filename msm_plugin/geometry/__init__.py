"""Scene geometry on organised point clouds: the table plane, the filter of masks off it and the
refinement of a model's masks with it."""
from .table_filter import filter_instances_off_table, filter_label_map_off_table
from .table_plane import TablePlane, fit_table_plane, valid_points

__all__ = ["TablePlane", "fit_table_plane", "valid_points", "filter_instances_off_table",
           "filter_label_map_off_table"]
# TableRefiner (msm_plugin.geometry.table_refine) builds on msm_plugin.baselines, which builds on
# this package: import it from its module.
