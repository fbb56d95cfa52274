"""The built wheel: every module of the three source trees under ``cemslam``, the bundled checkpoints and the
licence, and no top-level ``frontend`` or ``backend`` (other distributions own those import names)."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_the_wheel_ships_the_subpackages_checkpoints_and_licence(tmp_path: Path) -> None:
    # A copy of what the build reads, without an editable install's egg-info (whose file list would fill gaps in
    # the packaging config)
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(REPO / name, src / name)
    for name in ("cemslam", "frontend", "backend"):
        shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    # (no build isolation: the venv's own setuptools, the dev extra's, so that no registry is needed)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                    str(tmp_path / "dist"), str(src)], check=True, cwd=tmp_path)
    (wheel,) = (tmp_path / "dist").glob("cemslam-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = set()
    for tree, pkg in (("cemslam", "cemslam"), ("frontend", "cemslam/frontend"), ("backend", "cemslam/backend")):
        expected |= {f"{pkg}/{p.relative_to(REPO / tree).as_posix()}" for p in (REPO / tree).rglob("*.py")}
    expected |= {f"cemslam/frontend/weights/{p.name}" for p in (REPO / "frontend" / "weights").glob("*.pt")}
    assert len([n for n in expected if n.endswith(".pt")]) >= 3  # (cemnet, cemnet2, depth_net)
    assert expected - names == set()
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    assert not {n.split("/")[0] for n in names} & {"frontend", "backend"}
