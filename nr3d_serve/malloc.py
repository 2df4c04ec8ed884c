"""glibc's malloc thresholds for the service: per-request buffers reused instead of page-faulted in again.

Each request allocates and frees a few buffers of 50-300 KB (the decoded images, the stacked model input,
onnxruntime's own). glibc serves blocks that large with ``mmap`` until its adaptive threshold has grown, and
hands a freed heap top back to the kernel once it passes the trim threshold; either way the next request
touches fresh pages. Measured on the 2-core development VM (docs/serving.md): about 200-290 minor page faults a
request on one of the two transports, 0 once the thresholds below are fixed. Fixing them also turns glibc's
adaptation off, so the service's behaviour no longer depends on which buffers happened to be freed first.

Other C libraries (musl, macOS) are left alone: ``tune_malloc`` then reports False.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import sys

log = logging.getLogger("nr3d.malloc")

# mallopt parameters (glibc's <malloc.h>)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_MAX = 32 << 20  # glibc's ceiling for M_MMAP_THRESHOLD on 64-bit (mallopt(3))
MMAP_THRESHOLD_BYTES = 8 << 20  # blocks below this come from the heap
TRIM_THRESHOLD_BYTES = 64 << 20  # a free heap top above this goes back to the kernel


def _glibc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.gnu_get_libc_version.restype = ctypes.c_char_p
        libc.gnu_get_libc_version()  # only glibc has it
        libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.mallopt.restype = ctypes.c_int
    except (OSError, AttributeError):
        return None
    return libc


def tune_malloc(
    mmap_threshold: int = MMAP_THRESHOLD_BYTES, trim_threshold: int = TRIM_THRESHOLD_BYTES
) -> bool:
    """Fixes glibc's mmap and trim thresholds for this process; False where the C library is not glibc or
    refuses a value (mallopt returns 0). ``mmap_threshold`` must lie in 1 byte .. 32 MiB (glibc's documented
    ceiling on 64-bit), ``trim_threshold`` in 0 .. 2**31 - 1."""
    for name, v, lo, hi in (
        ("mmap_threshold", mmap_threshold, 1, MMAP_THRESHOLD_MAX),
        ("trim_threshold", trim_threshold, 0, 2**31 - 1),
    ):
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise ValueError(f"{name} must be an integer number of bytes in {lo}..{hi}, got {v!r}")
    libc = _glibc()
    if libc is None:
        return False
    ok = libc.mallopt(M_MMAP_THRESHOLD, int(mmap_threshold)) == 1
    ok = libc.mallopt(M_TRIM_THRESHOLD, int(trim_threshold)) == 1 and ok
    if not ok:
        log.warning("glibc refused the malloc thresholds (mmap %d, trim %d)", mmap_threshold, trim_threshold)
    return ok


__all__ = ["tune_malloc"]
