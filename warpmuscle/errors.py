"""Exceptions raised by warpmuscle.

Every error a user can cause derives from :class:`WarpMuscleError`, so the command line prints its
message (which names the file, the muscle and what is wrong) instead of a traceback.
"""

from __future__ import annotations

import difflib

__all__ = [
    "WarpMuscleError",
    "MeshError",
    "AttachmentError",
    "FieldError",
    "ContourError",
    "ParameterError",
    "CacheError",
    "ConfigError",
    "GridError",
    "OutputLocked",
    "FileKindError",
    "suggest",
]


class WarpMuscleError(Exception):
    """Base class of all errors caused by input that warpmuscle refuses."""


class MeshError(WarpMuscleError):
    """A mesh file cannot be read or is unusable (holes, several components, NaN, ...)."""


class AttachmentError(WarpMuscleError):
    """Origin or insertion areas are empty, overlapping or malformed."""


class FieldError(WarpMuscleError):
    """The harmonic scalar field cannot be computed."""


class ContourError(WarpMuscleError):
    """An iso-contour of the field cannot be extracted or ordered."""


class ParameterError(WarpMuscleError, ValueError):
    """A parameter name or value is invalid."""


class CacheError(WarpMuscleError):
    """A preprocessing cache file is unreadable or does not match what was asked for."""


class ConfigError(WarpMuscleError):
    """A parameter name, a value, a ``--config`` file or a ``--set`` assignment is invalid."""


class GridError(ConfigError):
    """A parameter grid (``warpmuscle sweep`` file), one of its cells or its output file is invalid."""


class OutputLocked(WarpMuscleError):
    """Another process is writing the same output file."""


class FileKindError(WarpMuscleError):
    """A file is not the kind of warpmuscle file asked for (checked by its ``format`` marker)."""


def suggest(name: str, choices) -> str:
    """Return " (did you mean 'x'?)" for the closest of ``choices``, or an empty string."""
    close = difflib.get_close_matches(name, list(choices), n=1, cutoff=0.5)
    return f" (did you mean '{close[0]}'?)" if close else ""
