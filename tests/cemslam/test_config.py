"""Tests for cemslam.config: defaults, TOML files, ``--set`` overrides, validation errors and TOML round trips."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Annotated

import pytest

from cemslam.config import Config, config_to_toml, load_config, load_dataclass, parse_override
from cemslam.errors import ConfigError
from cemslam.validation import Range, validate

REPO = Path(__file__).resolve().parents[2]
REPO_CONFIGS = sorted((REPO / "configs").glob("*.toml"))


def _write(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` and return it."""
    path.write_text(text)
    return path


# --------------------------------------------------------------------------------------------------
# Defaults and files


def test_defaults_load() -> None:
    """No file and no overrides gives the code defaults."""
    cfg = load_config()
    assert cfg == Config()
    assert cfg.dataset.depth_scale == 5000.0
    assert cfg.dataset.intrinsics is None
    assert cfg.frontend.flow.preset == "fast"
    assert cfg.loop_refinement.flow.preset == "medium"
    assert cfg.eval.align == "se3"
    assert cfg.keyframes.enabled is True


def test_toml_file_overrides(tmp_path: Path) -> None:
    """A TOML file changes only the keys it names; ints are accepted for floats."""
    p = _write(
        tmp_path / "run.toml",
        """
[dataset]
depth_scale = 1000
intrinsics = [517.3, 516.5, 318.6, 255.3]
stride = 2

[frontend.flow]
preset = "medium"

[keyframes]
enabled = false

[eval]
align = "sim3"
""",
    )
    cfg = load_config(p)
    assert cfg.dataset.depth_scale == 1000.0 and isinstance(cfg.dataset.depth_scale, float)
    assert cfg.dataset.intrinsics == [517.3, 516.5, 318.6, 255.3]
    assert cfg.dataset.stride == 2
    assert cfg.frontend.flow.preset == "medium"
    assert cfg.keyframes.enabled is False
    assert cfg.eval.align == "sim3"
    # Untouched values keep their defaults.
    d = Config()
    assert cfg.dataset.max_time_diff_s == d.dataset.max_time_diff_s
    assert cfg.frontend.flow.variational_iterations == d.frontend.flow.variational_iterations
    assert cfg.backend == d.backend


def test_base_config_is_used() -> None:
    """``base`` replaces the code defaults as the starting point."""
    base = load_config(overrides=["dataset.stride=3"])
    cfg = load_config(overrides=["dataset.start=2"], base=base)
    assert (cfg.dataset.stride, cfg.dataset.start) == (3, 2)


# --------------------------------------------------------------------------------------------------
# --set overrides


@pytest.mark.parametrize(
    ("item", "expected"),
    [
        ("frontend.flow.preset=fast", {"frontend": {"flow": {"preset": "fast"}}}),
        ("dataset.stride=3", {"dataset": {"stride": 3}}),
        ("dataset.depth_scale=1e3", {"dataset": {"depth_scale": 1000.0}}),
        ("output.plot=false", {"output": {"plot": False}}),
        ("dataset.intrinsics=[1,2,3,4]", {"dataset": {"intrinsics": [1, 2, 3, 4]}}),
        ('eval.align="none"', {"eval": {"align": "none"}}),
        (" eval.align = sim3 ", {"eval": {"align": "sim3"}}),
        ("a.b=c=d", {"a": {"b": "c=d"}}),
    ],
)
def test_parse_override(item: str, expected: dict) -> None:
    """The value is read as TOML, else kept as a string; dotted keys nest."""
    assert parse_override(item) == expected


@pytest.mark.parametrize("item", ["no_equals", "=3", "a..b=1", ".a=1", "a.=1"])
def test_parse_override_bad(item: str) -> None:
    """Missing '=' or empty key parts raise ConfigError."""
    with pytest.raises(ConfigError):
        parse_override(item)


def test_overrides_types() -> None:
    """Nested keys, ints, floats, bools, lists and strings are applied with the right types."""
    cfg = load_config(
        overrides=[
            "frontend.flow.preset=ultrafast",
            "frontend.max_width=160",
            "keyframes.max_translation_m=0.1",
            "keyframes.use_flow=true",
            "output.plot=false",
            "dataset.intrinsics=[1,2,3,4]",
            "backend.robust_k=2",
            "frontend.flow.variational_iterations=-1",
        ]
    )
    assert cfg.frontend.flow.preset == "ultrafast"
    assert cfg.frontend.max_width == 160 and isinstance(cfg.frontend.max_width, int)
    assert cfg.keyframes.max_translation_m == 0.1
    assert cfg.keyframes.use_flow is True
    assert cfg.output.plot is False
    assert cfg.dataset.intrinsics == [1.0, 2.0, 3.0, 4.0]
    assert all(isinstance(v, float) for v in cfg.dataset.intrinsics)
    assert cfg.backend.robust_k == 2.0 and isinstance(cfg.backend.robust_k, float)


