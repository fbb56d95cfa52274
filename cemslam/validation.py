"""Declared constraints on configuration dataclasses, checked by one function, `validate`.

A config field states what it accepts in its annotation; ``__post_init__`` calls `validate`::

    @dataclass
    class MapConfig:
        kind: Annotated[str, Choice("mesh", "points")] = "mesh"
        voxel_m: Annotated[float, Range(gt=0)] = 0.01

        def __post_init__(self) -> None:
            validate(self, "map")

`validate` checks every field against its type (``bool``, ``int``, ``float``, ``str``, ``list[X]``,
``tuple[X, Y]``, ``tuple[X, ...]``, ``X | None``, a nested config dataclass, ``Any``) and against its
constraints (`Range`, `Choice`, `Length`), and raises `FieldError`, a `ValueError` naming the field by its
dotted key: ``map.voxel_m must be > 0, got -1.0``. Rules between fields stay explicit checks after the call.

Types are checked, never converted: an ``int`` is a valid ``float`` (numpy scalars count as numbers, ``bool``
does not), a tuple a valid ``list``. Turning TOML and ``--set`` text into these types is the job of
`cemslam.config` (which also puts the full dotted key of a nested section into the message).

Pydantic would do the same checks, but it would be a compiled dependency of every component (the front end
included) for three kinds of constraint, it converts values silently in its default mode (``"3"`` for an
``int``), its errors are multi-line reports rather than one line naming a dotted key, and the TOML layer
would still need its own handling of ``--set`` strings and unknown keys. So the configs stay stdlib
dataclasses, and this module needs nothing but the standard library.

This module is a leaf: the front end, the back end and the application all import it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import types
import typing
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar

__all__ = ["Choice", "FieldError", "Length", "Range", "field_types", "validate"]


class FieldError(ValueError):
    """A config field's value breaks its declared type or constraint.

    Attributes:
        owner: the config dataclass.
        name: the field.
        requirement: what the value must be, e.g. ``"must be > 0"``.
        value: the rejected value.
    """

    def __init__(self, owner: type, section: str, name: str, requirement: str, value: Any) -> None:
        self.owner = owner
        self.name = name
        self.requirement = requirement
        self.value = value
        super().__init__(self.message(f"{section}.{name}" if section else name))

    def message(self, key: str) -> str:
        """The one-line message with the field called ``key`` (e.g. its full dotted key in a run config)."""
        return f"{key} {self.requirement}, got {self.value!r}"


def _num(b: float) -> str:
    """A bound as written in a message: ``32``, ``0.5``, ``1e-09``."""
    f = float(b)
    return str(int(f)) if f.is_integer() and abs(f) < 1e15 else f"{f:g}"


@dataclass(frozen=True)
class Range:
    """Bounds on a number, or on every item of a list of numbers; NaN never passes a bound.

    Attributes:
        ge, gt: lower bound, inclusive or exclusive (at most one of them).
        le, lt: upper bound, inclusive or exclusive (at most one of them).
        finite: reject ``inf`` and NaN too.
    """

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    finite: bool = False

    def __post_init__(self) -> None:
        if (self.ge is not None and self.gt is not None) or (self.le is not None and self.lt is not None):
            raise TypeError("Range takes at most one lower (ge/gt) and one upper (le/lt) bound")

    @property
    def requirement(self) -> str:
        """``"must be > 0"``, ``"must be in [0, 1]"``, ``"must be a finite number >= 0"``, ..."""
        lo = (f"[{_num(self.ge)}" if self.ge is not None else f"({_num(self.gt)}" if self.gt is not None else None)
        hi = (f"{_num(self.le)}]" if self.le is not None else f"{_num(self.lt)})" if self.lt is not None else None)
        if lo is not None and hi is not None:
            bounds = f"in {lo}, {hi}"
        elif lo is not None:
            bounds = (">= " if lo[0] == "[" else "> ") + lo[1:]
        elif hi is not None:
            bounds = ("<= " if hi[-1] == "]" else "< ") + hi[:-1]
        else:
            bounds = ""
        if self.finite:
            return f"must be a finite number {bounds}".rstrip()
        return f"must be {bounds}"

    def holds(self, v: float) -> bool:
        """Whether the number ``v`` is within the bounds."""
        return ((self.ge is None or v >= self.ge) and (self.gt is None or v > self.gt)
                and (self.le is None or v <= self.le) and (self.lt is None or v < self.lt)
                and (not self.finite or math.isfinite(v)))

    def check(self, value: Any) -> str | None:
        """None when ``value`` (a number or a list of numbers) passes, else the requirement it breaks."""
        if isinstance(value, list | tuple):
            return None if all(self.holds(v) for v in value) else "items " + self.requirement
        return None if self.holds(value) else self.requirement


@dataclass(frozen=True, init=False)
class Choice:
    """One of a fixed set of values (``Choice("huber", "cauchy", "none")``)."""

    options: tuple[Any, ...]

    def __init__(self, *options: Any) -> None:
        if not options:
            raise TypeError("Choice needs at least one option")
        object.__setattr__(self, "options", tuple(options))

    @property
    def requirement(self) -> str:
        """``"must be one of 'huber', 'cauchy', 'none'"``."""
        return "must be one of " + ", ".join(repr(o) for o in self.options)

    def check(self, value: Any) -> str | None:
        """None when ``value`` is one of the options, else the requirement."""
        return None if value in self.options else self.requirement


@dataclass(frozen=True)
class Length:
    """Number of items of a list: at least ``min``, at most ``max`` (``Length(4, 4)``: exactly 4)."""

    min: int = 1
    max: int | None = None

    @property
    def requirement(self) -> str:
        """``"must have 4 items"``, ``"must not be empty"``, ``"must have 2 to 5 items"``, ..."""
        if self.max is None:
            return "must not be empty" if self.min == 1 else f"must have at least {self.min} items"
        if self.max == self.min:
            return f"must have {self.min} item" + ("s" if self.min != 1 else "")
        return f"must have {self.min} to {self.max} items"

    def check(self, value: Any) -> str | None:
        """None when ``value`` has an accepted number of items, else the requirement."""
        n = len(value)
        return None if n >= self.min and (self.max is None or n <= self.max) else self.requirement


Constraint = Range | Choice | Length


@functools.cache
def field_types(cls: type) -> dict[str, tuple[Any, tuple[Constraint, ...]]]:
    """``{field: (type, constraints)}`` of a dataclass, its ``Annotated`` metadata split off the type."""
    hints = typing.get_type_hints(cls, include_extras=True)
    out: dict[str, tuple[Any, tuple[Constraint, ...]]] = {}
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        constraints: tuple[Constraint, ...] = ()
        if typing.get_origin(tp) is Annotated:
            tp, *meta = typing.get_args(tp)
            constraints = tuple(m for m in meta if isinstance(m, Range | Choice | Length))
        out[f.name] = (tp, constraints)
    return out


def _describe(tp: Any) -> str:
    """What a value of type ``tp`` is called in a message: ``an integer``, ``a list of numbers``, ..."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join("None" if a is type(None) else _describe(a) for a in typing.get_args(tp))
    plural = {bool: "true/false values", int: "integers", float: "numbers", str: "strings"}
    if origin is list:
        (inner,) = typing.get_args(tp) or (Any,)
        return f"a list of {plural.get(inner, 'values')}"
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a tuple of {plural.get(args[0], 'values')}"
        return f"a tuple ({', '.join(_describe(a) for a in args)})"
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
    return names.get(tp, f"an instance of {getattr(tp, '__name__', tp)}")


