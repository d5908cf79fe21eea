"""Scene geometry on organised point clouds: the table plane and the filter of masks off it."""
from .table_filter import filter_instances_off_table, filter_label_map_off_table
from .table_plane import TablePlane, fit_table_plane, valid_points

__all__ = ["TablePlane", "fit_table_plane", "valid_points", "filter_instances_off_table",
           "filter_label_map_off_table"]
