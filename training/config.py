"""Typed training configs: nested dataclasses loaded from YAML/JSON plus dotted ``key.sub=value`` overrides.

``load_config(TrainConfig, "training/configs/pretext-cpu.yaml", ["optim.lr=1e-4", "model.backbone=small"])``
builds the dataclass tree, converting each value to the field's annotated type, and raises
:class:`~training.errors.ConfigError` naming the key for unknown keys or bad values. The resolved
config is what goes into run directories and checkpoints (:func:`to_dict`).

Renamed keys keep working: a config class lists ``RENAMED = {"old.key": "new.key"}`` and
:func:`migrate_keys` moves an old key to its new name with a one-line warning, in a YAML file, in
``key=value`` overrides and in a run's saved config (``from_dict`` migrates, so ``--resume`` and old run
directories and checkpoints load). Old and new key in the same source is a :class:`ConfigError`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from training.errors import ConfigError

T = TypeVar("T")

log = logging.getLogger(__name__)


def renamed_keys(cls: Any) -> dict[str, str]:
    """``{old dotted key: new dotted key}`` of config class ``cls`` (its ``RENAMED`` class attribute)."""
    return dict(getattr(cls, "RENAMED", {}))


def _pop_path(data: dict[str, Any], parts: list[str]) -> tuple[bool, Any]:
    node = data
    for p in parts[:-1]:
        node = node.get(p)
        if not isinstance(node, dict):
            return False, None
    if parts[-1] not in node:
        return False, None
    return True, node.pop(parts[-1])


def _has_path(data: dict[str, Any], parts: list[str]) -> bool:
    node: Any = data
    for p in parts:
        if not isinstance(node, dict) or p not in node:
            return False
        node = node[p]
    return True


def migrate_keys(cls: Any, data: dict[str, Any], source: str = "config") -> dict[str, Any]:
    """Rename ``cls``'s old keys in nested ``data`` (in place) to their new names, warning once per key.

    ``source`` names where the keys came from (a file, "overrides", a checkpoint) in the warning and in
    the :class:`ConfigError` raised when the old and the new key are both present.
    """
    for old, new in renamed_keys(cls).items():
        old_parts, new_parts = old.split("."), new.split(".")
        if not _has_path(data, old_parts):
            continue
        if _has_path(data, new_parts):
            raise ConfigError(f"{source}: both {old!r} (the old name) and {new!r} are set; keep only {new!r}")
        _, value = _pop_path(data, old_parts)
        node = data
        for p in new_parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{source}: {old!r} is now {new!r}, but {p!r} there is not a section")
        node[new_parts[-1]] = value
        log.warning("config key %s is renamed %s (%s): migrated; please use the new name", old, new, source)
    return data


def migrate_overrides(cls: Any, overrides: list[str]) -> list[str]:
    """``key=value`` overrides with ``cls``'s old keys renamed (a warning each; old + new key -> ConfigError)."""
    table = renamed_keys(cls)
    keys = [item.split("=", 1)[0].strip().lstrip("-") for item in overrides]
    out = []
    for item, key in zip(overrides, keys, strict=True):
        new = table.get(key)
        if new is None or "=" not in item:
            out.append(item)
            continue
        if new in keys:
            raise ConfigError(f"overrides: both {key!r} (the old name) and {new!r} are set; keep only {new!r}")
        log.warning("config key %s is renamed %s (overrides): migrated; please use the new name", key, new)
        out.append(f"{new}={item.split('=', 1)[1]}")
    return out


