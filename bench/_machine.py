"""What every benchmark records about the machine it ran on."""

from __future__ import annotations

import importlib
import os
import platform


def machine_info(libraries: tuple[str, ...] = ("numba", "torch")) -> dict:
    """CPU count, platform, Python, the load average at the call and, under each library's
    name, its `__version__` (numba and torch unless told otherwise)."""
    info = {
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "load_average_at_start": os.getloadavg(),
    }
    # Imported by name here: the server benchmark records its web stack and must not pay for
    # importing torch.
    return info | {name: importlib.import_module(name).__version__ for name in libraries}
