"""The FastAPI REST API (OpenAPI at /docs). Runs beside viser, its own port."""

from tissue_app.web.api.app import create_api

__all__ = ["create_api"]
