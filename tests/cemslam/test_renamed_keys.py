"""Tests for cemslam.renamed_keys: an old config key is read as its new one, with one warning; both is an error."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import ClassVar

import pytest

from cemslam.config import Config, load_dataclass
from cemslam.errors import ConfigError
from cemslam.renamed_keys import move_renamed, renamed_keys


@dataclasses.dataclass
class _Inner:
    RENAMED_KEYS: ClassVar[dict[str, str]] = {"old_n": "n"}

    n: int = 1
    m: int = 2


@dataclasses.dataclass
class _Outer:
    RENAMED_KEYS: ClassVar[dict[str, str]] = {"legacy.size": "inner.m"}

    name: str = "x"
    inner: _Inner = dataclasses.field(default_factory=_Inner)


def _renames(caplog: pytest.LogCaptureFixture) -> list[str]:
    """The warning messages of `cemslam.renamed_keys`."""
    return [r.getMessage() for r in caplog.records if r.name == "cemslam.renamed_keys" and r.levelno == logging.WARNING]


def test_the_table_is_collected_with_full_dotted_keys() -> None:
    """A section's table is prefixed by where the section is mounted; the outer table may move a key across sections."""
    assert renamed_keys(_Outer) == {"legacy.size": "inner.m", "inner.old_n": "inner.n"}


def test_an_old_key_in_a_file_sets_the_new_key_and_warns_once(tmp_path: Path,
                                                               caplog: pytest.LogCaptureFixture) -> None:
    p = tmp_path / "c.toml"
    p.write_text("[inner]\nold_n = 5\n[legacy]\nsize = 7\n")
    with caplog.at_level(logging.WARNING):
        assert load_dataclass(_Outer, p) == _Outer(inner=_Inner(n=5, m=7))
    messages = _renames(caplog)
    assert len(messages) == 2
    assert "'inner.old_n'" in messages[1] and "'inner.n'" in messages[1] and str(p) in messages[1]


def test_an_old_key_in_set_sets_the_new_key_and_warns_once(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        assert load_dataclass(_Outer, None, ["inner.old_n=4", "inner.old_n=6"]) == _Outer(inner=_Inner(n=6))
    (message,) = _renames(caplog)
    assert "'inner.old_n'" in message and "'inner.n'" in message and "--set" in message


def test_the_new_key_gives_no_warning(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        assert load_dataclass(_Outer, None, ["inner.n=3"]) == _Outer(inner=_Inner(n=3))
    assert _renames(caplog) == []


def test_both_names_in_one_file_is_an_error(tmp_path: Path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("[inner]\nold_n = 5\nn = 6\n")
    with pytest.raises(ConfigError, match=r"c\.toml: 'inner\.old_n' is the old name of 'inner\.n'; give only 'inner\.n'$"):
        load_dataclass(_Outer, p)


def test_both_names_in_set_is_an_error() -> None:
    for overrides in (["inner.old_n=5", "inner.n=6"], ["inner.n=6", "inner.old_n=5"]):
        with pytest.raises(ConfigError, match=r"^--set: 'inner\.old_n' is the old name of 'inner\.n'; give only"):
            load_dataclass(_Outer, None, overrides)


def test_set_overrides_a_file_that_uses_the_old_name(tmp_path: Path) -> None:
    """The file and ``--set`` are separate sources: a new key in ``--set`` overrides the old one in a file."""
    p = tmp_path / "c.toml"
    p.write_text("[inner]\nold_n = 5\n")
    assert load_dataclass(_Outer, p, ["inner.n=8"]) == _Outer(inner=_Inner(n=8))


def test_move_leaves_no_empty_table() -> None:
    data = {"legacy": {"size": 3}, "name": "y"}
    assert move_renamed(renamed_keys(_Outer), data, "x") == [("legacy.size", "inner.m")]
    assert data == {"name": "y", "inner": {"m": 3}}


def test_a_bad_table_is_refused() -> None:
    @dataclasses.dataclass
    class Stale:
        RENAMED_KEYS: ClassVar[dict[str, str]] = {"a": "b"}
        a: int = 0
        b: int = 0

    @dataclasses.dataclass
    class Dangling:
        RENAMED_KEYS: ClassVar[dict[str, str]] = {"a": "nowhere"}
        b: int = 0

    with pytest.raises(ValueError, match="still a setting"):
        renamed_keys(Stale)
    with pytest.raises(ValueError, match="not a setting"):
        renamed_keys(Dangling)


def test_the_run_config_table_is_valid_and_documented() -> None:
    """Every rename of the run config points at a setting, and docs/configuration.md lists it."""
    reference = (Path(__file__).resolve().parents[2] / "docs" / "configuration.md").read_text()
    for old, new in renamed_keys(Config).items():
        assert f"| `{old}` | `{new}` |" in reference


def test_frontend_flow_source_is_read_as_frontend_method(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """``frontend.flow_source`` chose the whole front end (Open3D's compute no flow): it is ``frontend.method`` now."""
    p = tmp_path / "old.toml"
    p.write_text('[frontend]\nflow_source = "open3d_tensor"\n')
    with caplog.at_level(logging.WARNING):
        assert load_dataclass(Config, p).frontend.method == "open3d_tensor"
        assert load_dataclass(Config, None, ["frontend.flow_source=cemnet"]).frontend.method == "cemnet"
    assert len(_renames(caplog)) == 2
    with pytest.raises(ConfigError, match="give only 'frontend.method'"):
        load_dataclass(Config, None, ["frontend.flow_source=cemnet", "frontend.method=classical"])


def test_the_depth_limits_old_spellings_are_read_as_depth_min_m_and_depth_max_m() -> None:
    cfg = load_dataclass(Config, None, ["frontend.min_depth_m=0.2", "frontend.max_depth_m=5", "loops.max_depth_m=7",
                                        "map.depth_trunc_m=3"])
    assert (cfg.frontend.depth_min_m, cfg.frontend.depth_max_m) == (0.2, 5.0)
    assert (cfg.loops.depth_max_m, cfg.map.depth_max_m) == (7.0, 3.0)
