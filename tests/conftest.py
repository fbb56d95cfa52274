"""Fixtures of every test: the bundled sample sequence, and the real sequences kept beside the repository.

* ``sample_dir``: the bundled 60-frame synthetic TUM folder ``samples/synth_room`` (320x240, exact ground truth).
  Read-only: a test that changes files copies it to ``tmp_path`` first.
* ``copy_sample(dst, n)``: the first ``n`` frames of the sample as a TUM folder ``dst`` of its own (lists, images,
  ground truth, calibration), to edit or to run on.
* ``@pytest.mark.needs_data("7scenes_seq_a", ...)`` with the ``shared_data`` fixture: real sequences under
  ``<repo>/../shared/data/<name>`` (not in the repository). A test marked with a name that is missing there is
  skipped, and the reason names the missing folder (shown by ``-rs``, on in ``addopts``).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLE_DIR = REPO / "samples" / "synth_room"
DATA_DIR = REPO.parent / "shared" / "data"


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "needs_data(*names): needs <repo>/../shared/data/<name> for each name (a folder or a file in "
        "one); the test is skipped when one is missing")


def pytest_runtest_setup(item: pytest.Item) -> None:
    for mark in item.iter_markers("needs_data"):
        if not mark.args:
            raise pytest.UsageError(f"{item.nodeid}: needs_data takes the names of the data it needs")
        for name in mark.args:
            path = DATA_DIR / name
            if not path.exists():
                pytest.skip(f"data folder missing: {path} (real sequences are not in the repository)")


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    """(size, mtime) of every file under ``folder``, by relative path."""
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*") if p.is_file()}


@pytest.fixture(scope="session")
def sample_dir() -> Iterator[Path]:
    """The bundled synthetic TUM folder ``samples/synth_room`` (read-only: copy it to ``tmp_path`` to change it;
    a test session that changed it ends with an error)."""
    if not (SAMPLE_DIR / "rgb.txt").is_file():
        raise FileNotFoundError(f"{SAMPLE_DIR}: the bundled sample is missing")
    before = _snapshot(SAMPLE_DIR)
    yield SAMPLE_DIR
    after = _snapshot(SAMPLE_DIR)
    changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
    if changed:
        pytest.fail(f"a test changed the bundled sample {SAMPLE_DIR} (copy it to tmp_path first): {changed[:5]}")


@pytest.fixture
def copy_sample(sample_dir: Path) -> Callable[[Path, int], Path]:
    """``copy(dst, n)``: the first ``n`` frames of the bundled sample as a new TUM folder ``dst``; returns ``dst``."""

    def copy(dst: Path, n: int) -> Path:
        dst.mkdir(parents=True)
        for sub in ("rgb", "depth"):
            (dst / sub).mkdir()
            lines = [ln for ln in (sample_dir / f"{sub}.txt").read_text().splitlines()
                     if ln and not ln.startswith("#")][:n]
            (dst / f"{sub}.txt").write_text("\n".join(lines) + "\n")
            for ln in lines:
                shutil.copy(sample_dir / ln.split()[1], dst / ln.split()[1])
        for name in ("groundtruth.txt", "calibration.txt"):
            shutil.copy(sample_dir / name, dst / name)
        return dst

    return copy


@pytest.fixture
def shared_data(request: pytest.FixtureRequest) -> Path:
    """``<repo>/../shared/data``: the folder of the real sequences named by the test's ``needs_data`` marker."""
    if request.node.get_closest_marker("needs_data") is None:
        raise pytest.UsageError(f"{request.node.nodeid}: shared_data needs @pytest.mark.needs_data(<names>)")
    return DATA_DIR


CliError = Callable[[list[str]], str]
"""`cli_error`: runs ``cemslam ARGS`` in-process, checks it failed with one clear line, returns that line."""


@pytest.fixture
def cli_error(capsys: pytest.CaptureFixture[str]) -> CliError:
    """``cli_error(args)``: ``cemslam.cli.main(args)`` must exit 1 with one ``cemslam: error:`` line on stderr (no
    traceback); returns the line."""
    from cemslam.cli import main

    def run(args: list[str]) -> str:
        rc = main(args)
        err = capsys.readouterr().err.strip()
        assert rc == 1
        assert err.startswith("cemslam: error:") and "\n" not in err and "Traceback" not in err
        return err

    return run
