"""Task registry. Importing this package registers the built-in tasks."""

from . import blocks  # noqa: F401  (registers block_bowl, language_blocks, scattered_blocks)
from .base import Expert, Task, make_task, register, task_names

try:
    from . import drawer, sponge_swap  # noqa: F401
except ImportError:  # pragma: no cover - during development only
    pass

__all__ = ["Expert", "Task", "make_task", "register", "task_names"]
