"""``python -m jaxbreak.calibrate`` — thin front for the :mod:`calibration` package.

See ``docs/calibration.md`` and ``python -m jaxbreak.calibrate --help``. Everything it does
is a function of :mod:`calibration` usable from notebooks.
"""
from __future__ import annotations

import sys

__all__ = ["main"]


def main(argv=None) -> int:
    """:func:`calibration.cli.main`; on the real command line Ctrl-C is handled from the first
    import on (``interrupted``, exit 130)."""
    from jaxbreak.core.messages import install_interrupt_handler

    if argv is None:
        install_interrupt_handler(["jaxbreak.calibrate"])
    from calibration.cli import main as calibration_main

    return calibration_main(argv)


if __name__ == "__main__":
    sys.exit(main())
