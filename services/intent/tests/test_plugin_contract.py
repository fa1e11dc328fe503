"""The plugin contract over every installed intent plugin (built-in or third-party)."""

from __future__ import annotations

import pytest

from tokensteer_intent.contract import check_plugin
from tokensteer_intent.loader import installed

PLUGINS = installed()


@pytest.mark.parametrize("name", sorted(PLUGINS))
def test_installed_plugin_honours_the_contract(name):
    factory = PLUGINS[name].load()
    assert (factory.__doc__ or "").strip(), f"{name}: document the plugin in its docstring"
    samples = check_plugin(name, factory)
    assert all(s.source == name for s in samples)


def test_the_builtins_are_registered_like_any_plugin():
    assert {"keyboard", "neural_replay", "scripted"} <= set(PLUGINS)
