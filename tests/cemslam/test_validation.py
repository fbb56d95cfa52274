"""Tests for cemslam.validation: each constraint accepts its boundary and rejects the other side, naming the field."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np
import pytest

from cemslam.validation import Choice, FieldError, Length, Range, field_types, validate


@dataclass
class Inner:
    """A nested config."""

    k: int = 1

    def __post_init__(self) -> None:
        validate(self, "outer.inner")


@dataclass
class Sample:
    """One field per kind of declaration."""

    gt0: Annotated[float, Range(gt=0)] = 1.0
    ge1: Annotated[int, Range(ge=1)] = 1
    unit: Annotated[float, Range(ge=0, le=1)] = 0.5
    open_unit: Annotated[float, Range(gt=0, lt=1)] = 0.5
    finite: Annotated[float, Range(finite=True)] = 0.0
    pos_finite: Annotated[float, Range(gt=0, finite=True)] = 1.0
    kind: Annotated[str, Choice("a", "b")] = "a"
    four: Annotated[list[float] | None, Length(4, 4)] = None
    counts: Annotated[list[int], Length(1), Range(ge=1)] = field(default_factory=lambda: [1, 2])
    flag: bool = False
    name: str = ""
    anything: Any = None
    inner: Inner = field(default_factory=Inner)

    def __post_init__(self) -> None:
        validate(self, "outer")


def _rejects(pattern: str, **kwargs: Any) -> FieldError:
    with pytest.raises(FieldError, match=pattern) as info:
        Sample(**kwargs)
    assert isinstance(info.value, ValueError)  # what every config check raises
    return info.value


def test_defaults_pass() -> None:
    assert Sample().kind == "a"


@pytest.mark.parametrize(("name", "ok", "bad", "requirement"), [
    ("gt0", 1e-12, 0.0, "must be > 0"),
    ("ge1", 1, 0, "must be >= 1"),
    ("unit", 0.0, -1e-9, r"must be in \[0, 1\]"),
    ("unit", 1.0, 1.0 + 1e-9, r"must be in \[0, 1\]"),
    ("open_unit", 1e-9, 0.0, r"must be in \(0, 1\)"),
    ("open_unit", 1 - 1e-9, 1.0, r"must be in \(0, 1\)"),
    ("finite", -1e300, float("inf"), "must be a finite number"),
    ("pos_finite", 1e300, float("inf"), "must be a finite number > 0"),
    ("pos_finite", 1.0, 0.0, "must be a finite number > 0"),
])
def test_range_boundaries(name: str, ok: float, bad: float, requirement: str) -> None:
    """The boundary (or the nearest accepted value) passes; the other side fails with the dotted key."""
    assert getattr(Sample(**{name: ok}), name) == ok
    e = _rejects(rf"^outer\.{name} {requirement}, got {bad!r}$", **{name: bad})
    assert (e.owner, e.name, e.value) == (Sample, name, bad)


@pytest.mark.parametrize("name", ["gt0", "unit", "open_unit", "finite", "pos_finite"])
def test_nan_never_passes(name: str) -> None:
    _rejects(rf"^outer\.{name} must be .*, got nan$", **{name: float("nan")})


def test_unbounded_number_without_finite_accepts_inf() -> None:
    @dataclass
    class Free:
        x: Annotated[float, Range()] = 0.0

        def __post_init__(self) -> None:
            validate(self)

    assert Free(float("inf")).x == float("inf")


def test_choice() -> None:
    assert Sample(kind="b").kind == "b"
    e = _rejects(r"^outer\.kind must be one of 'a', 'b', got 'c'$", kind="c")
    assert e.requirement == "must be one of 'a', 'b'"


def test_length_and_item_range() -> None:
    assert Sample(four=[1.0, 2.0, 3.0, 4.0]).four == [1.0, 2.0, 3.0, 4.0]
    assert Sample(four=None).four is None  # None skips the constraints of an optional field
    _rejects(r"^outer\.four must have 4 items, got \[1\.0, 2\.0, 3\.0\]$", four=[1.0, 2.0, 3.0])
    _rejects(r"^outer\.four must have 4 items", four=[1.0] * 5)
    assert Sample(counts=[1]).counts == [1]
    _rejects(r"^outer\.counts must not be empty, got \[\]$", counts=[])
    _rejects(r"^outer\.counts items must be >= 1, got \[3, 0\]$", counts=[3, 0])


@pytest.mark.parametrize(("name", "value", "described"), [
    ("gt0", "1.0", "a number"),
    ("gt0", True, "a number"),
    ("ge1", 2.0, "an integer"),
    ("ge1", True, "an integer"),
    ("flag", 1, "true or false"),
    ("name", 3, "a string"),
    ("kind", None, "a string"),
    ("four", [1, 2, "x", 4], "a list of numbers or None"),
    ("four", 5.0, "a list of numbers or None"),
    ("counts", [1, 2.5], "a list of integers"),
    ("inner", {"k": 1}, "an instance of Inner"),
])
def test_types_are_checked_not_converted(name: str, value: Any, described: str) -> None:
    e = _rejects(rf"^outer\.{name} must be {described}, got ", **{name: value})
    assert e.value is value


def test_accepted_number_types() -> None:
    """ints are numbers, numpy scalars count, tuples are lists; nothing is converted."""
    s = Sample(gt0=2, ge1=np.int64(3), unit=np.float32(0.25), counts=(1, 2), anything=object())
    assert s.gt0 == 2 and isinstance(s.gt0, int)
    assert isinstance(s.ge1, np.int64) and s.counts == (1, 2)


def test_nested_configs_check_themselves() -> None:
    with pytest.raises(FieldError, match=r"^outer\.inner\.k must be an integer, got 'x'$"):
        Inner(k="x")  # type: ignore[arg-type]


def test_message_for_another_key() -> None:
    """`FieldError.message` names the field by the key its caller knows (a config loader's full path)."""
    e = _rejects("outer.gt0", gt0=-1.0)
    assert e.message("run.sample.gt0") == "run.sample.gt0 must be > 0, got -1.0"


def test_no_section() -> None:
    @dataclass
    class Bare:
        n: Annotated[int, Range(ge=0)] = 0

        def __post_init__(self) -> None:
            validate(self)

    with pytest.raises(FieldError, match=r"^n must be >= 0, got -1$"):
        Bare(-1)


def test_field_types_strip_annotations() -> None:
    types = field_types(Sample)
    assert types["gt0"] == (float, (Range(gt=0),))
    assert types["flag"] == (bool, ())
    assert types["counts"] == (list[int], (Length(1), Range(ge=1)))
    assert list(types) == [f.name for f in dataclasses.fields(Sample)]


def test_bad_declarations() -> None:
    with pytest.raises(TypeError):
        Range(ge=0, gt=0)
    with pytest.raises(TypeError):
        Choice()


def test_tuples() -> None:
    @dataclass
    class Pairs:
        pair: Annotated[tuple[float, float], Range(gt=0)] = (0.1, 0.2)
        span: tuple[int, int] | None = None
        many: tuple[str, ...] = ()

        def __post_init__(self) -> None:
            validate(self, "p")

    assert Pairs((1, 2.5), (3, 4), ("a", "b")).pair == (1, 2.5)
    with pytest.raises(FieldError, match=r"^p\.pair items must be > 0, got \(0\.0, 1\.0\)$"):
        Pairs((0.0, 1.0))
    with pytest.raises(FieldError, match=r"^p\.pair must be a tuple \(a number, a number\), got \(1\.0,\)$"):
        Pairs((1.0,))  # type: ignore[arg-type]
    with pytest.raises(FieldError, match=r"^p\.span must be a tuple \(an integer, an integer\) or None, got \[3, 4\]$"):
        Pairs(span=[3, 4])  # type: ignore[arg-type]
    with pytest.raises(FieldError, match=r"^p\.many must be a tuple of strings, got \('a', 1\)$"):
        Pairs(many=("a", 1))  # type: ignore[arg-type]
