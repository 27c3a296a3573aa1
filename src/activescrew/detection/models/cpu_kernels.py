"""Our C kernels for bfloat16 CPU training, compiled once per machine and loaded with ctypes.

``kernels/*.c``: BatchNorm + SiLU forward and backward in one pass pair (``fused_bn_silu``) and the input
gradient of depthwise convs (``network_blocks.StridedDepthwiseConvBF16``). They need AVX-512 (F, BW, VL)
with AVX512_BF16 and a C compiler; they are built with ``-march=native`` into
``$XDG_CACHE_HOME/activescrew/kernels`` (``~/.cache`` by default). They are off unless turned on
(``enable_kernels(True)``; ``TrainConfig.cpu_kernels``, ``activescrew train --cpu-kernels``): in paired
fine-tunes the runs with them evaluated worse (docs/detector.md). Where they are on but cannot
run, training uses PyTorch's ops and says why once in the log.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import threading
from importlib import resources
from pathlib import Path

log = logging.getLogger(__name__)

REQUIRED_CPU_FLAGS = ("avx512f", "avx512bw", "avx512vl", "avx512_bf16")
KERNEL_SOURCES = ("bn_silu_bf16.c", "dwconv_bf16.c")  # in kernels/, compiled into one library
KERNEL_HEADERS = ("bf16_avx512.h",)  # in kernels/, included by the sources
COMPILE_FLAGS = ("-O3", "-march=native", "-fopenmp", "-fPIC", "-shared")
COMPILE_TIMEOUT_S = 120.0

_lock = threading.Lock()
_library: ctypes.CDLL | None = None
_unavailable: str | None = None
_tried = False
_enabled = False
OFF_REASON = "not turned on (TrainConfig.cpu_kernels, activescrew train --cpu-kernels)"


def enable_kernels(enabled: bool) -> None:
    """Use our kernels in this process's bf16 CPU training (True) or PyTorch's ops (False, the default)."""
    global _enabled
    _enabled = bool(enabled)


def kernels_enabled() -> bool:
    """Whether ``enable_kernels(True)`` was called (whether they can run is ``load_kernels``'s answer)."""
    return _enabled


def cpu_flags() -> set[str]:
    """The CPU feature flags from /proc/cpuinfo (empty where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.partition(":")[2].split())
    return set()


def kernel_cache_dir() -> Path:
    """Where compiled kernels are kept: ``$XDG_CACHE_HOME/activescrew/kernels`` (``~/.cache`` by default)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "activescrew" / "kernels"


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")


def _compiler_version(cc: str) -> str:
    done = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30, check=False)
    return done.stdout.splitlines()[0] if done.stdout else ""


def _build(cc: str, files: dict[str, bytes], out: Path) -> None:
    """Compile the ``.c`` files of ``files`` (file name -> text; headers beside them) into the library
    ``out``, atomically: a half-written library is never loaded."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        sources = []
        for name, text in files.items():
            path = Path(tmp) / name
            path.write_bytes(text)
            if name.endswith(".c"):
                sources.append(str(path))
        lib = Path(tmp) / out.name
        done = subprocess.run(
            [cc, *COMPILE_FLAGS, *sources, "-o", str(lib), "-lm"],
            capture_output=True, text=True, timeout=COMPILE_TIMEOUT_S, check=False,
        )
        if done.returncode != 0:
            names = ", ".join(n for n in files if n.endswith(".c"))
            raise RuntimeError(f"{cc} failed on {names}: {done.stderr.strip()[-800:]}")
        os.replace(lib, out)


STALE_BUILD_PATTERNS = ("activescrew_kernels-*.so", "bn_silu_bf16-*.so")  # this and earlier versions' names


def _remove_stale_builds(current: Path) -> None:
    """Delete the cache's libraries built from other kernel versions (one per source change otherwise
    piles up). A process that has one loaded keeps its mapping; one that loads it later rebuilds."""
    for pattern in STALE_BUILD_PATTERNS:
        for old in current.parent.glob(pattern):
            if old != current:
                with contextlib.suppress(OSError):  # e.g. already removed by another process
                    old.unlink()


def _declare(lib: ctypes.CDLL) -> None:
    p, i64, f32, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_float, ctypes.c_int
    lib.bn_silu_forward.argtypes = [p, p, i64, i64, p, p, f32, f32, p, p, p, p, i32]
    lib.bn_silu_forward.restype = i32
    lib.bn_silu_backward.argtypes = [p, p, i64, p, i64, i64, p, p, p, p, p, p, i32]
    lib.bn_silu_backward.restype = i32
    lib.dwconv_input_grad.argtypes = [p, p, p, *([i64] * 12), i32]
    lib.dwconv_input_grad.restype = i32


def _load() -> ctypes.CDLL:
    flags = cpu_flags()
    missing = [f for f in REQUIRED_CPU_FLAGS if f not in flags]
    if missing:
        raise RuntimeError(f"this CPU lacks {', '.join(missing)}")
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler (cc or gcc) on PATH; `make setup` installs gcc")
    folder = resources.files("activescrew.detection.models").joinpath("kernels")
    files = {name: folder.joinpath(name).read_bytes() for name in (*KERNEL_SOURCES, *KERNEL_HEADERS)}
    digest = hashlib.sha256()
    for name, text in files.items():
        digest.update(name.encode() + b"\0" + text)
    digest.update(" ".join(COMPILE_FLAGS).encode() + _compiler_version(cc).encode())
    digest.update(" ".join(sorted(flags)).encode())
    out = kernel_cache_dir() / f"activescrew_kernels-{digest.hexdigest()[:16]}.so"
    if not out.exists():
        log.info("compiling activescrew's CPU training kernels into %s", out)
        _build(cc, files, out)
        _remove_stale_builds(out)
    lib = ctypes.CDLL(str(out))
    _declare(lib)
    return lib


def load_kernels() -> ctypes.CDLL | None:
    """The compiled kernels, built on first use; None when they are not turned on (``enable_kernels``) or
    cannot run here (``unavailable_reason``)."""
    global _library, _unavailable, _tried
    if not _enabled:
        return None
    if _tried:
        return _library
    with _lock:
        if not _tried:
            try:
                _library = _load()
            except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
                _unavailable = str(exc)
            if _unavailable is not None:
                log.warning("activescrew's CPU training kernels are not used (%s); training uses PyTorch's ops",
                            _unavailable)
            _tried = True
    return _library


def unavailable_reason() -> str | None:
    """Why the kernels are not used (None when they are, or before the first ``load_kernels``)."""
    return _unavailable if _enabled else OFF_REASON


def _reset_for_tests(enabled: bool = False) -> None:
    global _library, _unavailable, _tried, _enabled
    with _lock:
        _library, _unavailable, _tried, _enabled = None, None, False, enabled
