"""One error type for every bad input: it names the file and the problem."""
from __future__ import annotations

import os


class BTFError(Exception):
    """Bad input or an impossible request.

    The message always reads ``<file>: <problem>`` when a file is involved, so a
    user of the CLI (exit code 2) or of the add-on (an operator report) sees at
    once which file is wrong and why.
    """

    def __init__(self, problem: str, path: str | os.PathLike | None = None):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


# Refuse before allocating: anything above these is treated as a corrupt header
# (or a request that would swap the machine to death), never attempted.
MAX_DIM = 1 << 16                 # texels per side
MAX_DIRECTIONS = 1 << 14          # views or lights
MAX_IN_MEMORY_BYTES = 8 << 30     # a single in-RAM float array
MAX_ON_DISK_BYTES = 1 << 40       # a memmapped array
MAX_IMAGE_PIXELS = 1 << 28        # one decoded image (16384²): checked from its header, before decoding
MAX_IMAGE_FILE_BYTES = 1 << 30    # one image file (or zip member) read into memory


def check_dims(path, **dims):
    """Raise BTFError if any named dimension is non-positive or absurd."""
    for name, value in dims.items():
        limit = MAX_DIRECTIONS if name in ("n_views", "n_lights", "n_directions") else MAX_DIM
        if name in ("channels", "n_channels"):
            limit = 16
        if name in ("components", "n_components", "clusters"):
            limit = 1 << 16
        if not isinstance(value, (int,)) and not hasattr(value, "__index__"):
            raise BTFError(f"{name} is not an integer ({value!r})", path)
        value = int(value)
        if value <= 0 or value > limit:
            raise BTFError(f"absurd {name} = {value} (allowed 1..{limit})", path)


def check_alloc(nbytes: int, path=None, what="array", on_disk=False):
    """Raise BTFError if allocating ``nbytes`` would be absurd."""
    limit = MAX_ON_DISK_BYTES if on_disk else MAX_IN_MEMORY_BYTES
    if nbytes < 0 or nbytes > limit:
        raise BTFError(f"refusing to allocate {nbytes / 2**30:.1f} GiB for {what} "
                       f"(limit {limit / 2**30:.0f} GiB)", path)


def check_image_size(path, width, height, channels=1, bytes_per_sample=1, what="image"):
    """Raise BTFError for an image header declaring absurd dimensions (before anything is decoded)."""
    check_dims(path, height=height, width=width)
    px = int(width) * int(height)
    if px > MAX_IMAGE_PIXELS:
        raise BTFError(f"{what} header declares {width}×{height} = {px:,} pixels (at most "
                       f"{MAX_IMAGE_PIXELS:,}); refusing to decode it", path)
    check_alloc(px * max(1, int(channels)) * max(1, int(bytes_per_sample)), path, f"the decoded {what}")
