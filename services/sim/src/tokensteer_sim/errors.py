"""The sim's domain errors (all are `TokensteerError`s)."""

from tokensteer_proto.errors import TokensteerError


class ActionError(TokensteerError):
    """An action or chunk that must not be executed: wrong shape, non-finite, or outside [-1, 1]."""


class TaskError(TokensteerError):
    """An unknown task name, a bad instruction for a task, or a bad task argument."""


class EpisodeError(TokensteerError):
    """An episode command that does not fit the current state (e.g. stop with no episode running)."""


class RenderError(TokensteerError):
    """The sim cannot render: MuJoCo has no usable offscreen GL backend, or no GL context could be made."""
