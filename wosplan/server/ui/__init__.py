"""The live dashboard the daemon serves at ``/ui/`` (static files, no build step; see router)."""

from wosplan.server.ui.router import STATIC_DIR, install

__all__ = ["STATIC_DIR", "install"]
