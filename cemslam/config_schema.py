"""The configuration's two tiers, generated from the dataclasses: ``configs/default.toml`` and ``docs/configuration.md``.

Every setting is a field of `cemslam.config.Config` with its default in code. The settings a user sets
(`USER_KEYS`: input, front-end choice and resolution, keyframe policy, loops and model on or off, outputs,
threads, viewer) make ``configs/default.toml``; every setting, these included, is listed with its default and
meaning in ``docs/configuration.md`` and can be set with ``--set`` or a file. Both files are written by
``python -m cemslam.config_schema --write`` (``cemslam config`` prints the first) and a test fails when either
differs from what the code generates.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import re
import textwrap
from pathlib import Path
from typing import Any

from cemslam.config import Config, _toml_value
from cemslam.renamed_keys import renamed_keys

USER_KEYS = (
    "dataset.format", "dataset.camera", "dataset.intrinsics", "dataset.depth_scale", "dataset.topics",
    "dataset.start", "dataset.max_frames", "dataset.stride", "dataset.rgb_only", "dataset.skip_bad_frames",
    "frontend.method", "frontend.max_width", "frontend.checkpoint",
    "keyframes.enabled", "keyframes.max_translation_m", "keyframes.max_rotation_deg", "keyframes.max_frames",
    "gating.enabled", "gating.calibrate",
    "backend.incremental", "backend.final_batch",
    "loops.enabled",
    "model.enabled", "model.voxel_m",
    "eval.align", "eval.max_diff_s",
    "output.plot", "output.keyframe_marginals",
    "runtime.torch_threads", "runtime.opencv_threads", "runtime.model_process", "runtime.loop_search_thread",
    "map.kind", "map.voxel_m", "map.frame_stride",
    "mono_depth.checkpoint",
    "viewer.every", "viewer.flow", "viewer.port",
)
"""The settings in ``configs/default.toml``, in its order (sections in `Config`'s order)."""

REPO = Path(__file__).resolve().parents[1]


def _class_docs(cls: type) -> dict[str, str]:
    """Field name -> its documentation: the string literal after the field (an attribute docstring) or, failing
    that, its entry in an ``Attributes:`` section of the class docstring."""
    docs: dict[str, str] = {}
    doc = inspect.getdoc(cls) or ""
    m = re.search(r"^Attributes:\n(.*?)(?:\n\S|\Z)", doc, re.S | re.M)
    if m:
        name, lines = None, []
        for line in m.group(1).splitlines():
            hit = re.match(r"^\s{4}(\w+)(?: \([^)]*\))?: (.*)$", line)
            if hit:
                if name:
                    docs[name] = " ".join(lines)
                name, lines = hit.group(1), [hit.group(2).strip()]
            elif name and line.strip():
                lines.append(line.strip())
        if name:
            docs[name] = " ".join(lines)
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):
        return docs
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    pending: list[str] = []  # fields without a docstring of their own, documented with the next one
    for node, nxt in zip(body, [*body[1:], None], strict=True):
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        if (isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)):
            doc = " ".join(inspect.cleandoc(nxt.value.value).split())
            for name in pending:  # (an Attributes entry of their own comes first)
                docs.setdefault(name, doc)
            docs[node.target.id] = doc
            pending = []
        elif isinstance(nxt, ast.AnnAssign):
            pending.append(node.target.id)
        else:
            pending = []
    return docs


def settings(obj: Any = None, prefix: str = "") -> list[tuple[str, Any, str]]:
    """Every setting as ``(dotted key, default, documentation)``, in `Config`'s order."""
    obj = Config() if obj is None else obj
    docs = _class_docs(type(obj))
    out: list[tuple[str, Any, str]] = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            out += settings(value, f"{prefix}{f.name}.")
        else:
            out.append((f"{prefix}{f.name}", value, docs.get(f.name, "")))
    return out


def _first_sentence(doc: str, width: int = 100) -> str:
    """The first sentence of ``doc``, at most about ``width`` characters, without an unclosed parenthesis."""
    m = re.match(r"(.+?)\.(\s|$)", doc)
    text = m.group(1) if m else doc.rstrip(".")
    if len(text) > width:
        text = text[:width].rsplit(" ", 1)[0] + " ..."
    while text.count("(") > text.count(")"):
        text = text[: text.rindex("(")].rstrip(" ,;:")
    for pair in ("``", "`"):
        if text.count(pair) % 2:
            text = text[: text.rindex(pair)].rstrip(" ,;:")
    return text


def user_toml() -> str:
    """``configs/default.toml``: the `USER_KEYS` with their defaults and a comment each."""
    by_key = {k: (v, d) for k, v, d in settings()}
    missing = [k for k in USER_KEYS if k not in by_key]
    if missing:
        raise ValueError(f"USER_KEYS names settings the code lacks: {missing}")
    lines = ["# The settings a user sets, with their defaults; copy, edit and pass with --config FILE (or one at a time",
             "# with --set key=value). Every other setting, with its default and meaning: docs/configuration.md.",
             "# Generated by `python -m cemslam.config_schema --write` from the code's defaults: do not edit by hand.",
             ""]
    section = None
    for key in USER_KEYS:
        head, name = key.rsplit(".", 1)
        if head != section:
            if section is not None:
                lines.append("")
            lines.append(f"[{head}]")
            section = head
        value, doc = by_key[key]
        comment = _first_sentence(doc)
        if value is None:
            lines.append(f"# {name} = ...  # {comment} (unset by default)" if comment else f"# {name} = ...")
        else:
            lines.append(f"{name} = {_toml_value(value)}" + (f"  # {comment}" if comment else ""))
    return "\n".join(lines) + "\n"


def reference_markdown() -> str:
    """``docs/configuration.md``: every setting, its default and what it does, by section."""
    lines = ["# Configuration reference", "",
             "Every setting with its default and what it does. `configs/default.toml` holds the ones marked **user**;",
             "all can be set in a file (`--config FILE`, TOML sections as below) or with `--set section.key=value`.",
             "Generated by `python -m cemslam.config_schema --write` from the code: do not edit by hand.", ""]
    section = None
    user = set(USER_KEYS)
    for key, value, doc in settings():
        head = key.rsplit(".", 1)[0]
        if head != section:
            lines += ["", f"## `[{head}]`", "", "| key | default | |", "|---|---|---|"]
            section = head
        default = "unset" if value is None else f"`{_toml_value(value)}`"
        text = doc.replace("|", "\\|") or " "
        lines.append(f"| `{key}`{' **user**' if key in user else ''} | {default} | {text} |")
    renamed = renamed_keys(Config)
    if renamed:
        lines += ["", "## Renamed settings", "",
                  "An old key still works, in a file or with `--set`: it is read as its new key and logs a warning.",
                  "Giving both the old and the new key is an error.", "", "| old key | new key |", "|---|---|"]
        lines += [f"| `{old}` | `{new}` |" for old, new in renamed.items()]
    return "\n".join(lines).lstrip("\n") + "\n"


def outputs() -> dict[Path, str]:
    """The generated files (repository paths) and their contents."""
    return {REPO / "configs" / "default.toml": user_toml(), REPO / "docs" / "configuration.md": reference_markdown()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="write configs/default.toml and docs/configuration.md from the code")
    p.add_argument("--write", action="store_true", help="write both files (default: print default.toml)")
    args = p.parse_args(argv)
    if not args.write:
        print(user_toml(), end="")
        return 0
    for path, text in outputs().items():
        path.write_text(text, encoding="utf-8")
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
