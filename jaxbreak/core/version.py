"""The package version (one place; ``jaxbreak.__version__`` re-exports it)."""

VERSION = "0.1.0"
