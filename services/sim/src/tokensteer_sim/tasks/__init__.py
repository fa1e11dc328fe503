"""Task registry. Importing this package registers the built-in tasks."""

# a task module that fails to import is an error here, never a task that silently disappears
from . import blocks, drawer, sponge_swap  # noqa: F401  (each registers its tasks)
from .base import Expert, Task, make_task, register, task_names

__all__ = ["Expert", "Task", "make_task", "register", "task_names"]
