"""Compression methods of the seed's §3 behind one interface (see ``base``)."""
from .base import METHODS, Compressed, encode, load_compressed, register_method, is_compressed_dir  # noqa: F401
from .base import _METHOD_MODULES, load_methods  # noqa: F401 (defined in base: load_compressed uses it)
