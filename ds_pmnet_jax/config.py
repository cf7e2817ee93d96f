"""Configs as frozen dataclasses: loading ``configs/*.py``, dotted overrides, and JSON round trips.

A config file is a Python file with a ``get_config()`` that returns a (nested) frozen
dataclass. Frozen dataclasses are hashable, so a model config can be a static argument of a
jitted function, and every number is a visible, typed config value.

Command-line overrides use dotted paths, e.g. ``model.m0=32`` or
``model.perturbation_range=(0.0, 2.0, 2.0, 1.0)``; values are parsed with ``ast.literal_eval`` (a
bare word stays a string) and checked against the type of the value they replace.

Renamed fields: a config class lists the fields it renamed as a class variable ``RENAMED:
ClassVar[dict] = {"old_name": "new_name"}``. Saved configs (``config.json``, ``model_config.json``,
the ``settings`` of evaluate's per-view records) and command-line overrides may still use an old
name: :func:`from_dict` and the overrides read it as the new one (giving both is an error), and
:func:`upgrade` renames the keys of a saved :func:`to_dict` tree before it is compared with a
current one.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
import json
import pathlib
from collections.abc import Iterable
from typing import Any


def load_config(path: str | pathlib.Path, overrides: Iterable[str] = ()) -> Any:
    """Import a config file, call its ``get_config()``, and apply ``overrides``.

    Raises:
      ValueError: the file is missing, has no ``get_config``, or an override is invalid.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: config file not found")
    spec = importlib.util.spec_from_file_location(f"ds_pmnet_config_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ValueError(f"{path}: a config file must define get_config()")
    return apply_overrides(module.get_config(), overrides)


def _parse_value(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _coerce(value: Any, current: Any, where: str) -> Any:
    """Check ``value`` against the type of ``current``; ints may stand for floats, lists for tuples."""
    if current is None or value is None:
        return value
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected a bool (True/False), got {value!r}")
        return value
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(current, tuple) and isinstance(value, (list, tuple)):
        if current and len(value) == len(current):
            return tuple(_coerce(v, c, f"{where}[{i}]") for i, (v, c) in enumerate(zip(value, current)))
        return tuple(value)
    if isinstance(current, tuple):  # a scalar where a tuple is expected: say which, with an example
        example = f", e.g. {current}" if current else ", e.g. (5,) or ()"
        raise ValueError(f"{where}: expected a tuple{example}, got {value!r}")
    if isinstance(current, (int, float, str)) and not isinstance(value, type(current)):
        raise ValueError(f"{where}: expected {type(current).__name__}, got {value!r}")
    return value


def apply_override(cfg: Any, item: str) -> Any:
    """Return ``cfg`` with one ``dotted.path=value`` override applied (the input is unchanged)."""
    return apply_overrides(cfg, [item])


def apply_overrides(cfg: Any, items: Iterable[str]) -> Any:
    """Apply ``dotted.path=value`` overrides together: each config section is rebuilt once, so
    a section's validation sees all of its new values at the same time (``height=None
    width=None``)."""
    tree: dict = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"override {item!r}: expected the form dotted.path=value")
        key, text = item.split("=", 1)
        node = tree
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"override {item!r}: {part!r} is set as a value and as a section")
        node[parts[-1]] = (item, text.strip())
    return _rebuild(cfg, tree, "")


def _rebuild(node: Any, tree: dict, trail: str) -> Any:
    if not tree:
        return node
    if not dataclasses.is_dataclass(node):
        item = next(iter(_leaves(tree)))
        raise ValueError(f"override {item!r}: {trail or 'config'} is not a config section")
    fields = {f.name for f in dataclasses.fields(node)}
    changes = {}
    for name, sub in _current_names(type(node), tree, where=f"overrides of {trail or 'config'}").items():
        here = f"{trail}.{name}" if trail else name
        if name not in fields:
            item = sub[0] if isinstance(sub, tuple) else next(iter(_leaves(sub)))
            raise ValueError(f"override {item!r}: unknown key {here!r}; known: {sorted(fields)}")
        current = getattr(node, name)
        if isinstance(sub, tuple):
            changes[name] = _coerce(_parse_value(sub[1]), current, here)
        else:
            changes[name] = _rebuild(current, sub, here)
    return dataclasses.replace(node, **changes)


def _leaves(tree: dict):
    for value in tree.values():
        if isinstance(value, tuple):
            yield value[0]
        else:
            yield from _leaves(value)


def to_dict(cfg: Any) -> Any:
    """Nested plain dict/list form of a config (for JSON), with a ``__class__`` tag per section."""
    if dataclasses.is_dataclass(cfg):
        out = {"__class__": f"{type(cfg).__module__}.{type(cfg).__qualname__}"}
        out.update({f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)})
        return out
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    return cfg


