"""Exceptions raised at the public edge of torchvertex.

Every error a user can provoke with bad input is a ``ValueError`` subclass, so callers
can catch it without importing torchvertex.
"""

from __future__ import annotations


class TorchvertexError(ValueError):
    """Base class of all input errors raised by torchvertex."""


class MeshError(TorchvertexError):
    """A mesh (vertices and polygons) is malformed: the message names the offending item."""


class ParameterError(TorchvertexError):
    """Physical parameters are impossible (e.g. no equilibrium, negative stiffness)."""


class ConfigError(TorchvertexError):
    """A configuration value is unknown, misspelt or out of range."""


class FileFormatError(TorchvertexError):
    """A file is truncated, corrupt or not a torchvertex file."""


class RunDirectoryBusyError(TorchvertexError):
    """Another job is running in the same run directory (its lock is held)."""


class ForeignJobError(FileFormatError):
    """A run directory or a file belongs to another job (its identity differs from this job's)."""
