"""Config nodes into typed, checked dataclasses: the one place a YAML value becomes a Python value.

A settings class is a frozen dataclass whose field annotations say what each key holds (`int`, `float | None`,
`str`, `bool`, `dict[str, Any]`, `list[...]`, `Any`); `field(metadata={"choices": (...)})` lists the values a
key may take. `typed(cls, values, where)` builds one from a mapping: a key the class does not have, a key it
needs that the mapping lacks, or a value of another kind is a ConfigError naming `where.key` and what fits.
The defaults stay in the YAML files; nothing here fills a missing key in.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields
from typing import Any, TypeVar

from omegaconf import OmegaConf

from vidar.errors import ConfigError
from vidar.nodes import plain

T = TypeVar("T")


def as_mapping(node: Any) -> dict[str, Any]:
    """A config node (or a plain mapping, or None) as a plain dict."""
    if node is None:
        return {}
    value = plain(node) if OmegaConf.is_config(node) else node
    if not isinstance(value, Mapping):
        raise ConfigError(f"expected a mapping of settings, got {value!r}")
    return dict(value)


def typed(cls: type[T], values: Mapping[str, Any], where: str, others: bool = False, source: str | None = None) -> T:
    """`cls` built from `values`, every field checked (see the module's docstring). With `others`, keys the class
    does not have are left out rather than refused (a node whose other keys another part of vidar reads).
    `source` names the YAML file that documents the keys, for the error about an unknown one."""
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown and not others:
        documented = f" ({source})" if source else ""
        raise ConfigError(f"{where} has no key(s) {', '.join(unknown)}; its keys are: {', '.join(known)}{documented}")
    missing = [name for name in known if name not in values]
    if missing:
        raise ConfigError(f"{where} lacks {', '.join(missing)}; set {'them' if len(missing) > 1 else 'it'} in its "
                          f"YAML or on the command line ({where}.{missing[0]}=...)")
    return cls(**{name: typed_value(f"{where}.{name}", values[name], str(spec.type), spec.metadata.get("choices"))
                  for name, spec in known.items()})


def typed_value(key: str, value: Any, annotation: str, choices: tuple[Any, ...] | None = None) -> Any:
    """`value` as the annotation's kind (`int`, `float | None`, `int | float`); another kind is a ConfigError."""
    kinds = [k.strip() for k in annotation.split("|")]
    if value is None:
        if "None" in kinds or "Any" in kinds:
            return None
        raise ConfigError(f"{key} must be set (a {kinds[0]}), got null")
    result = _converted(key, value, kinds)
    if choices is not None and not any(result is c or (type(result) is type(c) and result == c) for c in choices):
        raise ConfigError(f"{key} must be one of {', '.join(map(str, choices))}, got {value!r}")
    return result


_UNFIT = object()


def _converted(key: str, value: Any, kinds: list[str]) -> Any:
    """The value as the first of `kinds` it fits (`int | float`: 10 stays an int, 7.5 a float)."""
    for kind in kinds:
        result = _as_kind(value, kind)
        if result is not _UNFIT:
            return result
    names = {"None": "null", "Any": "value"}
    wanted = " or ".join(names.get(k, "mapping" if k.startswith("dict") else "list" if k.startswith(("list", "tuple"))
                                   else k) for k in kinds)
    example = " (e.g. {name: heuristic})" if kinds[0].startswith("dict") else ""
    raise ConfigError(f"{key} must be {'an' if wanted.startswith('int') else 'a'} {wanted}{example}, got {value!r}")


def _as_kind(value: Any, kind: str) -> Any:
    """`value` as `kind`, or _UNFIT."""
    if kind == "Any":
        return value
    if kind.startswith("dict"):
        return dict(value) if isinstance(value, Mapping) else _UNFIT
    if kind.startswith(("list", "tuple")):
        if not isinstance(value, (list, tuple)):
            return _UNFIT
        return list(value) if kind.startswith("list") else tuple(value)
    if isinstance(value, bool):
        return value if kind == "bool" else _UNFIT
    if kind == "str" and isinstance(value, (str, int, float)):
        return str(value)
    if kind == "int" and (isinstance(value, int) or (isinstance(value, float) and value.is_integer())):
        return int(value)
    if kind == "float" and isinstance(value, (int, float)):
        return float(value)
    return _UNFIT