def _is_instance(value: Any, tp: Any) -> bool:
    """Whether ``value`` is of the field type ``tp`` (no conversion; see the module docstring)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return any(_is_instance(value, a) for a in typing.get_args(tp))
    if origin is list:
        (inner,) = typing.get_args(tp) or (Any,)
        return isinstance(value, list | tuple) and all(_is_instance(v, inner) for v in value)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return isinstance(value, tuple) and all(_is_instance(v, args[0]) for v in value)
        return (isinstance(value, tuple) and len(value) == len(args)
                and all(_is_instance(v, a) for v, a in zip(value, args, strict=True)))
    if tp is Any:
        return True
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    if isinstance(tp, type):
        return isinstance(value, tp)
    raise TypeError(f"validate: unsupported config field type {tp!r}")


def validate(obj: Any, section: str = "") -> None:
    """Check every field of the dataclass instance ``obj`` against its declared type and constraints.

    Args:
        obj: a config dataclass instance (nested config fields are checked for their type only: they were
            validated when they were made).
        section: dotted name of ``obj`` in messages (``"frontend"`` gives ``frontend.max_width ...``).

    Raises:
        FieldError: the first field (in declaration order) whose value is not accepted.
    """
    cls = type(obj)
    for name, (tp, constraints) in field_types(cls).items():
        value = getattr(obj, name)
        if not _is_instance(value, tp):
            raise FieldError(cls, section, name, f"must be {_describe(tp)}", value)
        if value is None:
            continue
        for c in constraints:
            broken = c.check(value)
            if broken is not None:
                raise FieldError(cls, section, name, broken, value)


class Validated:
    """Base of config dataclasses whose only check is `validate`: ``__post_init__`` runs it under ``SECTION``."""

    SECTION: ClassVar[str] = ""
    """Dotted name of the section in messages (``"map"`` gives ``map.voxel_m must be ...``)."""

    def __post_init__(self) -> None:
        validate(self, self.SECTION)
