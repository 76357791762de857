"""``python -m jaxbreak``: the command line (:mod:`jaxbreak.cli.main`)."""
import sys

from jaxbreak.cli.main import main

if __name__ == "__main__":
    sys.exit(main())
