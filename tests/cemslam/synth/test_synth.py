"""Tests of the synthetic TUM-layout sequence generator (`cemslam.synth`)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from cemslam.errors import CemslamError, SynthError
from cemslam.geometry.lie import make_T, quat_xyzw_to_R, se3_inv
from cemslam.synth import SynthConfig, generate_sequence

TINY = {"width": 160, "height": 120, "n_frames": 6, "seed": 3}


def _list(path: Path) -> list[tuple[str, str]]:
    rows = []
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            ts, name = line.split()
            rows.append((ts, name))
    return rows


def _poses(path: Path) -> tuple[list[str], list[np.ndarray]]:
    stamps, poses = [], []
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            f = line.split()
            assert len(f) == 8
            v = np.array([float(x) for x in f[1:]])
            stamps.append(f[0])
            poses.append(make_T(quat_xyzw_to_R(v[3:]), v[:3]))
    return stamps, poses


@pytest.fixture(scope="module")
def seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_sequence(tmp_path_factory.mktemp("synth") / "seq", SynthConfig(**TINY))


def test_layout_and_counts(seq: Path) -> None:
    n = TINY["n_frames"]
    rgb = _list(seq / "rgb.txt")
    depth = _list(seq / "depth.txt")
    stamps, poses = _poses(seq / "groundtruth.txt")
    assert len(rgb) == len(depth) == len(poses) == n
    assert [t for t, _ in rgb] == [t for t, _ in depth] == stamps
    assert float(stamps[0]) == pytest.approx(1e9)
    assert float(stamps[1]) - float(stamps[0]) == pytest.approx(1 / 30, abs=2e-6)
    assert len(list((seq / "rgb").iterdir())) == n
    assert len(list((seq / "depth").iterdir())) == n
    assert not (seq / "mask").exists()
    for _, name in rgb:
        img = cv2.imread(str(seq / name), cv2.IMREAD_UNCHANGED)
        assert name.endswith(".jpg") and img.shape == (120, 160, 3) and img.dtype == np.uint8
    calib = (seq / "calibration.txt").read_text().split()
    assert [float(x) for x in calib] == [146.25, 146.25, 80.0, 60.0]
    readme = (seq / "README.txt").read_text()
    assert "SYNTHETIC" in readme and '"seed": 3' in readme
    assert not [p for p in seq.parent.iterdir() if p.name.startswith(".")]  # no temp folders left


def test_depth_range_and_validity(seq: Path) -> None:
    for _, name in _list(seq / "depth.txt"):
        d = cv2.imread(str(seq / name), cv2.IMREAD_UNCHANGED)
        assert d.dtype == np.uint16 and d.shape == (120, 160)
        valid = d > 0
        assert valid.mean() > 0.95
        z = d[valid] / 5000.0
        assert z.min() > 0.4 and z.max() < 6.5


def _load_frame(seq: Path, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rgb = _list(seq / "rgb.txt")
    depth = _list(seq / "depth.txt")
    _, poses = _poses(seq / "groundtruth.txt")
    img = cv2.cvtColor(cv2.imread(str(seq / rgb[i][1])), cv2.COLOR_BGR2GRAY).astype(np.float64)
    z = cv2.imread(str(seq / depth[i][1]), cv2.IMREAD_UNCHANGED).astype(np.float64) / 5000.0
    return img, z, poses[i]


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    u0 = np.floor(u).astype(int)
    v0 = np.floor(v).astype(int)
    a, b = u - u0, v - v0
    return (
        img[v0, u0] * (1 - a) * (1 - b)
        + img[v0, u0 + 1] * a * (1 - b)
        + img[v0 + 1, u0] * (1 - a) * b
        + img[v0 + 1, u0 + 1] * a * b
    )


def test_exact_geometry_and_photometric_consistency(seq: Path) -> None:
    fx, fy, cx, cy = (float(x) for x in (seq / "calibration.txt").read_text().split())
    img0, z0, T_w_c0 = _load_frame(seq, 0)
    img1, z1, T_w_c1 = _load_frame(seq, TINY["n_frames"] - 1)
    h, w = z0.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    ok0 = z0 > 0
    p0 = np.stack([(u - cx) / fx * z0, (v - cy) / fy * z0, z0, np.ones_like(z0)], axis=-1)[ok0]
    p1 = p0 @ (se3_inv(T_w_c1) @ T_w_c0).T
    zp = p1[:, 2]
    u1 = fx * p1[:, 0] / zp + cx
    v1 = fy * p1[:, 1] / zp + cy
    inside = (zp > 0) & (u1 >= 0) & (u1 < w - 1) & (v1 >= 0) & (v1 < h - 1)
    assert inside.mean() > 0.7  # the frames overlap
    u1, v1, zp = u1[inside], v1[inside], zp[inside]
    # Inverse depth is affine in pixel coordinates on a plane, so bilinear interpolation of it is exact
    # inside one facet; require the four neighbours to be valid.
    inv1 = np.where(z1 > 0, 1.0 / np.maximum(z1, 1e-9), 0.0)
    u0i, v0i = np.floor(u1).astype(int), np.floor(v1).astype(int)
    nb_ok = (z1[v0i, u0i] > 0) & (z1[v0i, u0i + 1] > 0) & (z1[v0i + 1, u0i] > 0) & (z1[v0i + 1, u0i + 1] > 0)
    z_map = 1.0 / np.maximum(_bilinear(inv1, u1, v1), 1e-9)
    err = np.abs(z_map - zp)
    visible = nb_ok & (err < 0.05)  # larger errors: occlusions / depth edges
    assert visible.mean() > 0.85
    assert np.median(err[visible]) < 2e-4
    assert (err[visible] < 1e-3).mean() > 0.97

    # Photometric: warping frame 1 into frame 0 with the exact correspondence explains the change.
    i0 = img0[ok0][inside][visible]
    warped = _bilinear(img1, u1[visible], v1[visible])
    unwarped = img1[ok0][inside][visible]
    err_warp = np.abs(warped - i0).mean()
    err_raw = np.abs(unwarped - i0).mean()
    assert err_warp < 0.3 * err_raw
    assert err_warp < 6.0


def test_deterministic(tmp_path: Path, seq: Path) -> None:
    other = generate_sequence(tmp_path / "again", SynthConfig(**TINY))
    files = sorted(p.relative_to(seq) for p in seq.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(other) for p in other.rglob("*") if p.is_file())
    for rel in files:
        assert (seq / rel).read_bytes() == (other / rel).read_bytes(), rel


def test_prefix_property(tmp_path: Path, seq: Path) -> None:
    short = generate_sequence(tmp_path / "short", SynthConfig(**{**TINY, "n_frames": 3}))
    assert (seq / "groundtruth.txt").read_text().splitlines()[:5] == (
        short / "groundtruth.txt"
    ).read_text().splitlines()
    name = _list(short / "depth.txt")[2][1]
    assert (seq / name).read_bytes() == (short / name).read_bytes()


def test_refuses_to_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    cfg = SynthConfig(**{**TINY, "n_frames": 1})
    with pytest.raises(SynthError):
        generate_sequence(out, cfg)
    assert issubclass(SynthError, CemslamError)
    assert (out / "keep.txt").read_text() == "x"
    generate_sequence(out, cfg, overwrite=True)
    assert not (out / "keep.txt").exists() and (out / "rgb.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["busy"]
    empty = tmp_path / "empty"
    empty.mkdir()
    generate_sequence(empty, cfg)  # an empty folder is fine
    assert (empty / "groundtruth.txt").exists()


def test_moving_objects_and_noise(tmp_path: Path) -> None:
    cfg = SynthConfig(**{**TINY, "n_frames": 3, "moving_objects": 1, "depth_noise_m": 0.002, "rgb_format": "png"})
    out = generate_sequence(tmp_path / "dyn", cfg)
    masks = _list(out / "mask.txt")
    assert [t for t, _ in masks] == [t for t, _ in _list(out / "rgb.txt")]
    m = np.stack([cv2.imread(str(out / n), cv2.IMREAD_UNCHANGED) for _, n in masks])
    assert m.dtype == np.uint8 and set(np.unique(m)) <= {0, 1}
    obj = [line.split() for line in (out / "objects.txt").read_text().splitlines() if not line.startswith("#")]
    assert len(obj) == 3 and all(len(f) == 9 and f[1] == "1" for f in obj)
    assert all(n.endswith(".png") for _, n in _list(out / "rgb.txt"))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"width": 0},
        {"n_frames": 0},
        {"fps": -1.0},
        {"rgb_format": "bmp"},
        {"jpeg_quality": 101},
        {"moving_objects": -1},
        {"depth_noise_m": -0.1},
        {"depth_max_m": 20.0},
        {"fx": -5.0},
        {"blackout": (5, 5)},
        {"blackout": (-1, 3)},
        {"whip_pan": (2,)},
        {"whip_pan": (1.5, 4)},
        {"whip_pan_deg": 0.0},
    ],
)
def test_bad_config(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        SynthConfig(**kwargs)  # type: ignore[arg-type]


def test_blackout_and_whip_pan_only_touch_their_frames(tmp_path: Path, seq: Path) -> None:
    """Frames 2-3 black with zero depth, a pan on frames 3-4; every other frame and pose equals the clean run."""
    cfg = SynthConfig(**TINY, blackout=(2, 4), whip_pan=(3, 5), whip_pan_deg=60.0)
    out = generate_sequence(tmp_path / "bw", cfg)
    rgb, depth = _list(out / "rgb.txt"), _list(out / "depth.txt")
    _, clean_poses = _poses(seq / "groundtruth.txt")
    _, poses = _poses(out / "groundtruth.txt")
    for i in range(TINY["n_frames"]):
        img = cv2.imread(str(out / rgb[i][1]), cv2.IMREAD_UNCHANGED)
        d = cv2.imread(str(out / depth[i][1]), cv2.IMREAD_UNCHANGED)
        if i in (2, 3):
            assert img.max() == 0 and d.max() == 0
        else:
            assert img.std() > 5 and (d > 0).mean() > 0.95
        rel = se3_inv(clean_poses[i]) @ poses[i]
        if i in (3, 4):  # turned about the camera's own y axis (pan), not moved
            angle = np.degrees(np.arccos(np.clip((np.trace(rel[:3, :3]) - 1) / 2, -1, 1)))
            assert 30 < angle <= 60 and np.allclose(rel[:3, 3], 0, atol=1e-7)
            assert abs(rel[1, 1] - 1) < 1e-7
        else:
            np.testing.assert_allclose(rel, np.eye(4), atol=1e-7)
    assert "blackout" in (out / "README.txt").read_text()


def test_cli_synth_blackout_and_bad_value(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cemslam.cli import main

    assert main(["synth", str(tmp_path / "s"), "--frames", "3", "--width", "64", "--height", "48",
                 "--blackout", "1", "2", "--whip-pan", "1", "3"]) == 0
    d = cv2.imread(str(tmp_path / "s" / _list(tmp_path / "s" / "depth.txt")[1][1]), cv2.IMREAD_UNCHANGED)
    assert d.max() == 0
    assert main(["synth", str(tmp_path / "t"), "--frames", "3", "--blackout", "2", "1"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("cemslam: error: blackout must be") and "\n" not in err


def test_cli_synth_depth_noise(tmp_path: Path) -> None:
    """--depth-noise adds noise to the depth (same seed: the colour is the same, the depth is not)."""
    from cemslam.cli import main

    for name, extra in (("clean", []), ("noisy", ["--depth-noise", "0.01"])):
        assert main(["synth", str(tmp_path / name), "--frames", "2", "--width", "64", "--height", "48", *extra]) == 0
    depth = {n: cv2.imread(str(tmp_path / n / _list(tmp_path / n / "depth.txt")[0][1]), cv2.IMREAD_UNCHANGED)
             .astype(np.float64) / 5000.0 for n in ("clean", "noisy")}
    diff = (depth["noisy"] - depth["clean"])[(depth["clean"] > 0) & (depth["noisy"] > 0)]
    assert 0.002 < float(np.std(diff)) < 0.2
    assert main(["synth", str(tmp_path / "bad"), "--frames", "2", "--depth-noise", "-1"]) == 1
