"""tokensteer-plugin-scripted: timed direction scripts and an oracle simulated user."""

from .plugin import ScriptedPlugin

__all__ = ["ScriptedPlugin"]
