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
import logging
import os

log = logging.getLogger("nr3d.malloc")

# mallopt parameters (glibc's <malloc.h>)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_MAX = 32 << 20  # glibc's ceiling for M_MMAP_THRESHOLD on 64-bit (mallopt(3))
MMAP_THRESHOLD_BYTES = 8 << 20  # blocks below this come from the heap
TRIM_THRESHOLD_BYTES = 64 << 20  # a free heap top above this goes back to the kernel


def _glibc() -> ctypes.CDLL | None:
    """This process's own C library when it is glibc (``CS_GNU_LIBC_VERSION`` exists only there), else None."""
    try:
        if not os.confstr("CS_GNU_LIBC_VERSION"):
            return None
        libc = ctypes.CDLL(None)  # the symbols already loaded into this process, not a library found on disk
        libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.mallopt.restype = ctypes.c_int
    except (AttributeError, OSError, ValueError):  # no confstr (Windows), unknown name, no mallopt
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
        log.info("not glibc: malloc thresholds left as they are")
        return False
    ok = libc.mallopt(M_MMAP_THRESHOLD, int(mmap_threshold)) == 1
    ok = libc.mallopt(M_TRIM_THRESHOLD, int(trim_threshold)) == 1 and ok
    if ok:
        log.info(
            "glibc malloc thresholds fixed: mmap %d bytes, trim %d bytes", mmap_threshold, trim_threshold
        )
    else:
        log.warning("glibc refused the malloc thresholds (mmap %d, trim %d)", mmap_threshold, trim_threshold)
    return ok


__all__ = ["tune_malloc"]
