"""The CeMNet^2 training loss (gradients into both networks) and the pose-label pseudo-labels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from cemslam.frontend.flow_net import FlowNetConfig
from cemslam.frontend.segmentation import CeMNet2, SegNetConfig
from cemslam.train.cemnet2_losses import cemnet2_losses, pose_consistency_labels
from cemslam.train.losses import LossWeights


def _tiny(seed: int, b: int = 2, h: int = 32, w: int = 40
          ) -> tuple[CeMNet2, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A small CeMNet^2 and a batch of ``b`` unrelated random image pairs: ``(net, rgb0, rgb1, inverse depth (0.5
    /m everywhere), depth validity (all ones), intrinsics)``."""
    torch.manual_seed(seed)
    net = CeMNet2(FlowNetConfig(base_channels=4, levels=2), SegNetConfig(base_channels=4, levels=2))
    return (net, torch.rand(b, 3, h, w), torch.rand(b, 3, h, w), torch.full((b, 1, h, w), 0.5), torch.ones(b, 1, h, w),
            torch.tensor([[40.0, 40.0, 19.5, 15.5]] * b))


def test_cemnet2_losses_train_both_networks() -> None:
    """The CeMNet^2 loss back-propagates into Net_OF and Net_SEG."""
    net, rgb0, rgb1, inv, valid, K = _tiny(0)
    b, h, w = rgb0.shape[0], rgb0.shape[2], rgb0.shape[3]
    out = net(rgb0, rgb1, inv, inv, valid, K)
    seg = out["seg"]
    assert seg.shape == (b, 2, h, w) and torch.equal(seg.detach().sum(1), torch.ones(b, h, w))
    T_gt = torch.eye(4).repeat(b, 1, 1)
    T_gt[:, 0, 3] = 0.01
    terms = cemnet2_losses(rgb0, rgb1, out, valid, LossWeights(), seg_area=0.01, T_gt=T_gt)
    terms["total"].backward()
    for name, module in (("flownet", net.flownet), ("segnet", net.segnet)):
        g = sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)
        assert np.isfinite(g) and g > 0, name


def test_pose_consistency_labels_find_the_moving_object(tmp_path: Path) -> None:
    """With the true camera motion, pixels the rigid warp cannot explain lie on the moving box."""
    from cemslam.synth import SynthConfig, generate_sequence
    from cemslam.train.flow import PairDataset

    seq = tmp_path / "dyn"
    generate_sequence(seq, SynthConfig(width=160, height=128, n_frames=3, seed=100, moving_objects=1,
                                       moving_object_size_m=(0.3, 0.45), moving_object_speed_mps=0.8,
                                       moving_object_freq_hz=(0.8, 1.6), mean_speed_mps=0.25))
    item = PairDataset([seq], 160, 128, [0, 3], "frame")[0]
    b = {k: v[None] for k, v in item.items() if isinstance(v, torch.Tensor)}
    pos, neg = pose_consistency_labels(b["rgb0"], b["rgb1"], b["inv_depth0"], b["inv_depth1"], b["T_cur_ref"],
                                       b["intrinsics"])
    import cv2

    name = (seq / "mask.txt").read_text().splitlines()[2].split()[1]
    gt = cv2.imread(str(seq / name), cv2.IMREAD_UNCHANGED) > 0
    p, n = pos[0, 0].numpy() > 0, neg[0, 0].numpy() > 0
    assert gt.mean() > 0.05 and not np.any(p & n)
    assert p[gt].mean() > 0.2 and p[~gt].mean() < 0.05  # positives on the object, few elsewhere
    assert n[~gt].mean() > 0.5 and n[gt].mean() < 0.5
    # The identity motion on the same frame pair explains nothing that moved: more positives.
    pos_id, _ = pose_consistency_labels(b["rgb0"], b["rgb1"], b["inv_depth0"], b["inv_depth1"],
                                        torch.eye(4)[None], b["intrinsics"])
    assert float(pos_id.sum()) > float(pos.sum())


def test_a_static_recording_labels_every_pixel_static() -> None:
    """``static_scene``: where nothing moves, the pose-label term pulls every pixel with depth towards static, even
    where the colours disagree (here: unrelated random images, which the rigid warp would call dynamic)."""
    net, rgb0, rgb1, inv, valid, K = _tiny(1)
    b = rgb0.shape[0]
    valid[:, :, :4] = 0.0  # (no depth there: not labelled)
    out = net(rgb0, rgb1, inv, inv, valid, K)
    T_gt = torch.eye(4).repeat(b, 1, 1)

    def pose_seg(static_scene: torch.Tensor | None) -> float:
        terms = cemnet2_losses(rgb0, rgb1, out, valid, LossWeights(), T_gt=T_gt, pose_seg=1.0, inv_depth0=inv,
                               inv_depth1=inv, intrinsics=K, static_scene=static_scene)
        return float(terms["pose_seg"].detach())

    logits = out["logits"]
    assert isinstance(logits, torch.Tensor)
    margin = (logits[:, 1:2] - logits[:, 0:1]).detach()  # dynamic minus static
    expected = float((torch.nn.functional.softplus(margin) * valid).sum() / valid.sum())
    assert abs(pose_seg(torch.ones(b, dtype=torch.bool)) - expected) < 1e-5
    assert abs(pose_seg(torch.zeros(b, dtype=torch.bool)) - expected) > 1e-3
    assert pose_seg(None) == pose_seg(torch.zeros(b, dtype=torch.bool))
