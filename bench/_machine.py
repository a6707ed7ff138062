"""What every CPU benchmark records about the machine it ran on."""

from __future__ import annotations

import os
import platform


def machine_info() -> dict:
    """CPU count, platform, Python, load average at the call and the numba / torch versions."""
    import numba
    import torch

    return {
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "load_average_at_start": os.getloadavg(),
        "numba": numba.__version__,
        "torch": torch.__version__,
    }
