"""tokensteer-plugin-neural-replay: replay a decoded-velocity (BCI) recording as intent samples."""

from .plugin import NeuralReplayPlugin

__all__ = ["NeuralReplayPlugin"]
