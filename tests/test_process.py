"""How the daemon's process holds memory: one malloc arena for its threads, freed memory returned."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from edge.service.process import _glibc_malloc

# Threads that allocate, then glibc's own account of its heaps (malloc_info's XML).
HEAPS_AFTER_THREADS = textwrap.dedent("""
    import ctypes, sys, tempfile, threading
    from edge.service.process import share_one_malloc_arena
    if sys.argv[1] == "shared":
        assert share_one_malloc_arena()
    kept = []
    threads = [threading.Thread(target=lambda: kept.append([bytearray(10_000) for _ in range(100)])) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    libc = ctypes.CDLL(None)
    libc.fopen.restype = ctypes.c_void_p
    with tempfile.NamedTemporaryFile("r") as out:
        stream = ctypes.c_void_p(libc.fopen(out.name.encode(), b"w"))
        libc.malloc_info(0, stream)
        libc.fclose(stream)
        print(out.read().count("<heap nr="))
""")


@pytest.mark.skipif(_glibc_malloc() is None, reason="the allocator settings are glibc's")
def test_threads_share_one_malloc_arena():
    def heaps(how: str) -> int:
        done = subprocess.run([sys.executable, "-c", HEAPS_AFTER_THREADS, how], capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        return int(done.stdout)

    assert heaps("default") > 1  # glibc's default gives threads arenas of their own
    assert heaps("shared") == 1


# 50 MB in 10 kB blocks, all but every 50th freed: free pages between kept blocks, which
# glibc does not give back by itself.
RSS_AFTER_FREEING = textwrap.dedent("""
    from edge.service.process import memory_mb, return_freed_memory
    blocks = [bytearray(10_000) for _ in range(5000)]
    kept = blocks[::50]
    del blocks
    before = memory_mb()["rss_mb"]
    assert return_freed_memory()
    print(before, memory_mb()["rss_mb"])
""")


@pytest.mark.skipif(_glibc_malloc() is None, reason="malloc_trim is glibc's")
def test_freed_memory_goes_back_to_the_system():
    done = subprocess.run([sys.executable, "-c", RSS_AFTER_FREEING], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    before_mb, after_mb = (float(v) for v in done.stdout.split())
    assert before_mb - after_mb > 30


# The same 50 MB held, then all but every 50th block freed: malloc's account of its heap.
HEAP_ACCOUNT = textwrap.dedent("""
    import json
    from edge.service.process import memory_mb
    start = memory_mb()
    blocks = [bytearray(10_000) for _ in range(5000)]
    held = memory_mb()
    kept = blocks[::50]
    del blocks
    print(json.dumps([start, held, memory_mb()]))
""")


@pytest.mark.skipif(_glibc_malloc() is None or not hasattr(_glibc_malloc(), "mallinfo2"), reason="mallinfo2 is glibc 2.33's")
def test_the_heap_account_tells_memory_in_use_from_memory_kept_free():
    done = subprocess.run([sys.executable, "-c", HEAP_ACCOUNT], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    start, held, freed = json.loads(done.stdout)
    assert held["heap_in_use_mb"] - start["heap_in_use_mb"] > 45  # 5000 x 10 kB, held
    assert freed["heap_in_use_mb"] - start["heap_in_use_mb"] < 3  # 100 of them kept
    assert freed["heap_free_mb"] - start["heap_free_mb"] > 40  # the rest free between them, still resident
    assert freed["rss_mb"] > start["rss_mb"] + 40
    assert held["python_blocks"] > start["python_blocks"]  # 5000 bytearray objects, a list


def test_open_files_are_counted_against_the_limit():
    from edge.service.process import open_files

    before = open_files()
    extra = [open(__file__) for _ in range(5)]
    try:
        assert open_files()["open"] == before["open"] + 5
    finally:
        for f in extra:
            f.close()
    assert before["limit"] == -1 or before["limit"] >= before["open"]


@pytest.mark.parametrize("limit,ok", [("16", False), ("64:4096", True)])
def test_the_daemon_starts_only_with_room_for_its_descriptors(tmp_path, tiny_bundle, serial_pty, limit, ok):
    """Zenoh aborts the process when a descriptor is refused: a hard limit below the daemon's
    need is one line and exit 2; a low soft limit under a higher hard one is raised."""
    probe = ("import resource, sys; from edge.service.process import ensure_open_files; "
             "print(ensure_open_files(), resource.getrlimit(resource.RLIMIT_NOFILE)[0])")
    shown = subprocess.run(["prlimit", f"--nofile={limit}", sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    check = subprocess.run(["prlimit", f"--nofile={limit}", sys.executable, "-m", "edge.cli", "check", "--bundle", str(tiny_bundle),
                            "--port", serial_pty], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    if ok:
        assert shown.stdout.split() == ["256", "256"], shown.stderr
        assert check.returncode == 0, check.stderr
    else:
        assert check.returncode == 2 and "Traceback" not in check.stderr
        errors = [line for line in check.stderr.splitlines() if "ERROR" in line]
        assert errors == [e for e in errors if "open files: this process may open only 16 (RLIMIT_NOFILE); the daemon needs 256" in e]
        assert len(errors) == 1, check.stderr


@pytest.mark.parametrize("failure", [MemoryError(), ImportError("/x/lib.so: failed to map segment from shared object", name="lib")])
def test_out_of_memory_is_one_line_and_exit_2_in_every_command(failure, caplog):
    """Out of memory at start or later (an allocation, a library the loader cannot map) is one
    line naming it and the limits to raise, exit 2; any other ImportError stays a traceback."""
    import argparse

    from firmware_io.logs import run_command

    def failing(_args):
        raise failure

    parser = argparse.ArgumentParser()
    parser.set_defaults(func=failing)
    with caplog.at_level("ERROR"):
        assert run_command(parser, []) == 2
    (line,) = [r.getMessage() for r in caplog.records]
    assert line.startswith("out of memory: ") and "MemoryMax=" in line and "\n" not in line
    parser.set_defaults(func=lambda _args: (_ for _ in ()).throw(ImportError("No module named 'x'")))
    with pytest.raises(ImportError):
        run_command(parser, [])


def test_onnxruntime_out_of_memory_is_not_called_a_broken_bundle(tiny_bundle, monkeypatch):
    import onnxruntime

    from edge.inference.bundle import load_bundle
    from edge.inference.runtime import VelocityModel

    def out_of_memory(*_args, **_kwargs):
        raise RuntimeError("[ONNXRuntimeError] : 1 : FAIL : Load model from state.onnx failed:std::bad_alloc")

    monkeypatch.setattr(onnxruntime, "InferenceSession", out_of_memory)
    with pytest.raises(MemoryError, match="bad_alloc"):
        VelocityModel(load_bundle(tiny_bundle))
