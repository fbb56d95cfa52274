"""Renamed config keys: a setting's old dotted key keeps working, read as its new key with a warning.

A config dataclass lists the keys renamed under it in a class attribute, old dotted key -> new dotted key, both
relative to the class (so the table travels with the class wherever it is mounted)::

    @dataclass
    class OdometryConfig:
        RENAMED_KEYS: ClassVar[dict[str, str]] = {"flow_source": "method"}

`renamed_keys` collects the tables of a config and of its nested sections as full dotted keys
(``frontend.flow_source -> frontend.method``); `move_renamed` moves the old keys of one source of settings (a TOML
file, one ``--set``) to their new keys before `cemslam.config` merges it, and refuses a source that gives both.
Renames are of single settings (leaf keys), not of whole sections.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

from cemslam.errors import ConfigError
from cemslam.validation import field_types

__all__ = ["both_given_error", "move_renamed", "renamed_keys", "warn_renamed"]

log = logging.getLogger(__name__)


def _field_path(cls: type, key: str) -> bool:
    """Whether dotted ``key`` names a setting (a field that is no config section) of config dataclass ``cls``."""
    head, _, rest = key.partition(".")
    types_ = field_types(cls)
    if head not in types_:
        return False
    tp = types_[head][0]
    if rest:
        return dataclasses.is_dataclass(tp) and _field_path(tp, rest)
    return not dataclasses.is_dataclass(tp)


def renamed_keys(cls: type, prefix: str = "") -> dict[str, str]:
    """Every renamed key of config dataclass ``cls`` and its sections: full old dotted key -> full new dotted key.

    Each section's ``RENAMED_KEYS`` is prefixed by where it is mounted (``frontend.``), in field order.

    Raises:
        ValueError: a table's new key is no setting of its class, or its old key still is one (a bug in the table).
    """
    out: dict[str, str] = {}
    for old, new in getattr(cls, "RENAMED_KEYS", {}).items():
        if not _field_path(cls, new):
            raise ValueError(f"{cls.__name__}.RENAMED_KEYS: {new!r} is not a setting of {cls.__name__}")
        if _field_path(cls, old):
            raise ValueError(f"{cls.__name__}.RENAMED_KEYS: {old!r} is still a setting of {cls.__name__}")
        out[prefix + old] = prefix + new
    for name, (tp, _) in field_types(cls).items():
        if dataclasses.is_dataclass(tp):
            out.update(renamed_keys(tp, f"{prefix}{name}."))
    return out


def _lookup(data: dict[str, Any], key: str) -> tuple[dict[str, Any], str] | None:
    """The table holding dotted ``key`` in nested ``data`` and its last part, or None when ``key`` is not there."""
    *parents, last = key.split(".")
    node: Any = data
    for part in parents:
        node = node.get(part) if isinstance(node, dict) else None
    return (node, last) if isinstance(node, dict) and last in node else None


def both_given_error(old: str, new: str, source: str) -> ConfigError:
    """The one-line error for a source of settings that gives a renamed key under both its names."""
    return ConfigError(f"{source}: {old!r} is the old name of {new!r}; give only {new!r}")


def move_renamed(table: dict[str, str], data: dict[str, Any], source: str) -> list[tuple[str, str]]:
    """Move every old key of ``table`` present in ``data`` (nested tables, changed in place) to its new key.

    Args:
        table: old dotted key -> new dotted key (`renamed_keys`).
        data: the settings of one source, as nested tables (a parsed TOML file, one parsed ``--set``).
        source: what ``data`` came from, for the error message (a file name, ``--set``).

    Returns:
        The ``(old, new)`` pairs moved, in ``table``'s order.

    Raises:
        ConfigError: ``data`` gives both the old and the new key of a rename.
    """
    moved = []
    for old, new in table.items():
        hit = _lookup(data, old)
        if hit is None:
            continue
        if _lookup(data, new) is not None:
            raise both_given_error(old, new, source)
        node, last = hit
        value = node.pop(last)
        parts = old.split(".")[:-1]
        while parts and _empty(data, parts):  # (a table left empty by the move goes too)
            _remove(data, parts)
            parts = parts[:-1]
        target: dict[str, Any] = data
        *parents, last_new = new.split(".")
        for part in parents:
            target = target.setdefault(part, {})
        target[last_new] = value
        moved.append((old, new))
    return moved


def _empty(data: dict[str, Any], parts: list[str]) -> bool:
    """Whether the table at path ``parts`` of ``data`` exists and is empty."""
    node: Any = data
    for part in parts:
        node = node.get(part) if isinstance(node, dict) else None
    return node == {}


def _remove(data: dict[str, Any], parts: list[str]) -> None:
    """Delete the entry at path ``parts`` of ``data``."""
    node = data
    for part in parts[:-1]:
        node = node[part]
    del node[parts[-1]]


def warn_renamed(old: str, new: str, source: str) -> None:
    """Log the one warning for a renamed key ``old`` read as ``new`` from ``source``."""
    log.warning("%s: config key %r is renamed %r; read as %r (the old name will go)", source, old, new, new)
