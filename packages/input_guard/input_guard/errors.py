"""The one error of input_guard."""

from __future__ import annotations


class UntrustedInputError(ValueError):
    """An input (cache, image, name) refused before use; the message starts with the offending file or folder."""
