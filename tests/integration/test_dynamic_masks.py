"""Moving-object masks keep pixels out of the map."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.backend.mapping import point_cloud

K = (30.0, 30.0, 15.0, 10.0)


def test_map_skips_masked_pixels() -> None:
    rgb = np.full((20, 30, 3), 128, np.uint8)
    depth = np.full((20, 30), 2.0, np.float32)
    depth[:, 15:] = 1.0  # the right half is nearer: the "moving object"
    mask = np.zeros((20, 30), bool)
    mask[:, 15:] = True
    full = point_cloud([(rgb, depth, np.eye(4))], K, 30, 20, voxel_m=0.01)
    masked = point_cloud([(rgb, depth, np.eye(4), mask)], K, 30, 20, voxel_m=0.01)
    z_full, z_masked = np.asarray(full.points)[:, 2], np.asarray(masked.points)[:, 2]
    assert np.any(np.isclose(z_full, 1.0)) and not np.any(np.isclose(z_masked, 1.0))
    assert np.allclose(z_masked, 2.0) and len(z_masked) > 0
    with pytest.raises(ValueError, match="mask"):
        point_cloud([(rgb, depth, np.eye(4), mask[:3])], K, 30, 20, voxel_m=0.01)
