"""tokensteer-plugin-lsl: a Lab Streaming Layer velocity stream (a BCI decoder's output) as intent samples."""

from .plugin import LslPlugin

__all__ = ["LslPlugin"]
