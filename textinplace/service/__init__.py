"""The localisation service: ``textinplace serve MAP_DIR`` (FastAPI on uvicorn over :mod:`textinplace.api`)."""

from textinplace.service.app import create_app, serve

__all__ = ["create_app", "serve"]
