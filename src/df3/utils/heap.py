"""The live CPU heap as glibc's allocator counts it: one reader for the benchmark and the forecaster's report."""

from __future__ import annotations

from collections.abc import Callable


def glibc_live_heap() -> Callable[[], int] | None:
    """A function returning the bytes glibc's malloc has handed out and not taken back (mallinfo2: arena +
    mmapped), or None where glibc is not the allocator."""
    import ctypes

    class Info(ctypes.Structure):
        _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                    "fsmblks", "uordblks", "fordblks", "keepcost")]

    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallinfo2.restype = Info
    except (OSError, AttributeError):
        return None

    def live() -> int:
        info = libc.mallinfo2()
        return info.uordblks + info.hblkhd

    return live
