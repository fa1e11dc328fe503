"""Domain errors shared by every service. Each names what was wrong; none is ever swallowed."""


class TokensteerError(Exception):
    """Base class of every error this project raises on purpose."""


class DecodeError(TokensteerError):
    """A payload could not be turned into the expected message: malformed, too big, or invalid."""


class TokenizationError(TokensteerError):
    """Action tokens that do not decode strictly to a horizon x dim chunk, or a chunk that cannot be encoded."""


class SpecMismatchError(TokensteerError):
    """Something was built for another policy spec (horizon, dims, tokenizer, version)."""


class StaleError(TokensteerError):
    """Input older than its deadline or time-to-live: acting on it would move the robot on old news."""


class IntentError(TokensteerError):
    """An intent that is not a usable direction: non-finite, zero-norm, unknown name, out of order."""
