"""Exception hierarchy of hcci-mpc.

Every error the package raises on purpose derives from :class:`HcciMpcError` and
from the matching built-in, so ``except ValueError`` keeps working for callers
that do not know this package.
"""

from __future__ import annotations


class HcciMpcError(Exception):
    """Base class of every error raised on purpose by hcci-mpc."""


class InputRangeError(HcciMpcError, ValueError):
    """A value lies outside its allowed range (the message names field and range)."""


class ShapeError(HcciMpcError, ValueError):
    """An array has the wrong shape (the message names the field and the shape)."""


class NotFittedError(HcciMpcError, RuntimeError):
    """An estimator was used before ``fit`` (or ``load``)."""


class ModelFormatError(HcciMpcError, ValueError):
    """A model or data file is corrupt, foreign or of an unknown version."""


class DataFileError(HcciMpcError, ValueError):
    """A user data file (CSV) cannot be read; the message names line and column."""
