"""The package version (one place; ``ctjax.__version__`` re-exports it)."""

__version__ = "0.1.0"
