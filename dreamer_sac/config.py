"""Typed configuration, named presets and ``--set key=value`` overrides.

One dataclass tree (:class:`Config`) holds every setting; each module receives only its own block
(``cfg.env``, ``cfg.world_model``, ``cfg.sac`` ...). Presets are named override blocks applied in
order on top of the defaults (which are the paper's values). Derived values are properties of the
blocks, never written back. Every error names the field and what is allowed, before work starts.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import typing
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any, Dict, List, Mapping, Sequence


class ConfigError(ValueError):
    """A configuration value, key, preset or override is invalid; the message names it."""


# ----------------------------------------------------------------------------- generic machinery
def _type_of(cls, name: str):
    hints = typing.get_type_hints(cls)
    return hints[name]


def _coerce(value: Any, tp, where: str) -> Any:
    """Convert ``value`` (possibly a string from the command line) to the annotated type ``tp``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union:
        non_none = [a for a in args if a is not type(None)]
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            if type(None) in args:
                return None
        return _coerce(value, non_none[0], where)
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on"):
            return True
        if isinstance(value, str) and value.lower() in ("false", "0", "no", "off"):
            return False
        if isinstance(value, int) and value in (0, 1):
            return bool(value)
        raise ConfigError(f"{where}={value!r}: expected a boolean (true/false)")
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where}={value!r}: expected an integer")
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                f = float(value.replace("_", ""))
            except ValueError:
                raise ConfigError(f"{where}={value!r}: expected an integer") from None
            if f.is_integer():
                return int(f)
        raise ConfigError(f"{where}={value!r}: expected an integer")
    if tp is float:
        if isinstance(value, bool):
            raise ConfigError(f"{where}={value!r}: expected a number")
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                raise ConfigError(f"{where}={value!r}: expected a number") from None
        raise ConfigError(f"{where}={value!r}: expected a number")
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}={value!r}: expected a string")
        return value
    if origin in (tuple, list, Sequence, typing.Sequence):
        if isinstance(value, str):
            text = value.strip()
            try:
                value = json.loads(text) if text.startswith("[") else None
            except json.JSONDecodeError:
                value = None
            if value is None:  # [a,b] / (a,b) / a,b with bare words
                value = [v.strip().strip("'\"") for v in text.strip("[]()").split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}={value!r}: expected a list")
        inner = args[0] if args else str
        items = [_coerce(v, inner, where) for v in value]
        return tuple(items) if origin is tuple else items
    return value


def config_fields(obj: Any) -> List[dataclasses.Field]:
    """The fields of a config block: its dataclass fields plus the blocks it adds at run time. A
    block with ``extra_blocks() -> {name: dataclass}`` (the top-level Config: each registered
    algorithm's own block) gets those, inserted before its field ``EXTRA_BLOCKS_BEFORE`` (else last)."""
    found = list(fields(obj))
    extra = getattr(obj, "extra_blocks", None)
    if extra is None:
        return found
    names = {f.name for f in found}
    added = []
    for name, cls in extra().items():
        if name in names:
            raise ValueError(f"config block {name!r} of a registered algorithm clashes with a field of "
                             f"{type(obj).__name__ if not isinstance(obj, type) else obj.__name__}")
        f = field(default_factory=cls)
        f.name, f.type = name, cls
        added.append(f)
    before = getattr(obj, "EXTRA_BLOCKS_BEFORE", None)
    at = next((i for i, f in enumerate(found) if f.name == before), len(found))
    return found[:at] + added + found[at:]


def set_path(cfg: Any, dotted: str, value: Any) -> None:
    """Set ``cfg.a.b = value`` with type coercion; unknown keys raise ConfigError listing the known ones."""
    parts = dotted.split(".")
    obj = cfg
    for i, part in enumerate(parts):
        names = [f.name for f in config_fields(obj)]
        if part not in names:
            where = ".".join(parts[:i]) or "the top level"
            raise ConfigError(f"unknown config key {dotted!r}: {part!r} is not in {where}; known keys: {names}")
        if i == len(parts) - 1:
            current = getattr(obj, part)
            if is_dataclass(current):
                if not isinstance(value, Mapping):
                    raise ConfigError(f"{dotted} is a config block; set its fields, e.g. {dotted}.<field>=...")
                for k, v in value.items():
                    set_path(current, k, v)
            else:
                setattr(obj, part, _coerce(value, _type_of(type(obj), part), dotted))
        else:
            obj = getattr(obj, part)
            if not is_dataclass(obj):
                raise ConfigError(f"unknown config key {dotted!r}: {'.'.join(parts[:i + 1])} is not a block")


