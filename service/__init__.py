"""agloc.service — the HTTP service (FastAPI) and the ``agloc`` command line."""
