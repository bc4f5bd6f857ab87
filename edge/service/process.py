"""What this process is and costs: the CPU it runs on, its resident memory, its age, how
its allocator holds memory, and the file descriptors it may open."""
from __future__ import annotations

import ctypes
import functools
import os
import platform
import resource
import sys
from pathlib import Path

_PAGE_BYTES = os.sysconf("SC_PAGE_SIZE")
# The daemon holds about 30 descriptors (the port, Zenoh's sockets and pipes, onnxruntime,
# the records); Zenoh aborts the process when it cannot get one, so start only with room.
MIN_OPEN_FILES = 256


class ResourceLimit(RuntimeError):
    """A limit of this process too low for the daemon to run; the message names it and the fix."""


def ensure_open_files(minimum: int = MIN_OPEN_FILES) -> int:
    """Raise the soft limit on open files to ``minimum`` where the hard limit allows it (what
    a service may do for itself); ResourceLimit where it does not. Returns the soft limit."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY or soft >= minimum:
        return soft
    if hard != resource.RLIM_INFINITY and hard < minimum:
        raise ResourceLimit(f"open files: this process may open only {hard} (RLIMIT_NOFILE); the daemon needs {minimum} "
                            "(systemd: LimitNOFILE=, a shell: ulimit -n)")
    resource.setrlimit(resource.RLIMIT_NOFILE, (minimum, hard))
    return minimum


def open_files() -> dict[str, int]:
    """Descriptors open now and the soft limit on them."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    try:
        count = len(os.listdir("/proc/self/fd")) - 1  # less the one listing the directory
    except OSError:
        count = -1
    return {"open": count, "limit": -1 if soft == resource.RLIM_INFINITY else int(soft)}


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("model name", "Model")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def memory_mb() -> dict[str, float | None]:
    """Resident memory now and the peak, MB, the part of it backed by files (``rss_file_mb``:
    the libraries' pages, which grow as code paths are first run), malloc's account
    (``heap_in_use_mb``, ``heap_free_mb``: ``heap_mb``) and the blocks Python's own
    allocator has handed out (``python_blocks``). The daemon asks once a second, so each
    figure comes from the cheapest source that has it: ``statm`` and ``mallinfo2`` rather
    than parsing ``/proc/self/status``."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    try:
        with open("/proc/self/statm", "rb") as statm:
            pages = statm.read().split()
        rss, file_backed = (int(pages[i]) * _PAGE_BYTES / 2**20 for i in (1, 2))
    except (OSError, ValueError, IndexError):
        rss, file_backed = peak, None
    # Python's small objects live in its own arenas, outside malloc's heap: their count is Python's.
    return {"rss_mb": round(rss, 1), "peak_rss_mb": round(max(peak, rss), 1),
            "rss_file_mb": None if file_backed is None else round(file_backed, 1),
            **heap_mb(), "python_blocks": sys.getallocatedblocks()}


class _MallInfo2(ctypes.Structure):
    """glibc's ``struct mallinfo2`` (malloc.h), every field a size_t."""

    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]


def heap_mb() -> dict[str, float | None]:
    """malloc's own account, MB: ``heap_in_use_mb``, what the program holds (its mmapped
    blocks included), and ``heap_free_mb``, what malloc keeps free inside its heap. Resident
    memory alone cannot tell a leak (in use rising) from a heap that fragments (free rising
    with it). None where the C library is not glibc 2.33 or later (``mallinfo2``)."""
    mallinfo2 = _mallinfo2()
    if mallinfo2 is None:
        return {"heap_in_use_mb": None, "heap_free_mb": None}
    info = mallinfo2()
    return {"heap_in_use_mb": round((info.uordblks + info.hblkhd) / 2**20, 2), "heap_free_mb": round(info.fordblks / 2**20, 2)}


@functools.cache
def _mallinfo2():
    """glibc's ``mallinfo2``, typed once, or None."""
    libc = _glibc_malloc()
    mallinfo2 = getattr(libc, "mallinfo2", None) if libc else None
    if mallinfo2 is not None:
        mallinfo2.restype = _MallInfo2
    return mallinfo2


def process_age_s() -> float | None:
    """Seconds since this process started (Linux /proc), None elsewhere."""
    try:
        start_ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        uptime_s = float(Path("/proc/uptime").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    return uptime_s - start_ticks / os.sysconf("SC_CLK_TCK")


# mallopt's parameter for the most arenas glibc keeps (malloc.h).
M_ARENA_MAX = -8


@functools.cache
def _glibc_malloc() -> ctypes.CDLL | None:
    """The process's C library when it is glibc (mallopt and malloc_trim), else None. One
    handle for the process: the status asks once a second, and each ``CDLL`` is a cycle
    of objects only the garbage collector frees."""
    try:
        libc = ctypes.CDLL(None)
    except OSError:
        return None
    return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None


def share_one_malloc_arena() -> bool:
    """Have every thread allocate from one glibc arena; call before threads start. glibc
    gives threads arenas of their own (up to eight per core), and each keeps what its
    thread frees, so a daemon's few model threads each hold megabytes they no longer use.
    False where the C library is not glibc."""
    libc = _glibc_malloc()
    return bool(libc and libc.mallopt(M_ARENA_MAX, 1))


def return_freed_memory() -> bool:
    """Give the memory malloc holds free back to the system (glibc's malloc_trim): once the
    model's sessions are built, the graph optimiser's scratch is free but
    still resident. False where the C library is not glibc."""
    libc = _glibc_malloc()
    return bool(libc and libc.malloc_trim(0))
