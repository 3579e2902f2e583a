"""How bfr draws a bird's-eye view (``bfr corrupt show``, the report's figures): plot coordinates and axis
labels. Plain NumPy on LiDAR-frame coordinates; the callers bring their own matplotlib axes."""
from __future__ import annotations

from typing import Any

import numpy as np


def bev_coords(forward: np.ndarray, left: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plot coordinates of every bird's-eye view bfr draws (the report, ``bfr corrupt show``):
    horizontal = metres to the right, vertical = metres forward, so the scene looks as from above
    and behind the vehicle. ``forward`` / ``left``: LiDAR x and y (KITTI)."""
    return -np.asarray(left), np.asarray(forward)


def label_bev_axes(ax: Any) -> None:
    """Axis labels and equal scaling of a ``bev_coords`` plot."""
    ax.set_xlabel("right (m)")
    ax.set_ylabel("forward (m)")
    ax.set_aspect("equal")
