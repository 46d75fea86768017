"""tissue: heart soft-tissue modelling (geometry + mass-spring physics).

The library half of the project. It never imports viser, fastapi, uvicorn or
``app`` (``tests/test_layering.py`` checks it), so it is usable from a
notebook or a batch job.
"""

from tissue.errors import DataError, ParameterError, SceneError, TissueError

__version__ = "0.1.0"

__all__ = ["DataError", "ParameterError", "SceneError", "TissueError", "__version__"]
