"""Assets installed as package data ``tissue.static``: the tissue texture and the viewer's JS.

The folder stays at the repository's top level; ``pyproject.toml`` maps it into the package so a
wheel carries it (``importlib.resources.files("tissue.static")``).
"""
