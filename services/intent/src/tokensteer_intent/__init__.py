"""tokensteer-intent: intent plugins in, filtered DirectionIntent out. The plugin API is re-exported here."""

from .plugin import ENTRY_POINT_GROUP, IntentInput, IntentPlugin, PluginContext

__all__ = ["ENTRY_POINT_GROUP", "IntentInput", "IntentPlugin", "PluginContext"]
