"""tokensteer-plugin-keyboard: steer from a plain terminal (arrows/WASD, R/F, space)."""

from .plugin import KeyboardPlugin

__all__ = ["KeyboardPlugin"]
