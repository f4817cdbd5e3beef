"""The driver interface, re-exported: it lives in the control layer (:mod:`wosplan.dispatch.driver`)."""

from wosplan.dispatch.driver import Driver

__all__ = ["Driver"]
