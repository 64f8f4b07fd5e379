"""Residual blocks of the calibration (see :mod:`lsq_calib.residuals.base` for the conventions)."""
from .base import (
    ALPHA_THRESHOLD,
    APPEARANCE_BLOCKS,
    EXTRINSIC,
    GEOMETRY_BLOCKS,
    PROXY_BLOCKS,
    VSM_BETA,
    VSM_TAU,
    FrameSamples,
    SharedVisibility,
    TangentColumns,
    proxy_from_values,
    proxy_values,
    split_param_jacobian,
    virtual_pose,
)
from .dense_depth import DenseDepthResidual
from .edge_alignment import EdgeAlignmentResidual, EdgeFrame
from .photo_consistency import ExposureGaugeResidual, PhotoConsistencyResidual, fitted_colors
from .photometric import PhotometricResidual
from .sparse_depth import SparseDepthResidual

__all__ = [
    "ALPHA_THRESHOLD",
    "APPEARANCE_BLOCKS",
    "EXTRINSIC",
    "GEOMETRY_BLOCKS",
    "PROXY_BLOCKS",
    "VSM_BETA",
    "VSM_TAU",
    "DenseDepthResidual",
    "ExposureGaugeResidual",
    "EdgeAlignmentResidual",
    "EdgeFrame",
    "PhotoConsistencyResidual",
    "FrameSamples",
    "PhotometricResidual",
    "SharedVisibility",
    "SparseDepthResidual",
    "TangentColumns",
    "proxy_from_values",
    "proxy_values",
    "fitted_colors",
    "split_param_jacobian",
    "virtual_pose",
]