def to_dict(cfg: Any) -> dict[str, Any]:
    """Dataclass tree -> plain JSON-able dict."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def from_dict(cls: type[T], data: dict[str, Any], prefix: str = "", source: str = "saved config") -> T:
    """Build dataclass ``cls`` from a nested dict, converting to annotated types; unknown keys are errors.

    At the top level (``prefix == ""``) old key names are migrated first (:func:`migrate_keys`, on a copy).
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'config'}: expected a mapping, got {type(data).__name__}")
    if not prefix and renamed_keys(cls):
        data = migrate_keys(cls, json.loads(json.dumps(data, default=str)), source)
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown config key(s) {[prefix + k for k in unknown]}; known: {sorted(names)}")
    kwargs = {k: _convert(hints[k], v, prefix + k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{prefix or 'config'}: {exc}") from None


def _convert(tp: Any, value: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, key + ".")
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, value, key)
            except ConfigError:
                continue
        raise ConfigError(f"{key}: {value!r} does not fit {tp}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{key}: must be one of {list(args)}, got {value!r}")
        return value
    if origin in (tuple, list):
        if isinstance(value, str):
            value = [v for v in value.strip("()[]").split(",") if v.strip()]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}")
            return tuple(_convert(a, v, key) for a, v in zip(args, value, strict=True))
        inner = args[0] if args else Any
        out = [_convert(inner, v, key) for v in value]
        return tuple(out) if origin is tuple else out
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping")
        return dict(value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{key}: expected true/false, got {value!r}")
    if tp in (int, float):
        try:
            if tp is int and isinstance(value, float) and not value.is_integer():
                raise ValueError
            return tp(value) if not isinstance(value, str) else tp(float(value)) if tp is float else int(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: expected {tp.__name__}, got {value!r}") from None
    if tp is str:
        if not isinstance(value, str | int | float):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return str(value)
    return value


def config_diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """``["key: old (checkpoint) vs new (now)", ...]`` for the leaves where two config dicts differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for k in sorted(set(a) | set(b)):
            out += config_diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix.rstrip('.')}: {a!r} (checkpoint) vs {b!r} (now)"]


def _parse_scalar(text: str) -> Any:
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``a.b.c=value`` strings (values parsed as YAML scalars) to a nested dict, in place."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key.sub=value")
        key, raw = item.split("=", 1)
        parts = key.strip().lstrip("-").split(".")
        node = data
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r}: {p!r} is not a section")
        node[parts[-1]] = _parse_scalar(raw)
    return data


#: The configs that ship inside the package (found from any install, not only a source checkout).
PACKAGED_CONFIGS = Path(__file__).resolve().parent / "configs"


def packaged_config_names() -> list[str]:
    """Names ``--config`` accepts without a path, e.g. ``pretext-cpu``."""
    return sorted(p.stem for p in PACKAGED_CONFIGS.glob("*.yaml"))


def resolve_config_path(path: Path | str) -> Path:
    """A config file path, or the name of a packaged config (``pretext-cpu`` or ``pretext-cpu.yaml``)."""
    p = Path(path)
    if p.is_file():
        return p
    if len(p.parts) == 1:  # a bare name: look among the packaged configs
        packaged = PACKAGED_CONFIGS / (p.name if p.suffix in (".yaml", ".yml") else f"{p.name}.yaml")
        if packaged.is_file():
            return packaged
        raise ConfigError(
            f"config {str(path)!r} is neither a file nor a packaged config (packaged: {', '.join(packaged_config_names())})"
        )
    raise ConfigError(f"config file {p} does not exist")


def read_config_file(path: Path | str | None) -> dict[str, Any]:
    """YAML or JSON file -> dict (``None`` -> empty)."""
    if path is None:
        return {}
    import yaml

    p = resolve_config_path(path)
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {p} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {p} must hold a mapping at the top level")
    return data


def print_config(cfg: Any) -> None:
    """The resolved config as YAML on stdout (``--print-config``): what a run with these arguments uses."""
    import yaml

    print(yaml.safe_dump(to_dict(cfg), sort_keys=False), end="")


def load_config(cls: type[T], path: Path | str | None = None, overrides: list[str] | None = None) -> T:
    """File + overrides -> dataclass ``cls`` (old key names in either migrated, with a warning)."""
    data = migrate_keys(cls, read_config_file(path), f"config file {path}" if path is not None else "config")
    data = apply_overrides(data, migrate_overrides(cls, list(overrides or [])))
    return from_dict(cls, data)
