"""The wosplan daemon: FastAPI app (HTTP + WebSocket ``/v1/ws``) served by uvicorn.

See ``docs/api.md`` for every route and message; :func:`create_app` builds the app around a
:class:`~wosplan.service.cell.CellService`, :func:`wosplan.server.run.serve` runs it.
"""

from wosplan.server.app import create_app

__all__ = ["create_app"]
