"""Give freed heap memory back to the system between the large steps of a run."""

from __future__ import annotations

__all__ = ["release_memory"]


def release_memory() -> None:
    """Give the memory a finished step freed back to the system (glibc's ``malloc_trim``).

    The stages run one after another in one process; the heap keeps what a step freed (SfM's
    and the dense stereo's gigabyte, in pieces too small to be unmapped), so without this every
    later step's peak sits on top of the largest earlier one. Nothing happens where the C
    library is not glibc.
    """
    import ctypes
    import gc

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
