"""Feature extraction and data association: inputs of the residual blocks that depend on no parameter
being solved for within a stage (edge points, image edges, distance fields, observation sets)."""
from .edges import (
    canny_edges,
    distance_field,
    edge_distance_field,
    edge_distance_px,
    edge_support,
    lidar_edge_points,
    points_in_view,
    scan_rings,
    structure_edges,
    without_texture,
)
from .observations import DepthMaps, Observations, contour_window_px, select_observations

__all__ = [
    "DepthMaps",
    "Observations",
    "canny_edges",
    "contour_window_px",
    "distance_field",
    "edge_distance_field",
    "edge_distance_px",
    "edge_support",
    "lidar_edge_points",
    "points_in_view",
    "scan_rings",
    "select_observations",
    "structure_edges",
    "without_texture",
]
