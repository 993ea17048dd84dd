"""The malloc tuning that `dexsac train` applies: glibc must accept every setting."""

from __future__ import annotations

import ctypes
import platform
import sys

import pytest

from dexsac import allocator
from dexsac.allocator import keep_freed_memory

GLIBC = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"
GLIBC_VERSION = tuple(int(part) for part in platform.libc_ver()[1].split(".")[:2]) if GLIBC else ()


@pytest.mark.skipif(not GLIBC, reason="mallopt is glibc's")
def test_glibc_accepts_the_malloc_settings():
    assert keep_freed_memory() is True  # mallopt returns 0 for an option or a value it rejects


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]


@pytest.mark.skipif(not GLIBC or GLIBC_VERSION < (2, 33), reason="mallinfo2 is glibc 2.33's")
def test_a_block_past_32_mib_comes_from_the_heap_not_a_fresh_mapping():
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, (ctypes.c_size_t,)
    libc.free.argtypes = (ctypes.c_void_p,)
    libc.mallinfo2.restype = _Mallinfo2
    assert keep_freed_memory() is True
    mapped = libc.mallinfo2().hblkhd  # bytes in blocks served by mmap
    block = libc.malloc(64 << 20)  # past 32 MiB, as an 84x84 update's tensors at batch 512 are
    try:
        assert block and libc.mallinfo2().hblkhd == mapped
    finally:
        libc.free(block)


class _FakeLibc:
    """A C library whose mallopt refuses mmap thresholds above `limit`, recording every call."""

    def __init__(self, limit):
        self.calls = []

        def mallopt(option, value):
            self.calls.append((option, value))
            return int(option != allocator._M_MMAP_THRESHOLD or value <= limit)

        self.mallopt = mallopt  # a plain function takes the argtypes and restype attributes


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the tuning is Linux's")
@pytest.mark.parametrize("limit, applied", [(1 << 30, True), (32 << 20, True), (16 << 20, False)])
def test_a_glibc_that_refuses_1_gib_gets_the_documented_32_mib(monkeypatch, limit, applied):
    libc = _FakeLibc(limit)
    monkeypatch.setattr(allocator.ctypes, "CDLL", lambda name: libc)
    assert keep_freed_memory() is applied
    thresholds = [value for option, value in libc.calls if option == allocator._M_MMAP_THRESHOLD]
    assert thresholds == ([1 << 30] if limit >= 1 << 30 else [1 << 30, 32 << 20])
    # The trim and top-pad settings are made whatever the threshold's fate.
    assert {option for option, _ in libc.calls} == {allocator._M_MMAP_THRESHOLD, allocator._M_TRIM_THRESHOLD,
                                                    allocator._M_TOP_PAD}


@pytest.mark.skipif(sys.platform.startswith("linux"), reason="the no-op is for other systems")
def test_elsewhere_it_is_a_no_op():
    assert keep_freed_memory() is False
