"""Find intent plugins through entry points and build the chosen ones.

`TOKENSTEER_INTENT_PLUGINS` (a comma-separated list of entry-point names, `all`, or `none`) picks
which run. A plugin that fails to import, to build, or that is not an `IntentPlugin` is reported
by name and skipped: one broken package never stops the service.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from .errors import PluginError
from .plugin import ENTRY_POINT_GROUP, IntentPlugin


@dataclass(frozen=True)
class Loaded:
    name: str
    plugin: IntentPlugin
    origin: str
    """The entry point's value, e.g. `tokensteer_plugin_keyboard:KeyboardPlugin`."""


def installed(eps: Iterable[EntryPoint] | None = None) -> dict[str, EntryPoint]:
    """Every registered intent plugin by name. Duplicate names are an error that names both."""
    found: dict[str, EntryPoint] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP) if eps is None else eps:
        if ep.name in found and found[ep.name].value != ep.value:
            raise PluginError(ep.name, f"registered twice: {found[ep.name].value} and {ep.value}")
        found[ep.name] = ep
    return found


def parse_selection(selection: str, available: Iterable[str]) -> list[str]:
    """`"a,b"` -> ["a", "b"]; `all` -> every available name (sorted); `none` or "" -> []."""
    names = [part.strip() for part in selection.split(",") if part.strip()]
    if names in ([], ["none"]):
        return []
    if names == ["all"]:
        return sorted(available)
    return list(dict.fromkeys(names))


def build(ep: EntryPoint, options: Mapping[str, Any]) -> IntentPlugin:
    """Import the entry point and call its factory; check what comes back."""
    try:
        factory = ep.load()
    except Exception as exc:
        raise PluginError(ep.name, f"cannot import {ep.value}: {type(exc).__name__}: {exc}") from exc
    if not callable(factory):
        raise PluginError(ep.name, f"{ep.value} is not callable")
    try:
        plugin = factory(dict(options))
    except Exception as exc:
        raise PluginError(ep.name, f"factory {ep.value} failed: {type(exc).__name__}: {exc}") from exc
    if not isinstance(plugin, IntentPlugin):
        missing = [m for m in ("start", "samples", "close") if not callable(getattr(plugin, m, None))]
        raise PluginError(ep.name, f"{ep.value} returned {type(plugin).__name__}, missing {', '.join(missing)}")
    return plugin


def load(
    selection: str,
    options: Mapping[str, Mapping[str, Any]] | None = None,
    eps: Iterable[EntryPoint] | None = None,
) -> tuple[list[Loaded], list[PluginError]]:
    """Build the selected plugins. Returns what loaded and, separately, every failure."""
    failures: list[PluginError] = []
    try:
        registry = installed(eps)
    except PluginError as exc:
        return [], [exc]
    loaded: list[Loaded] = []
    for name in parse_selection(selection, registry):
        ep = registry.get(name)
        if ep is None:
            failures.append(PluginError(name, f"not installed; installed: {', '.join(sorted(registry)) or 'none'}"))
            continue
        try:
            loaded.append(Loaded(name, build(ep, (options or {}).get(name, {})), ep.value))
        except PluginError as exc:
            failures.append(exc)
    return loaded, failures