def test_override_list_as_string() -> None:
    """A list may be given as a space- or comma-separated string (as ``--intrinsics 'fx fy cx cy'``)."""
    cfg = load_config(overrides=['dataset.intrinsics="517.3 516.5 318.6 255.3"'])
    assert cfg.dataset.intrinsics == [517.3, 516.5, 318.6, 255.3]


def test_later_overrides_win(tmp_path: Path) -> None:
    """File, then overrides in order: the last one wins."""
    p = _write(tmp_path / "c.toml", '[frontend.flow]\npreset = "medium"\n[dataset]\nstride = 4\n')
    cfg = load_config(p, overrides=["frontend.flow.preset=ultrafast"])
    assert cfg.frontend.flow.preset == "ultrafast"
    assert cfg.dataset.stride == 4
    cfg = load_config(p, overrides=["dataset.stride=2", "dataset.stride=5"])
    assert cfg.dataset.stride == 5
    assert cfg.frontend.flow.preset == "medium"


# --------------------------------------------------------------------------------------------------
# Errors


@pytest.mark.parametrize("item", ["nope=1", "dataset.nope=1", "frontend.flow.nope=fast"])
def test_unknown_key(item: str) -> None:
    """An unknown key raises ConfigError naming the full dotted key."""
    key = item.split("=")[0]
    with pytest.raises(ConfigError, match=rf"unknown config key '{key}'"):
        load_config(overrides=[item])


def test_unknown_section_names_the_section(tmp_path: Path) -> None:
    """A whole unknown section (one that no longer exists, say) names the section, from an override or a file."""
    with pytest.raises(ConfigError, match=r"^unknown config key 'old_section' \(known under top level: .*\bmodel\b"):
        load_config(overrides=["old_section.enabled=true"])
    p = _write(tmp_path / "c.toml", "[old_section]\nenabled = true\n")
    with pytest.raises(ConfigError, match=r"^unknown config key 'old_section' "):
        load_config(p)


def test_unknown_key_in_file(tmp_path: Path) -> None:
    """An unknown key in a TOML file names the dotted key too."""
    p = _write(tmp_path / "c.toml", "[frontend.flow]\npresett = 'fast'\n")
    with pytest.raises(ConfigError, match="frontend.flow.presett"):
        load_config(p)


@pytest.mark.parametrize(
    ("item", "pattern"),
    [
        ("dataset.depth_scale=abc", r"dataset\.depth_scale: expected a number"),
        ("dataset.depth_scale=true", r"dataset\.depth_scale: expected a number"),
        ("dataset.stride=2.5", r"dataset\.stride: expected an integer"),
        ("dataset.stride=two", r"dataset\.stride: expected an integer"),
        ("output.plot=1", r"output\.plot: expected true or false"),
        ("output.plot=yes", r"output\.plot: expected true or false"),
        ("eval.align=3", r"eval\.align: expected a string"),
        ("dataset.intrinsics=[1,2,'x',4]", r"dataset\.intrinsics: expected a number"),
        ("dataset.intrinsics=5", r"dataset\.intrinsics"),
        ("frontend.flow=3", r"frontend\.flow: expected a table"),
        ("dataset.start.x=1", r"dataset\.start: expected an integer"),
    ],
)
def test_wrong_type(item: str, pattern: str) -> None:
    """A value of the wrong type raises ConfigError naming the key."""
    with pytest.raises(ConfigError, match=pattern):
        load_config(overrides=[item])


def test_wrong_type_in_file(tmp_path: Path) -> None:
    """A string for a float in a TOML file raises ConfigError."""
    p = _write(tmp_path / "c.toml", "[keyframes]\nmax_translation_m = 'far'\n")
    with pytest.raises(ConfigError, match=r"keyframes\.max_translation_m"):
        load_config(p)


