"""The localisation service: ``textinplace serve MAP_DIR``, FastAPI on uvicorn over :mod:`textinplace.api`.

``textinplace.service.app.create_app`` makes the app, ``textinplace.service.app.serve`` runs it.
"""
