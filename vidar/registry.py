"""The plugin registry: the one place that reads the entry points of backbones, IDMs, rerankers, policies,
embodiments and episode generators (what `data.generate.kind` names).

Listing reads names from package metadata without importing plugin code; a plugin is imported
only when it is chosen, and a plugin that fails to import breaks only itself.
"""

from __future__ import annotations

import fnmatch
import importlib
import importlib.util
import logging
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

from vidar.errors import PluginError

log = logging.getLogger(__name__)

GROUPS: dict[str, str] = {
    "backbone": "vidar.backbones",
    "idm": "vidar.idms",
    "reranker": "vidar.rerankers",
    "policy": "vidar.policies",
    "embodiment": "vidar.embodiments",
    "generator": "vidar.generators",
}
"""Config group name -> entry-point group."""

@dataclass(frozen=True)
class Entry:
    """One registered plugin, as read from package metadata."""

    kind: str
    name: str
    value: str
    distribution: str
    version: str

    @property
    def module(self) -> str:
        return self.value.split(":", 1)[0].strip()

    @property
    def top_level_package(self) -> str:
        return self.module.split(".", 1)[0]


def _group(kind: str) -> str:
    if kind not in GROUPS:
        raise PluginError(f"unknown plugin kind '{kind}'; choose one of: {', '.join(GROUPS)}")
    return GROUPS[kind]


def entries(kind: str) -> dict[str, Entry]:
    """All entries of one kind, by name, deduplicated (stale editable installs list one twice)."""
    found: dict[str, Entry] = {}
    for ep in metadata.entry_points(group=_group(kind)):
        dist = getattr(ep, "dist", None)
        entry = Entry(
            kind=kind,
            name=ep.name,
            value=ep.value,
            distribution=dist.metadata["Name"] if dist is not None else "<unknown>",
            version=dist.version if dist is not None else "?",
        )
        previous = found.get(ep.name)
        if previous is None:
            found[ep.name] = entry
        elif previous.value != entry.value:
            log.warning(
                "%s '%s' is registered twice (%s from %s, %s from %s); using the first",
                kind, ep.name, previous.value, previous.distribution, entry.value, entry.distribution,
            )
    return dict(sorted(found.items()))


def list_names(kind: str, pattern: str = "*") -> list[str]:
    """Registered names of one kind matching an fnmatch pattern, sorted."""
    return [name for name in entries(kind) if fnmatch.fnmatch(name, pattern)]


def get_entry(kind: str, name: str) -> Entry:
    """The entry called `name`, or a one-line error listing the available names."""
    known = entries(kind)
    if name not in known:
        available = ", ".join(known) or "(none installed)"
        raise PluginError(f"unknown {kind} '{name}'; available: {available}")
    return known[name]


def describe(obj: Any, kind: str) -> str:
    """How an error names a plugin object: its entry point and distribution when `builders.create_plugin` built it
    (the `plugin_entry` it records), else its class."""
    entry = getattr(obj, "plugin_entry", None)
    if entry is None:
        return f"{kind} {type(obj).__name__}"
    return f"{kind} '{entry.name}' from distribution '{entry.distribution}'"


def import_object(path: str) -> Any:
    """What `package.module:attribute.sub` names, imported (the module itself without `:`): the one reader of
    such paths (entry-point values, `policy.name=pkg.mod:factory`, `policy_factory`, the CLI's commands)."""
    module_name, _, attribute = path.partition(":")
    obj: Any = importlib.import_module(module_name.strip())
    for part in filter(None, attribute.strip().split(".")):
        obj = getattr(obj, part)
    return obj


def load(kind: str, name: str) -> Any:
    """Import and return the object registered as `name` (a class or factory)."""
    entry = get_entry(kind, name)
    try:
        obj = import_object(entry.value)
    except Exception as exc:  # a broken plugin must break only itself, with its cause named
        raise PluginError(
            f"{kind} '{name}' from distribution '{entry.distribution}' failed to load "
            f"({entry.value}): {type(exc).__name__}: {exc}"
        ) from exc
    return obj


def create(kind: str, name: str, **kwargs: Any) -> Any:
    """Load the plugin `name` and call it with the keyword arguments of its config node."""
    factory = load(kind, name)
    return factory(**kwargs)


CONFIG_GROUPS = ("backbone", "idm", "reranker", "policy")
"""Kinds chosen by a Hydra config group (`backbone=NAME` reads conf/backbone/NAME.yaml); embodiments need none."""


def package_conf(entry: Entry) -> Path | None:
    """The `conf/` folder an entry's distribution ships its configs in (vidar's own for the built-ins), found
    without importing plugin code; None when there is none."""
    if entry.distribution == "vidar":
        from vidar.paths import config_dir

        return config_dir()
    try:
        spec = importlib.util.find_spec(entry.top_level_package)
    except (ImportError, ValueError):
        return None
    for location in (spec.submodule_search_locations or []) if spec is not None else []:
        if (Path(location) / "conf").is_dir():
            return Path(location) / "conf"
    return None


def shipped_config(entry: Entry) -> Path | None:
    """The config file `<kind>=<name>` composes (conf/<kind>/<name>.yaml of the entry's package), or None."""
    conf = package_conf(entry)
    path = None if conf is None else conf / entry.kind / f"{entry.name}.yaml"
    return path if path is not None and path.is_file() else None


def config_dirs() -> list[Path]:
    """`conf/` folders shipped inside the packages of installed plugins (for the Hydra search path).

    Found by convention, without importing plugin code: `<top-level package>/conf`.
    """
    dirs: list[Path] = []
    seen: set[str] = set()
    for kind in GROUPS:
        for entry in entries(kind).values():
            package = entry.top_level_package
            if package in seen or package == "vidar":
                continue
            seen.add(package)
            try:
                spec = importlib.util.find_spec(package)
            except (ImportError, ValueError):
                continue
            if spec is None or not spec.submodule_search_locations:
                continue
            for location in spec.submodule_search_locations:
                conf = Path(location) / "conf"
                if conf.is_dir():
                    dirs.append(conf)
    return dirs