def apply_overrides(cfg: Any, overrides: Mapping[str, Any], prefix: str = "") -> None:
    """Apply a (possibly nested) mapping of overrides in place."""
    for key, value in overrides.items():
        dotted = f"{prefix}{key}"
        try:
            target = cfg
            for part in dotted.split("."):
                target = getattr(target, part)
            is_block = is_dataclass(target)
        except AttributeError:
            is_block = False
        if is_block and isinstance(value, Mapping):
            apply_overrides(cfg, value, prefix=dotted + ".")
        else:
            set_path(cfg, dotted, value)


def parse_set_args(items: Sequence[str]) -> Dict[str, str]:
    """``["a.b=1", "c=x"]`` -> ``{"a.b": "1", "c": "x"}``."""
    out: Dict[str, str] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value, e.g. --set dreamer_sac.horizon=10")
        key, value = item.split("=", 1)
        out[key.strip()] = value.strip()
    return out


def to_dict(cfg: Any) -> Dict[str, Any]:
    """The config tree as plain data: ``dataclasses.asdict`` over the fields of :func:`config_fields`."""
    if getattr(cfg, "extra_blocks", None) is None:
        return dataclasses.asdict(cfg)
    out: Dict[str, Any] = {}
    for f in config_fields(cfg):
        value = getattr(cfg, f.name)
        out[f.name] = to_dict(value) if is_dataclass(value) else copy.deepcopy(value)
    return out


def describe_fields(cls, prefix: str = "") -> List[str]:
    """One line per leaf field: ``key (type, default) help [choices]`` for ``--help`` listings."""
    lines: List[str] = []
    obj = cls() if isinstance(cls, type) else cls
    for f in config_fields(obj):
        value = getattr(obj, f.name)
        if is_dataclass(value):
            lines.extend(describe_fields(value, prefix=f"{prefix}{f.name}."))
            continue
        help_text = f.metadata.get("help", "")
        choices = f.metadata.get("choices")
        extra = f" choices={list(choices)}" if choices else ""
        if f.metadata.get("range"):
            extra += f" range: {f.metadata['range']}"
        lines.append(f"{prefix}{f.name} = {value!r}  {help_text}{extra}")
    return lines


# ----------------------------------------------------------------------------- validation
def _in_range(value: Any, spec: str) -> bool:
    """Whether ``value`` satisfies ``spec``: a comparison (``">= 1"``, ``"> 0"``, ``"<= 1"``) or an
    interval (``"[0, 1]"``, ``"(0, 1]"``, ``"[0, 1)"``, ``"(0, 1)"``)."""
    spec = spec.strip()
    for op in (">=", "<=", ">", "<"):
        if spec.startswith(op):
            bound = float(spec[len(op):])
            return {">=": value >= bound, "<=": value <= bound, ">": value > bound, "<": value < bound}[op]
    if spec[0] in "[(" and spec[-1] in "])":
        low, high = (float(x) for x in spec[1:-1].split(","))
        above = value >= low if spec[0] == "[" else value > low
        below = value <= high if spec[-1] == "]" else value < high
        return above and below
    raise ValueError(f"bad range spec {spec!r}")


def check_fields(cfg: Any, prefix: str = "") -> None:
    """Check every field of the dataclass ``cfg`` against its metadata, the one validation style
    of the config blocks; the first violation is a one-line :class:`ConfigError` naming the field
    (``<prefix>.<field>``, default the block's ``CONFIG_BLOCK`` or class name) and what is allowed.

    Metadata keys: ``choices`` (the allowed values; with ``"multiple": True`` the value is a
    sequence that must be a subset of them without repeats) and ``range`` (a comparison such as
    ``">= 1"`` / ``"> 0"`` or an interval such as ``"(0, 1]"``). ``None`` passes a range (an
    optional field). Checks that relate two fields stay in the block's ``validate``.
    """
    prefix = prefix or getattr(cfg, "CONFIG_BLOCK", type(cfg).__name__)
    for f in fields(cfg):
        value, where = getattr(cfg, f.name), f"{prefix}.{f.name}"
        choices = f.metadata.get("choices")
        if choices is not None:
            if f.metadata.get("multiple"):
                if not isinstance(value, (list, tuple)) or any(v not in choices for v in value) \
                        or len(set(value)) != len(value):
                    raise ConfigError(f"{where}={value!r}: allowed values are subsets (no repeats) of {list(choices)}")
            elif value not in choices:
                raise ConfigError(f"{where}={value!r}: allowed values are {list(choices)}")
        spec = f.metadata.get("range")
        if spec is not None and value is not None:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{where}={value!r}: expected a number {spec}")
            if not _in_range(value, spec):
                what = spec if spec[0] in "<>" else f"in {spec}"
                raise ConfigError(f"{where}={value!r}: must be {what}")
