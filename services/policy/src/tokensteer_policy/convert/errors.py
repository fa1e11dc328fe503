"""The one error a conversion raises."""


class ConversionError(RuntimeError):
    """The source is not a convertible openpi π0-FAST checkpoint, or the result would not load
    exactly (a leaf missing, left over, of the wrong shape; unreadable data). Nothing is written."""
