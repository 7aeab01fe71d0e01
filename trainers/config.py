"""Typed configuration: YAML → dataclass tree, ``--set dotted.key=value`` overrides, strict keys.

Each config kind is a dataclass whose fields (and nested dataclasses) are the only valid keys; an unknown key
raises ValueError listing the valid ones. Values are checked against the field types (ints widen to floats,
lists become tuples). The resolved config is written beside every run.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from greenhouse_vision.resources import find_config

__all__ = ["load_config", "from_dict", "to_dict", "apply_overrides", "save_config", "config_digest", "ConfigError"]

T = TypeVar("T")


class ConfigError(ValueError):
    """A config that does not match its schema."""


def _strip_optional(annotation):
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return annotation, False


def _convert(value: Any, annotation, where: str):
    annotation, optional = _strip_optional(annotation)
    if value is None:
        if optional or annotation is Any:
            return None
        raise ConfigError(f"{where}: null is not allowed (expected {getattr(annotation, '__name__', annotation)})")
    if annotation is Any:
        return value
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping for {annotation.__name__}, got {type(value).__name__}")
        return from_dict(annotation, value, where)
    origin = typing.get_origin(annotation)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__} {value!r}")
        args = typing.get_args(annotation)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
            items = [_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        else:
            inner = args[0] if args else Any
            items = [_convert(v, inner, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
        _, inner = typing.get_args(annotation) or (str, Any)
        return {str(k): _convert(v, inner, f"{where}.{k}") for k, v in value.items()}
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return str(value)
    return value


def from_dict(schema: type[T], data: dict, where: str = "config") -> T:
    """Build dataclass ``schema`` from a mapping; unknown keys raise ConfigError listing the valid keys."""
    hints = typing.get_type_hints(schema)
    names = [f.name for f in dataclasses.fields(schema)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        hints_text = "".join(
            f" (did you mean {', '.join(repr(c) for c in close)} for {key!r}?)"
            for key in unknown
            if (close := difflib.get_close_matches(str(key), names, n=2, cutoff=0.6))
        )
        raise ConfigError(f"{where}: unknown key(s) {unknown}{hints_text}; valid keys: {names}")
    kwargs = {name: _convert(data[name], hints[name], f"{where}.{name}") for name in names if name in data}
    try:
        return schema(**kwargs)
    except TypeError as error:
        raise ConfigError(f"{where}: {error}") from error


def to_dict(config) -> dict:
    """Dataclass tree → plain dict (tuples become lists), for YAML/JSON."""

    def plain(value):
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(config)


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``dotted.key=value`` overrides (values parsed as YAML: ``3``, ``0.5``, ``true``, ``[1, 2]``)."""
    data = json.loads(json.dumps(data))  # deep copy of plain data
    for override in overrides or []:
        if "=" not in override:
            raise ConfigError(f"override {override!r} must look like dotted.key=value")
        key, raw = override.split("=", 1)
        parts = key.strip().split(".")
        node = data
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {override!r}: {part!r} is not a mapping")
        try:
            node[parts[-1]] = yaml.safe_load(raw)
        except yaml.YAMLError as error:
            raise ConfigError(f"override {override!r}: its value is not valid YAML ({_yaml_problem(error)})") from None
    return data


def read_yaml(path: str | Path):
    """A YAML file's data ({} when empty); a syntax error (a tab, an unclosed bracket) is a `ConfigError` naming
    the file, line and column."""
    try:
        return yaml.safe_load(Path(path).read_text()) or {}
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML: {_yaml_problem(error)}") from None


def _yaml_problem(error: yaml.YAMLError) -> str:
    """A YAML error in one line: what, and where (line and column, 1-based)."""
    mark = getattr(error, "problem_mark", None)
    what = getattr(error, "problem", None) or str(error).splitlines()[0]
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    hint = "; YAML indents with spaces, never tabs" if "\t" in str(error) or "tab" in str(what) else ""
    return f"{what}{where}{hint}"


def load_config(path: str | Path, schema: type[T], overrides: list[str] | None = None) -> T:
    """Read YAML ``path``, apply ``overrides`` and validate against ``schema``."""
    path = find_config(path)
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping")
    return from_dict(schema, apply_overrides(data, overrides or []), where=path.name)


def config_digest(config) -> str:
    """Short, stable hash of a resolved config."""
    return hashlib.sha1(json.dumps(to_dict(config), sort_keys=True).encode()).hexdigest()[:12]


def save_config(config, folder: str | Path, name: str = "config.yaml") -> Path:
    """Write the resolved config to ``folder/name``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    partial = folder / f".{name}.partial"  # written whole, then renamed: a crash never leaves half a config
    partial.write_text(yaml.safe_dump(to_dict(config), sort_keys=False))
    partial.replace(path)
    return path