@pytest.mark.parametrize(
    ("item", "pattern"),
    [
        ("frontend.robust=foo", "frontend.robust"),
        ("frontend.flow.preset=slow", "preset"),
        ("eval.align=affine", "eval.align"),
        ("dataset.stride=0", "dataset"),
        ("dataset.intrinsics=[1,2,3]", "dataset.intrinsics"),
        ("keyframes.max_frames=1", "keyframes"),
        ("runtime.torch_threads=0", "runtime.torch_threads"),
    ],
)
def test_invalid_value_from_post_init(item: str, pattern: str) -> None:
    """Values rejected by a dataclass __post_init__ become ConfigError."""
    with pytest.raises(ConfigError, match=rf"invalid configuration: .*{pattern}"):
        load_config(overrides=[item])


def test_bad_toml_file(tmp_path: Path) -> None:
    """Unparseable TOML raises ConfigError naming the file."""
    p = _write(tmp_path / "broken.toml", "[dataset\nstride = \n")
    with pytest.raises(ConfigError, match=r"broken\.toml: invalid TOML"):
        load_config(p)


def test_non_utf8_file(tmp_path: Path) -> None:
    """A binary file raises ConfigError, not UnicodeDecodeError."""
    p = tmp_path / "bin.toml"
    p.write_bytes(b"\xff\xfe\x00garbage\x80")
    with pytest.raises(ConfigError, match="bin.toml"):
        load_config(p)


def test_missing_file(tmp_path: Path) -> None:
    """A missing config file raises ConfigError naming it."""
    with pytest.raises(ConfigError, match=r"missing\.toml: config file not found"):
        load_config(tmp_path / "missing.toml")


# --------------------------------------------------------------------------------------------------
# TOML output


def test_config_to_toml_round_trip_defaults(tmp_path: Path) -> None:
    """Defaults written and loaded back are equal; None values are omitted."""
    text = config_to_toml(Config())
    assert "intrinsics" not in text
    assert tomllib.loads(text)["frontend"]["flow"]["preset"] == "fast"
    p = _write(tmp_path / "resolved.toml", text)
    assert load_config(p) == Config()


def test_config_to_toml_round_trip_changed(tmp_path: Path) -> None:
    """A non-default config (lists, bools, strings with quotes, tiny floats) survives a round trip."""
    cfg = load_config(
        overrides=[
            "dataset.intrinsics=[517.3, 516.5, 318.6, 255.3]",
            "dataset.max_frames=10",
            "frontend.flow.preset=fast",
            "frontend.tol=1e-12",
            "keyframes.enabled=false",
            "eval.align=none",
            "backend.min_sigma=3.3e-7",
        ]
    )
    p = _write(tmp_path / "resolved.toml", config_to_toml(cfg))
    back = load_config(p)
    assert back == cfg
    assert back.dataset.intrinsics == [517.3, 516.5, 318.6, 255.3]
    assert back.frontend.tol == 1e-12
    # The text is valid TOML with a table per dataclass.
    data = tomllib.loads(p.read_text())
    assert set(data) == {f.name for f in dataclasses.fields(Config)}
    assert data["keyframes"]["enabled"] is False


def test_repo_configs_load(tmp_path: Path) -> None:
    """Every shipped configs/*.toml loads and round-trips through config_to_toml."""
    if not REPO_CONFIGS:
        pytest.skip("no configs/*.toml in the repository")
    for path in REPO_CONFIGS:
        cfg = load_config(path)
        assert isinstance(cfg, Config), path
        assert load_config(_write(tmp_path / "rt.toml", config_to_toml(cfg))) == cfg, path


def test_default_toml_matches_the_code_defaults() -> None:
    """configs/default.toml's values are the code's defaults."""
    from cemslam.config import Config, load_config

    path = REPO / "configs" / "default.toml"
    assert load_config(path) == Config()


# --------------------------------------------------------------------------------------------------
# Full dotted keys, one validation of file plus overrides, any config dataclass


