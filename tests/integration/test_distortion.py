"""A sequence seen through a distorting lens is tracked as well as its undistorted twin once calibration.txt gives
the distortion coefficients, and measurably worse when it does not.

The twin is the first frames of the bundled sample (exact pinhole images); the distorted copy shows at each pixel
what the twin shows at the undistorted position (OpenCV's model, k1 = 0.1, k2 = -0.05: up to ~4 px in the image
interior, ~9 px at the corners): colour resampled bilinearly, depth by nearest neighbour.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from cemslam.cli import main
from cemslam.config import load_config
from cemslam.slam.pipeline import run_sequence

CopySample = Callable[[Path, int], Path]  # the conftest fixture `copy_sample`

N = 20
DIST = (0.1, -0.05, 0.0, 0.0)
"""k1 k2 p1 p2."""
FAST = ["output.plot=false", "output.keyframe_marginals=false", "model.enabled=false", "loops.enabled=false"]


def _distort_folder(root: Path, coefficients: tuple[float, ...]) -> None:
    """Rewrite the images of the TUM folder ``root`` as a lens with ``coefficients`` (and its K) would show them."""
    fx, fy, cx, cy = (float(v) for v in (root / "calibration.txt").read_text().split()[:4])
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    first = cv2.imread(str(next((root / "rgb").iterdir())))
    h, w = first.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    ideal = cv2.undistortPoints(pts, K, np.array(coefficients), R=None, P=K, criteria=criteria).reshape(h, w, 2)
    mx, my = ideal[..., 0].astype(np.float32), ideal[..., 1].astype(np.float32)
    for path in sorted((root / "rgb").iterdir()):
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        out = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        assert cv2.imwrite(str(path), out, [cv2.IMWRITE_JPEG_QUALITY, 95])
    for path in sorted((root / "depth").iterdir()):
        depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        out = cv2.remap(depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        assert out.dtype == np.uint16 and cv2.imwrite(str(path), out)


def _errors(report: dict) -> tuple[float, float, float]:
    """Optimized ATE rmse (m), RPE per frame rmse: translation (m) and rotation (deg)."""
    m = report["metrics"]["optimized"]
    return m["ate"]["rmse"], m["rpe_per_frame"]["trans_m"]["rmse"], m["rpe_per_frame"]["rot_deg"]["rmse"]


def test_distorted_sequence_tracks_like_its_undistorted_twin(tmp_path: Path, copy_sample: CopySample) -> None:
    """Runs of: the twin; the distorted copy with the coefficients in calibration.txt; the distorted copy with only
    ``fx fy cx cy`` (``--intrinsics``: no undistortion)."""
    twin = copy_sample(tmp_path / "twin", N)
    distorted = copy_sample(tmp_path / "distorted", N)
    pinhole = (twin / "calibration.txt").read_text().split()[:4]
    _distort_folder(distorted, DIST)
    (distorted / "calibration.txt").write_text(" ".join(pinhole) + " " + " ".join(f"{c:g}" for c in DIST) + "\n")

    cfg = load_config(None, FAST)
    twin_report = run_sequence(twin, tmp_path / "out_twin", cfg).report
    und_report = run_sequence(distorted, tmp_path / "out_und", cfg).report
    args = ["run", str(distorted), "--out", str(tmp_path / "out_raw"), "-q", "--intrinsics", " ".join(pinhole)]
    assert main([*args, *(a for kv in FAST for a in ("--set", kv))]) == 0
    raw_report = json.loads((tmp_path / "out_raw" / "report.json").read_text())

    ate_twin, rpe_twin, rot_twin = _errors(twin_report)
    ate_und, rpe_und, rot_und = _errors(und_report)
    ate_raw, rpe_raw, rot_raw = _errors(raw_report)
    # Measured (optimized ATE m, RPE per frame m and deg): twin 0.00001, 0.00001, 0.0008; undistorted 0.00002,
    # 0.00002, 0.0009; not undistorted 0.00026, 0.00044, 0.0094. The bounds sit 5x above "works" and 2-4x below
    # "broken".
    msg = (f"twin {ate_twin:.5f} {rpe_twin:.5f} {rot_twin:.4f}, undistorted {ate_und:.5f} {rpe_und:.5f} "
           f"{rot_und:.4f}, not undistorted {ate_raw:.5f} {rpe_raw:.5f} {rot_raw:.4f}")
    assert ate_und < 0.0001 and rpe_und < 0.0001 and rot_und < 0.005, msg  # as well as the twin
    assert rpe_raw > 0.0002 and rot_raw > 0.004 and ate_raw > 3 * ate_und, msg  # worse without the coefficients

    assert und_report["lens_distortion"] == {
        "undistorted": True, "coefficients": {"k1": 0.1, "k2": -0.05, "p1": 0.0, "p2": 0.0}}
    assert twin_report["lens_distortion"] == {"undistorted": False, "coefficients": {}}
    assert raw_report["lens_distortion"]["undistorted"] is False
    md = (tmp_path / "out_und" / "report.md").read_text()
    assert "- lens distortion: images undistorted with k1 = 0.1, k2 = -0.05, p1 = 0, p2 = 0" in md
