"""Moving-object masks keep pixels out of keyframe depth fusion and out of the map."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.backend.depth_fusion import DepthFusionConfig, KeyframeDepthFuser
from cemslam.backend.mapping import point_cloud

K = (30.0, 30.0, 15.0, 10.0)


def test_fusion_leaves_masked_keyframe_and_neighbour_pixels_out() -> None:
    depth = np.full((20, 30), 2.0, dtype=np.float32)
    kf_mask = np.zeros((20, 30), bool)
    kf_mask[5:10, 5:10] = True
    nb_mask = np.zeros((20, 30), bool)
    nb_mask[12:16, 20:25] = True
    cfg = DepthFusionConfig(min_support=1)
    fuser = KeyframeDepthFuser(depth, K, cfg, mask=kf_mask)
    assert fuser.add(depth, np.eye(4), mask=nb_mask)
    assert fuser.add(depth, np.eye(4))  # an unmasked neighbour cannot fill the keyframe's masked pixels
    fused, std = fuser.fused()
    assert np.all(fused[kf_mask] == 0.0) and np.all(std[kf_mask] == 0.0)
    np.testing.assert_allclose(fused[~kf_mask], 2.0, atol=1e-6)
    # Without masks the same inputs give depth everywhere.
    plain = KeyframeDepthFuser(depth, K, cfg)
    assert plain.add(depth, np.eye(4))
    assert np.all(plain.fused()[0] == 2.0)
    with pytest.raises(ValueError, match="mask"):
        KeyframeDepthFuser(depth, K, cfg, mask=kf_mask[:5])
    with pytest.raises(ValueError, match="mask"):
        fuser.add(depth, np.eye(4), mask=nb_mask[:, :4])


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
