"""Errors of the intent service (the shared ones, such as `IntentError`, live in tokensteer_proto)."""

from tokensteer_proto.errors import IntentError, TokensteerError

__all__ = ["IntentError", "PluginError"]


class PluginError(TokensteerError):
    """A plugin could not be loaded, built, started or kept running. The message names it."""

    def __init__(self, plugin: str, what: str) -> None:
        super().__init__(f"plugin {plugin!r}: {what}")
        self.plugin = plugin
