"""Exceptions zframe raises for unusable input (the CLI maps them to exit code 2)."""

from __future__ import annotations

__all__ = ["InputError"]


class InputError(ValueError):
    """The input cannot be used as given: the message names the file, tag or slice and
    says what to do. Raised by loaders and argument checks; never for a pose that
    merely failed to be found (that is a failed :class:`~zframe.localize.Localization`)."""
