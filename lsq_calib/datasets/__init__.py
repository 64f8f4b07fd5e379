"""Dataset adaptors. Each returns a :class:`~lsq_calib.datasets.base.Sequence`."""
from .base import Sequence, parse_frame_selection

__all__ = ["Sequence", "parse_frame_selection"]