def flatten(tree: Any, prefix: str = "") -> dict:
    """A nested dict (e.g. :func:`to_dict` output) as ``{"a.b": leaf}``: how a difference
    between two configs is named."""
    if not isinstance(tree, dict):
        return {prefix: tree}
    out = {}
    for k, v in tree.items():
        out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def renamed_fields(cls: type) -> dict[str, str]:
    """``{old_name: new_name}`` of the fields ``cls`` renamed (its ``RENAMED`` class variable)."""
    renamed = dict(getattr(cls, "RENAMED", None) or {})
    clash = set(renamed) & {f.name for f in dataclasses.fields(cls)}
    if clash:
        raise TypeError(f"{cls.__name__}.RENAMED: {sorted(clash)} are current field names too")
    return renamed


def _current_names(cls: type, data: dict, where: str | None = None) -> dict:
    """``data`` with the old field names of ``cls`` (:func:`renamed_fields`) replaced by the new
    ones, in place of the old keys. Raises ``ValueError`` when an old and its new name are both there."""
    renamed = renamed_fields(cls)
    for old, new in renamed.items():
        if old in data and new in data:
            raise ValueError(f"{where or cls.__name__}: both {old!r} and {new!r} are given; {old!r} is the old "
                             f"name of {new!r}, give {new!r} only")
    return {renamed.get(k, k): v for k, v in data.items()}


def _rename_sections(tree: Any, rename) -> Any:
    """``tree`` with ``rename(cls, section)`` applied to each dict tagged with the ``__class__``
    of a dataclass ``cls`` (innermost first); sections of a class that no longer imports are
    left as they are. The input is unchanged."""
    if isinstance(tree, list):
        return [_rename_sections(v, rename) for v in tree]
    if not isinstance(tree, dict):
        return tree
    out = {k: _rename_sections(v, rename) for k, v in tree.items()}
    name = out.get("__class__")
    if isinstance(name, str):
        try:
            cls = _resolve_class(name)
        except (ImportError, AttributeError, ValueError):
            return out
        if dataclasses.is_dataclass(cls):
            out = rename(cls, out)
    return out


def upgrade(tree: Any) -> Any:
    """A saved :func:`to_dict` tree (or a dict holding some, like evaluate's per-view
    ``settings``) with the current field names: in each section tagged with a ``__class__``, the
    old names of that class's renamed fields become the new ones (:func:`renamed_fields`), so the
    tree compares equal, key by key, with a current :func:`to_dict` of the same values. The input
    is unchanged.

    Raises:
      ValueError: a section holds an old name and its new name both.
    """
    return _rename_sections(tree, _current_names)


def _first_names(cls: type, section: dict) -> dict:
    first: dict[str, str] = {}
    for old, new in renamed_fields(cls).items():
        first.setdefault(new, old)
    return {first.get(k, k): v for k, v in section.items()}


def original_names(tree: Any) -> Any:
    """A :func:`to_dict` tree with each renamed field under its old name (the first listed in
    ``RENAMED``): the inverse of :func:`upgrade`, for digests of a config that must not change
    when a field is renamed (``evaluate.results_fingerprint``)."""
    return _rename_sections(tree, _first_names)


def from_dict(cls: type, data: dict) -> Any:
    """Rebuild a dataclass of type ``cls`` from :func:`to_dict` output (lists become tuples).

    An old name of a renamed field (:func:`renamed_fields`) is read as the new one.
    """
    data = _current_names(cls, data)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value = data[f.name]
        if isinstance(value, dict) and "__class__" in value:
            kwargs[f.name] = from_dict(_resolve_class(value["__class__"]), value)
        elif isinstance(value, list):
            kwargs[f.name] = _to_tuple(value)
        else:
            kwargs[f.name] = value
    unknown = set(data) - {f.name for f in dataclasses.fields(cls)} - {"__class__"}
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown keys {sorted(unknown)}")
    return cls(**kwargs)


def _to_tuple(value):
    return tuple(_to_tuple(v) if isinstance(v, list) else v for v in value)


def _resolve_class(name: str) -> type:
    module_name, _, qual = name.rpartition(".")
    module = importlib.import_module(module_name)
    obj = module
    for part in qual.split("."):
        obj = getattr(obj, part)
    return obj


def save_json(cfg: Any, path: str | pathlib.Path) -> None:
    """Write the resolved config as JSON (what a workdir keeps beside its checkpoints)."""
    pathlib.Path(path).write_text(json.dumps(to_dict(cfg), indent=2, sort_keys=False) + "\n")


def load_json(path: str | pathlib.Path) -> Any:
    """Read a config written by :func:`save_json`."""
    data = json.loads(pathlib.Path(path).read_text())
    return from_dict(_resolve_class(data["__class__"]), data)
