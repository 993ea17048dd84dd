"""The malloc tuning that `dexsac train` applies: glibc must accept every setting."""

from __future__ import annotations

import platform
import sys

import pytest

from dexsac.allocator import keep_freed_memory


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's"
)
def test_glibc_accepts_the_malloc_settings():
    assert keep_freed_memory() is True  # mallopt returns 0 for an option or a value it rejects


@pytest.mark.skipif(sys.platform.startswith("linux"), reason="the no-op is for other systems")
def test_elsewhere_it_is_a_no_op():
    assert keep_freed_memory() is False