@pytest.mark.parametrize(
    ("item", "message"),
    [
        # A section that does not know where it is mounted is named by its full key.
        ("loop_refinement.flow.preset=slow",
         "invalid configuration: loop_refinement.flow.preset must be one of 'ultrafast', 'fast', 'medium', got 'slow'"),
        ("keyframes.max_frames=0", "invalid configuration: keyframes.max_frames must be >= 2, got 0"),
        ("model.min_fitness=1.5", "invalid configuration: model.min_fitness must be in [0, 1], got 1.5"),
        ("dataset.depth_scale=inf", "invalid configuration: dataset.depth_scale must be a finite number > 0, got inf"),
    ],
)
def test_invalid_value_names_the_full_key(item: str, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(overrides=[item])
    assert str(info.value) == message


def test_cross_field_rule_is_checked_after_all_overrides(tmp_path: Path) -> None:
    """File and overrides are combined before validation: interdependent keys may come in any order."""
    cfg = load_config(overrides=["frontend.depth_min_m=7", "frontend.depth_max_m=8"])
    assert (cfg.frontend.depth_min_m, cfg.frontend.depth_max_m) == (7.0, 8.0)
    p = _write(tmp_path / "c.toml", "[frontend]\nmin_depth_m = 7.0\n")
    assert load_config(p, ["frontend.depth_max_m=8"]).frontend.depth_max_m == 8.0
    with pytest.raises(ConfigError, match=r"invalid configuration: need frontend\.depth_min_m < frontend\.depth_max_m"):
        load_config(p)


@dataclasses.dataclass
class _Part:
    n: Annotated[int, Range(ge=1)] = 1

    def __post_init__(self) -> None:
        validate(self, "part")


@dataclasses.dataclass
class _Whole:
    name: str = "x"
    part: _Part = dataclasses.field(default_factory=_Part)
    mounted: _Part = dataclasses.field(default_factory=_Part)


def test_load_dataclass_any_config(tmp_path: Path) -> None:
    """`load_dataclass` loads any config dataclass, with the errors of `load_config`."""
    p = _write(tmp_path / "w.toml", 'name = "y"\n[part]\nn = 2\n')
    assert load_dataclass(_Whole, p, ["mounted.n=3"]) == _Whole("y", _Part(2), _Part(3))
    assert load_dataclass(_Whole, None, ["name=z"], base=_Whole(part=_Part(5))) == _Whole("z", _Part(5))
    with pytest.raises(ConfigError, match=r"^invalid configuration: mounted\.n must be >= 1, got 0$"):
        load_dataclass(_Whole, p, ["mounted.n=0"])
    with pytest.raises(ConfigError, match=r"^unknown config key 'part\.m' \(known under part\.: n\)$"):
        load_dataclass(_Whole, p, ["part.m=0"])
    with pytest.raises(ConfigError, match=r"^name: expected a string, got 3$"):
        load_dataclass(_Whole, None, ["name=3"])


def test_the_generated_files_are_what_the_code_generates() -> None:
    """configs/default.toml (the user tier) and docs/configuration.md (every setting) are generated from the
    dataclasses: a setting added, removed or changed in code without ``python -m cemslam.config_schema --write``
    fails here."""
    from cemslam.config_schema import USER_KEYS, outputs, settings

    for path, text in outputs().items():
        assert path.read_text(encoding="utf-8") == text, f"{path} is stale: run python -m cemslam.config_schema --write"
    assert len(USER_KEYS) <= 40 and len(set(USER_KEYS)) == len(USER_KEYS)
    keys = [k for k, _, _ in settings()]
    reference = (REPO / "docs" / "configuration.md").read_text()
    assert all(f"| `{k}`" in reference for k in keys)
    assert len(keys) > 150  # (every setting, not only the user's)


def test_cli_config_prints_the_generated_files(capsys: pytest.CaptureFixture[str]) -> None:
    from cemslam.cli import main

    assert main(["config"]) == 0
    assert capsys.readouterr().out == (REPO / "configs" / "default.toml").read_text()
    assert main(["config", "--all"]) == 0
    assert capsys.readouterr().out == (REPO / "docs" / "configuration.md").read_text()


def test_every_numeric_setting_has_a_range() -> None:
    """A number without a declared range accepts anything (a negative scale, a ratio of 1.5): every int and float
    field carries `Range`."""
    import dataclasses
    import typing

    from cemslam.config import Config

    def unbounded(obj: object, prefix: str = "") -> list[str]:
        hints = typing.get_type_hints(type(obj), include_extras=True)
        out = []
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v):
                out += unbounded(v, f"{prefix}{f.name}.")
            elif (isinstance(v, (int, float)) and not isinstance(v, bool)
                  and typing.get_origin(hints.get(f.name)) is not typing.Annotated):
                out.append(f"{prefix}{f.name}")
        return out

    assert unbounded(Config()) == []
