"""Keep freed memory in the process instead of handing it back to the kernel (glibc only).

glibc serves allocations above its mmap threshold (128 KiB, adapting up to a few MiB) with
fresh pages, and trims free memory from the top of the heap past its trim threshold, so a
SAC update's batch-sized tensors (a 256 x 3 x 32 x 32 float image batch is 3 MiB) are
page-faulted in and zero-filled again on every update (BENCHMARKS.md measures what that
costs). With a 1 GiB mmap threshold and no trimming below 1 GiB, freed blocks are reused;
the process keeps its peak heap instead. Entry points (`dexsac`, compare workers) apply it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
# Above mallopt(3)'s documented 32 MiB, which glibc 2.36 accepts: an 84x84 update at batch 512 allocates
# tensors past 32 MiB. A glibc that refuses it gets the documented limit.
_MMAP_THRESHOLDS = (1 << 30, 32 << 20)


def keep_freed_memory() -> bool:
    """Tune glibc's malloc as the module docstring says; True if it applied (Linux, glibc), else a no-op."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt  # musl and other C libraries have none
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    mmap = any(mallopt(_M_MMAP_THRESHOLD, value) == 1 for value in _MMAP_THRESHOLDS)  # the first it accepts
    trim = mallopt(_M_TRIM_THRESHOLD, 1 << 30) == 1  # trim the heap top only past 1 GiB free
    pad = mallopt(_M_TOP_PAD, 64 << 20) == 1  # grow the heap 64 MiB at a time
    return mmap and trim and pad
