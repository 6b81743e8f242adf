"""`python -m vidar list`: every registered backbone, IDM, reranker, policy and embodiment, and where it comes from."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from vidar import registry
from vidar.errors import ConfigError, VidarError


def list_command(args: Sequence[str]) -> int:
    """Print a table of plugins; `--check` also imports each one and exits 1 if any fails to load."""
    check = "--check" in args
    kinds = [a for a in args if not a.startswith("-")] or list(registry.GROUPS)
    for kind in kinds:
        if kind not in registry.GROUPS:
            raise ConfigError(f"unknown plugin kind '{kind}'; choose from: {', '.join(registry.GROUPS)}")
    rows = [("KIND", "NAME", "STATUS", "DISTRIBUTION", "ENTRY POINT")]
    for kind in kinds:
        for entry in registry.entries(kind).values():
            rows.append((kind, entry.name, status(entry, check), f"{entry.distribution} {entry.version}", entry.value))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    for row in rows:
        print("  ".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip())
    broken = [row for row in rows[1:] if row[2].startswith("broken")]
    if broken:  # so a plugin author's CI fails on it
        print(f"{len(broken)} plugin(s) failed to load: {', '.join(f'{r[0]} {r[1]}' for r in broken)}", file=sys.stderr)
        return 1
    return 0


def status(entry: registry.Entry, check: bool) -> str:
    """'available', read from metadata; with check, whether the import works and, for a kind chosen by a config
    group, whether its package ships conf/<kind>/<name>.yaml (without it, `<kind>=<name>` cannot compose)."""
    if not check:
        return "available"
    try:
        registry.load(entry.kind, entry.name)
    except VidarError as error:
        return f"broken: {str(error).split(': ', 1)[-1]}"
    if entry.kind in registry.CONFIG_GROUPS and registry.shipped_config(entry) is None:
        return (f"broken: ships no conf/{entry.kind}/{entry.name}.yaml inside package {entry.top_level_package} "
                f"(needed for {entry.kind}={entry.name}; include it as package data)")
    return "ok"
