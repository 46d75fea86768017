"""Exception types for user-facing errors.

Every error a user can cause (a bad data file, a bad scene, an out-of-range
parameter) raises a subclass of :class:`TissueError` whose message names the
problem: the file, the field / row / frame, the value and what was expected.
The CLI turns these into exit status 2 without a traceback; the REST API turns
them into 422 responses. Anything else is a bug.
"""


class TissueError(Exception):
    """Base class of all user errors (bad input, not bugs)."""


class DataError(TissueError):
    """A data file (frame sequence, prior, image) is unreadable or invalid."""


class SceneError(TissueError):
    """A scene file or scene description is invalid."""


class ParameterError(TissueError):
    """A parameter value is out of range or inconsistent."""
