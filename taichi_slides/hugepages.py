"""2 MiB pages for the fast engine's fields on large lattices (Linux transparent huge pages).

An avalanche on a lattice far larger than the caches visits sites spread over hundreds of
MiB; with 4 KiB pages nearly every new row costs a TLB miss as well as a cache miss.  One
2 MiB page covers 512 of them.  Taichi allocates its fields itself, so the engine asks the
kernel afterwards: every private anonymous mapping that appeared while the fields were made
(`mappings` before, `collapse_new` after) is advised MADV_HUGEPAGE, and each of its 2 MiB
chunks that is resident in full is collapsed into one huge page (MADV_COLLAPSE, Linux >= 6.1).
Only chunks already resident are collapsed, so the resident size does not grow.  A collapse
copies the memory (about 0.5 s for the 200 MiB of an L = 4096 replica), so it runs on a thread
of its own (`collapse_new_in_background`; ctypes lets go of the GIL) while the run starts:
the kernel keeps the contents of a chunk being collapsed, and an access waits for it.

Only the speed changes: the contents of memory are the same, so the records are too.  Where
the system refuses (another OS, an older kernel, THP set to `never`) nothing happens, and
the engine reports 0 bytes in huge pages (`FastEngine.huge_page_bytes`).
"""
from __future__ import annotations

import ctypes
import sys
import threading

MADV_HUGEPAGE, MADV_COLLAPSE = 14, 25
HUGE = 2 << 20
PAGE = 4096
MIN_MAPPING_BYTES = 8 << 20   # smaller mappings are not worth a look

_libc = None


def _lib():
    global _libc
    if _libc is None:
        lib = ctypes.CDLL(None, use_errno=True)
        lib.madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
        lib.mincore.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_char_p]
        _libc = lib
    return _libc


def mappings() -> set[tuple[int, int]]:
    """The private anonymous read-write mappings of at least MIN_MAPPING_BYTES (Linux; else empty)."""
    if not sys.platform.startswith("linux"):
        return set()
    out = set()
    try:
        with open("/proc/self/maps") as fh:
            for line in fh:
                parts = line.split()
                if len(parts) > 5 or not parts[1].startswith("rw") or parts[1][3] != "p":
                    continue  # a file, the stack or heap by name, or shared
                a, b = (int(x, 16) for x in parts[0].split("-"))
                if b - a >= MIN_MAPPING_BYTES:
                    out.add((a, b))
    except OSError:
        return set()
    return out


def collapse_new(before: set[tuple[int, int]]) -> int:
    """Huge pages for the mappings that are not in `before`; returns the bytes collapsed."""
    new = mappings() - before
    if not new:
        return 0
    lib = _lib()
    vec = ctypes.create_string_buffer(HUGE // PAGE)
    done = 0
    for a, b in sorted(new):
        lib.madvise(a, b - a, MADV_HUGEPAGE)
        chunk = (a + HUGE - 1) & ~(HUGE - 1)
        while chunk + HUGE <= b:
            resident = lib.mincore(chunk, HUGE, vec) == 0 and all(c & 1 for c in vec.raw)
            if resident and lib.madvise(chunk, HUGE, MADV_COLLAPSE) == 0:
                done += HUGE
            chunk += HUGE
    return done


class Collapse(threading.Thread):
    """`collapse_new(before)` on a daemon thread; `bytes()` waits for it and returns its result."""

    def __init__(self, before: set[tuple[int, int]]):
        super().__init__(name="hugepages", daemon=True)
        self._before, self._done = before, 0

    def run(self) -> None:
        try:
            self._done = collapse_new(self._before)
        except OSError:
            self._done = 0

    def bytes(self) -> int:
        self.join()
        return self._done


def collapse_new_in_background(before: set[tuple[int, int]]) -> Collapse:
    job = Collapse(before)
    job.start()
    return job
