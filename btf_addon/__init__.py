"""BTF core: data model, formats, compression, synthesis, capture and metrics.

Pure numpy; this package never imports bpy (the Blender glue lives in the
extension's ``operators`` and ``shaders`` packages).
"""
__version__ = "0.1.0"

from .btf import BTF, read_native, write_native  # noqa: F401,E402
from .errors import BTFError  # noqa: F401,E402
from .sampling import Sampling  # noqa: F401,E402
