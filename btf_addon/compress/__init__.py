"""Compression methods of the seed's §3 behind one interface (see ``base``)."""
from .base import METHODS, Compressed, encode, load_compressed, register_method, is_compressed_dir  # noqa: F401

_METHOD_MODULES = ["lafortune", "linear", "pertexel", "closurefit"]   # filled as modules land: e.g. "linear", "lafortune"


def load_methods():
    """Import every method module so that METHODS is complete."""
    import importlib
    for m in _METHOD_MODULES:
        importlib.import_module(f"{__name__}.{m}")
    # readers whose file objects are Compressed subclasses (saved containers name them)
    importlib.import_module("..formats.bonn", __name__)
