"""The package's version (``bpp3d.__version__``), in a module of its own that imports nothing,
so that any layer can read it without importing the package's top (``bpp3d/__init__.py``)."""

__version__ = "0.1.0"
