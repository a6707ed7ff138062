"""The renderer's exceptions, importable without loading any rasterisation backend (the
package's __init__ re-exports them and must not import a backend)."""

from __future__ import annotations


class GsplatUnavailable(ImportError):
    """gsplat could not be imported; the message says how to install it."""


__all__ = ["GsplatUnavailable"]
