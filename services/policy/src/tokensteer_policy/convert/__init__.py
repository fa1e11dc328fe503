"""Converters from other frameworks' π0-FAST checkpoints into the policy directory this service loads.

`convert_openpi(src, dst)` (openpi's JAX/orbax checkpoints, e.g. pi0_fast_droid); every failure is
a `ConversionError`, and a failed conversion leaves nothing behind.
"""

from .errors import ConversionError
from .openpi import ConversionReport, convert_openpi

__all__ = ["ConversionError", "ConversionReport", "convert_openpi"]
