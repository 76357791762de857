"""``python -m jaxbreak.calibrate`` — thin front for the :mod:`calibration` package.

See ``docs/calibration.md`` and ``python -m jaxbreak.calibrate --help``. Everything it does
is a function of :mod:`calibration` usable from notebooks.
"""
from __future__ import annotations

import sys

from calibration.cli import main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
