"""common.memory: freed heap pages held by malloc go back to the kernel."""

from __future__ import annotations

import ctypes.util
import threading

import pytest

from common.memory import release_free_memory


def _rss_kb() -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))


@pytest.mark.skipif(not ctypes.util.find_library("c"), reason="no C library to load")
def test_the_free_pages_a_burst_left_in_a_thread_s_arena_are_released():
    kept: list[bytes] = []

    def burst() -> None:
        # 160 MB in 2 kB blocks (malloc's, not Python's small-object pools), one in 16 kept: the freed ones lie
        # between live blocks, so malloc cannot give them back from the top of its heap by itself.
        blocks = [bytes(2000) + bytes([i % 251]) for i in range(80_000)]
        kept.extend(blocks[::16])
        del blocks

    worker = threading.Thread(target=burst)
    worker.start()
    worker.join()
    before_kb = _rss_kb()
    assert release_free_memory()
    after_kb = _rss_kb()
    # About 150 MB was freed among the kept 5 000 blocks (10 MB); most of it must leave the resident set.
    assert before_kb - after_kb > 60_000, (before_kb, after_kb)
    assert len(kept) == 5000
