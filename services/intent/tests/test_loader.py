"""Entry-point discovery, selection and failure reporting, with plugins registered inline."""

from __future__ import annotations

import textwrap
from importlib.metadata import EntryPoint

import pytest

from tokensteer_intent.contract import check_plugin
from tokensteer_intent.errors import PluginError
from tokensteer_intent.loader import installed, load, parse_selection
from tokensteer_intent.plugin import ENTRY_POINT_GROUP

MODULE = textwrap.dedent('''
    import time
    from tokensteer_intent.plugin import IntentInput

    class Good:
        """Emits three presses of `direction`."""
        SELFTEST_OPTIONS = {"direction": "up"}
        def __init__(self, options):
            self.direction = options.get("direction", "left")
            self.closed = False
        def start(self, context):
            self.context = context
        def samples(self):
            for _ in range(3):
                yield IntentInput.discrete(self.direction)
        def close(self):
            self.closed = True

    class NotAPlugin:
        def __init__(self, options):
            pass

    def exploding(options):
        raise RuntimeError("boom")
''')


@pytest.fixture
def eps(tmp_path, monkeypatch):
    (tmp_path / "inline_plugins_mod.py").write_text(MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    ep = lambda name, value: EntryPoint(name=name, value=value, group=ENTRY_POINT_GROUP)  # noqa: E731
    return [
        ep("good", "inline_plugins_mod:Good"),
        ep("notaplugin", "inline_plugins_mod:NotAPlugin"),
        ep("exploding", "inline_plugins_mod:exploding"),
        ep("missing", "no_such_module_xyz:Plugin"),
    ]


def test_selection():
    assert parse_selection("", ["a", "b"]) == []
    assert parse_selection("none", ["a"]) == []
    assert parse_selection("all", ["b", "a"]) == ["a", "b"]
    assert parse_selection(" b , a,b", ["a", "b"]) == ["b", "a"]


def test_broken_plugins_are_named_and_skipped(eps):
    loaded, failures = load("all", {"good": {"direction": "down"}}, eps)
    assert [p.name for p in loaded] == ["good"]
    assert loaded[0].plugin.direction == "down"
    by_name = {f.plugin: str(f) for f in failures}
    assert set(by_name) == {"notaplugin", "exploding", "missing"}
    assert "missing start, samples, close" in by_name["notaplugin"]
    assert "boom" in by_name["exploding"]
    assert "cannot import" in by_name["missing"]


def test_unknown_name_lists_the_installed(eps):
    loaded, failures = load("good,nope", None, eps)
    assert [p.name for p in loaded] == ["good"]
    assert "installed: exploding, good, missing, notaplugin" in str(failures[0])


def test_duplicate_registration_is_an_error(eps):
    dup = eps + [EntryPoint(name="good", value="elsewhere:Good", group=ENTRY_POINT_GROUP)]
    with pytest.raises(PluginError, match="registered twice"):
        installed(dup)


def test_contract_on_an_inline_plugin(eps):
    samples = check_plugin("good", eps[0].load())
    assert [s.direction for s in samples] == ["up"] * 3
