"""Set values in a config.yaml by dotted key, keeping everything else — comments, order, spacing — as it was.

Every calibration (`robotd calibrate`, `calibrate-camera`) writes its result this way. The file is parsed with
PyYAML's composer, which gives each value's exact span in the text; the new value is written over that span in
YAML flow style, so a trailing comment stays where it was. A key the file does not spell out is added to its
mapping (a new line in a block mapping, `, key: value` in a flow one), creating the sections on the way. The
result is validated as `robotd run` would load it before it replaces the file.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml

from robotd.errors import ConfigError, ConfigMissing, OutputError

SIGNIFICANT_DIGITS = 7  # a calibrated focal length to 0.0001 px, a height to 0.1 µm: more than any result carries


def _flow(value: Any) -> str:
    """value as a one-line YAML flow scalar or sequence; floats rounded, always with a decimal point (PyYAML
    reads `1e-05`, without one, as a string)."""
    if isinstance(value, float):
        value = float(f"{value:.{SIGNIFICANT_DIGITS}g}")
    elif isinstance(value, (list, tuple)):
        return "[" + ", ".join(_flow(v) for v in value) + "]"
    text = yaml.safe_dump(value, default_flow_style=True, width=1 << 16)
    return text.removesuffix("\n").removesuffix("\n...").strip()


def _end(node: yaml.Node) -> int:
    """Where node's text ends. A block collection's end mark is the next token's start — past the newline and any
    comment after its last item — so it ends where its last item does."""
    if isinstance(node, (yaml.SequenceNode, yaml.MappingNode)) and not node.flow_style and node.value:
        last = node.value[-1]
        return _end(last[1] if isinstance(node, yaml.MappingNode) else last)
    return node.end_mark.index


def _child(mapping: yaml.MappingNode, key: str) -> yaml.Node | None:
    for k, v in mapping.value:
        if isinstance(k, yaml.ScalarNode) and k.value == key:
            return v
    return None


def _nested(keys: list[str], value: Any, indent: int) -> str:
    """keys[0]: … keys[-1]: value as block lines at indent, each ending in a newline."""
    pad = " " * indent
    if len(keys) == 1:
        return f"{pad}{keys[0]}: {_flow(value)}\n"
    return f"{pad}{keys[0]}:\n" + _nested(keys[1:], value, indent + 2)


def _insert(text: str, mapping: yaml.MappingNode | None, keys: list[str], value: Any) -> str:
    """text with keys (missing from mapping; None: an empty document) added to mapping."""
    if mapping is None or not mapping.value:
        if mapping is not None and mapping.flow_style:  # `{}`
            end = mapping.end_mark.index - 1
            return text[:end] + _flow({keys[0]: _as_tree(keys[1:], value)}).strip("{}") + text[end:]
        at = len(text) if mapping is None else mapping.start_mark.index
        sep = "" if at == 0 or text[at - 1] == "\n" else "\n"
        return text[:at] + sep + _nested(keys, value, 0) + text[at:]
    if mapping.flow_style:
        end = mapping.end_mark.index - 1  # the closing brace
        entry = f"{keys[0]}: {_flow(_as_tree(keys[1:], value))}"
        return text[:end].rstrip() + ", " + entry + text[end:]
    indent = mapping.value[0][0].start_mark.column
    last = _end(mapping.value[-1][1])
    # After the line the mapping's last value ends on, so that a comment on that line stays with it.
    line_end = text.find("\n", max(last - 1, 0))
    if line_end == -1:
        text, line_end = text + "\n", len(text)
    return text[: line_end + 1] + _nested(keys, value, indent) + text[line_end + 1 :]


def _as_tree(keys: list[str], value: Any) -> Any:
    for k in reversed(keys):
        value = {k: value}
    return value


def _set_one(text: str, dotted: str, value: Any, source: str) -> str:
    keys = dotted.split(".")
    try:
        node = yaml.compose(text)
    except yaml.YAMLError:
        raise ConfigError(f"{source}: is not valid YAML; fix it before writing into it") from None
    if node is None:
        return _insert(text, None, keys, value)
    for i, key in enumerate(keys):
        if not isinstance(node, yaml.MappingNode):
            where = ".".join(keys[:i]) or "(top level)"
            raise ConfigError(f"{source}: '{where}' is not a mapping, so '{dotted}' cannot be written into it")
        child = _child(node, key)
        if child is None:
            return _insert(text, node, keys[i:], value)
        node = child
    start, end = node.start_mark.index, _end(node)
    if isinstance(node, yaml.ScalarNode) and node.style is None:
        end = start + len(text[start:end].rstrip())  # a plain scalar's span may run into the line's spaces
    new = _flow(value)
    if start == end and text[start - 1 : start] == ":":  # `key:` with no value (null): `key: value`
        new = " " + new
    rest = text[end:]
    gap = len(rest) - len(rest.lstrip(" "))
    if gap and rest[gap:].startswith("#"):  # keep a trailing comment in its column where there is room
        rest = " " * max(1, gap - (len(new) - (end - start))) + rest[gap:]
    return text[:start] + new + rest


def _read(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigMissing(f"{path}: no such config file to write into; give an existing config.yaml (copy the "
                            "one in the checkout)") from None  # fmt: skip
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read it ({e})") from None


def _lookup(doc: Any, dotted: str) -> Any:
    for key in dotted.split("."):
        doc = doc[key]
    return doc


def updated_text(text: str, updates: Mapping[str, Any], source: str = "config") -> str:
    """text with every dotted key of updates set to its value; ConfigError (78) if the result is not a valid
    configuration."""
    from robotd.config import parse

    for dotted, value in updates.items():
        text = _set_one(text, dotted, value, source)
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError:
        raise ConfigError(f"{source}: would not be valid YAML after writing {', '.join(updates)}") from None
    cfg = parse(doc, source)
    effective = cfg.model_dump(mode="json")
    for dotted, value in updates.items():  # what robotd will read back is what was meant
        got = _lookup(effective, dotted)
        want = yaml.safe_load(_flow(value))
        if (list(got) if isinstance(got, (list, tuple)) else got) != want:
            raise ConfigError(f"{source}: writing {dotted} = {want!r} would read back as {got!r}")
    return text


def check_can_set(path: Path, keys: Iterable[str]) -> None:
    """Everything set_values needs, checked before long work starts: the file exists and is a valid config,
    each key can be written (with its current value, a dry run) and the file may be replaced (OutputError, 73)."""
    from robotd.config import load

    effective = load(path).model_dump(mode="json")
    keys = list(keys)
    try:
        current = {k: _lookup(effective, k) for k in keys}
    except (KeyError, TypeError):
        raise ConfigError(f"{path}: has no such setting as one of {', '.join(keys)}") from None
    updated_text(_read(path), current, str(path))
    if not os.access(path, os.W_OK):
        raise OutputError(f"cannot write {path}: permission denied; run as a user who may, or copy it first")


def set_values(path: Path, updates: Mapping[str, Any]) -> None:
    """Sets each dotted key in the config file at path to its value, keeping everything else as it was; the
    result is validated before it replaces the file (atomically when the directory allows it)."""
    text = updated_text(_read(path), updates, str(path))
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    except OSError:  # a directory we may not write (/etc/robotd) holding a file we may: write it in place
        fd, tmp = None, None
    try:
        if fd is None:
            path.write_text(text, encoding="utf-8")
            return
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        with contextlib.suppress(OSError):
            os.chmod(tmp, path.stat().st_mode & 0o7777)
        os.replace(tmp, path)
        tmp = None
    except OSError as e:
        raise OutputError(f"cannot write {path}: {e.strerror or e}") from None
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


__all__ = ["check_can_set", "set_values", "updated_text"]
