"""Training-mode BatchNorm + SiLU in one CPU kernel for bfloat16 channels-last tensors.

PyTorch runs BatchNorm and SiLU as separate passes over memory, forward and backward; on the CPU they
took about 45 % of a YOLOX-nano bf16 training step. ``kernels/bn_silu_bf16.c`` does each direction in
two passes and recomputes the BatchNorm output in the backward pass instead of storing it. It needs
AVX-512 (F, BW, VL) with AVX512_BF16 and a C compiler; it is compiled once per machine with
``-march=native`` into ``$XDG_CACHE_HOME/activescrew/kernels`` (``~/.cache`` by default). Where either is
missing, or ``ACTIVESCREW_FUSED_BN_SILU=0`` is set, training uses PyTorch's BatchNorm and SiLU and says
why once in the log.
"""

from __future__ import annotations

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
from typing import Any

import torch
from torch import nn

log = logging.getLogger(__name__)

REQUIRED_CPU_FLAGS = ("avx512f", "avx512bw", "avx512vl", "avx512_bf16")
DISABLE_ENV = "ACTIVESCREW_FUSED_BN_SILU"  # "0" turns the kernel off
COMPILE_FLAGS = ("-O3", "-march=native", "-fopenmp", "-fPIC", "-shared")
COMPILE_TIMEOUT_S = 120.0

_lock = threading.Lock()
_kernel: ctypes.CDLL | None = None
_unavailable: str | None = None
_tried = False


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


def _build(cc: str, source: bytes, out: Path) -> None:
    """Compile ``source`` into ``out`` atomically (a half-written library is never loaded)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        src = Path(tmp) / "bn_silu_bf16.c"
        src.write_bytes(source)
        lib = Path(tmp) / out.name
        done = subprocess.run(
            [cc, *COMPILE_FLAGS, str(src), "-o", str(lib), "-lm"],
            capture_output=True, text=True, timeout=COMPILE_TIMEOUT_S, check=False,
        )
        if done.returncode != 0:
            raise RuntimeError(f"{cc} failed on bn_silu_bf16.c: {done.stderr.strip()[-800:]}")
        os.replace(lib, out)


def _declare(lib: ctypes.CDLL) -> None:
    p, i64, f32, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_float, ctypes.c_int
    lib.bn_silu_forward.argtypes = [p, p, i64, i64, p, p, f32, f32, p, p, p, p, i32]
    lib.bn_silu_forward.restype = i32
    lib.bn_silu_backward.argtypes = [p, p, i64, p, i64, i64, p, p, p, p, p, p, i32]
    lib.bn_silu_backward.restype = i32


def _load() -> ctypes.CDLL:
    missing = [f for f in REQUIRED_CPU_FLAGS if f not in cpu_flags()]
    if missing:
        raise RuntimeError(f"this CPU lacks {', '.join(missing)}")
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler (cc or gcc) on PATH; `make setup` installs gcc")
    source = resources.files("activescrew.detection.models").joinpath("kernels/bn_silu_bf16.c").read_bytes()
    key = hashlib.sha256(
        source + " ".join(COMPILE_FLAGS).encode() + _compiler_version(cc).encode()
        + " ".join(sorted(cpu_flags())).encode()
    ).hexdigest()[:16]
    out = kernel_cache_dir() / f"bn_silu_bf16-{key}.so"
    if not out.exists():
        log.info("compiling the fused BatchNorm+SiLU kernel into %s", out)
        _build(cc, source, out)
    lib = ctypes.CDLL(str(out))
    _declare(lib)
    return lib


def load_kernel() -> ctypes.CDLL | None:
    """The compiled kernel, built on first use; None where it cannot run here (see ``unavailable_reason``)."""
    global _kernel, _unavailable, _tried
    if _tried:
        return _kernel
    with _lock:
        if not _tried:
            if os.environ.get(DISABLE_ENV, "1") == "0":
                _unavailable = f"turned off by {DISABLE_ENV}=0"
            else:
                try:
                    _kernel = _load()
                except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
                    _unavailable = str(exc)
            if _unavailable is not None:
                log.warning("fused BatchNorm+SiLU kernel not used (%s); training uses PyTorch's ops", _unavailable)
            _tried = True
    return _kernel


def unavailable_reason() -> str | None:
    """Why the kernel is not used (None when it is, or before the first ``load_kernel``)."""
    return _unavailable


def _reset_for_tests() -> None:
    global _kernel, _unavailable, _tried
    with _lock:
        _kernel, _unavailable, _tried = None, None, False


def fused_bn_silu_applies(x: torch.Tensor, bn: nn.Module) -> bool:
    """True when ``silu(bn(x))`` can run in the fused kernel: a training-mode BatchNorm2d with running
    statistics and a fixed momentum, a bf16 channels-last CPU input that autograd needs gradients for."""
    if not (isinstance(bn, nn.BatchNorm2d) and bn.training and bn.affine and bn.track_running_stats):
        return False
    if bn.momentum is None or bn.running_mean is None or bn.running_var is None:
        return False
    if x.device.type != "cpu" or x.dtype != torch.bfloat16 or x.dim() != 4:
        return False
    if not (torch.is_grad_enabled() and x.requires_grad) or x.numel() <= x.shape[1]:
        return False  # a single value per channel: let PyTorch raise its own error
    params = (bn.weight, bn.bias, bn.running_mean, bn.running_var)
    if any(t.dtype != torch.float32 or not t.is_contiguous() for t in params):
        return False
    return x.is_contiguous(memory_format=torch.channels_last) and load_kernel() is not None


def fused_bn_silu(x: torch.Tensor, bn: nn.Module) -> torch.Tensor:
    """``silu(bn(x))`` in training mode, updating ``bn``'s running statistics like BatchNorm2d does.

    Call only where ``fused_bn_silu_applies(x, bn)``; x: [N, C, H, W] bf16, channels last. Forward hooks
    on ``bn`` do not run here.
    """
    assert isinstance(bn, nn.BatchNorm2d) and bn.running_mean is not None and bn.running_var is not None
    assert bn.momentum is not None
    if bn.num_batches_tracked is not None:
        bn.num_batches_tracked.add_(1)
    out: torch.Tensor = BatchNormSiLUBF16.apply(
        x, bn.weight, bn.bias, bn.running_mean, bn.running_var, float(bn.momentum), float(bn.eps)
    )
    return out


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


def _channels_last_row_stride(t: torch.Tensor) -> int | None:
    """The distance between pixels (elements) when ``t`` [N, C, H, W] is channels last with rows of C
    values, possibly a channel slice of a wider tensor; None for any other layout."""
    n, c, h, w = t.shape
    sn, sc, sh, sw = t.stride()
    if min(n, c, h, w) < 2 or sc != 1 or sw < c:
        return None
    return sw if (sh == w * sw and sn == h * w * sw) else None


class BatchNormSiLUBF16(torch.autograd.Function):
    """Training-mode BatchNorm followed by SiLU, forward and backward in the fused kernel."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        x: torch.Tensor,
        weight: torch.Tensor,
        bias: torch.Tensor,
        running_mean: torch.Tensor,
        running_var: torch.Tensor,
        momentum: float,
        eps: float,
    ) -> torch.Tensor:
        lib = load_kernel()
        assert lib is not None
        n, c, h, w = x.shape
        z = torch.empty_like(x, memory_format=torch.channels_last)  # [N, C, H, W] bf16
        mean = torch.empty(c, dtype=torch.float32)
        invstd = torch.empty(c, dtype=torch.float32)
        rc = lib.bn_silu_forward(
            _ptr(x), _ptr(z), n * h * w, c, _ptr(weight), _ptr(bias), eps, momentum,
            _ptr(running_mean), _ptr(running_var), _ptr(mean), _ptr(invstd), torch.get_num_threads(),
        )
        if rc != 0:
            raise MemoryError(f"fused BatchNorm+SiLU forward ran out of memory for an input of shape {tuple(x.shape)}")
        ctx.save_for_backward(x, weight, bias, mean, invstd)
        return z

    @staticmethod
    def backward(ctx: Any, grad_z: torch.Tensor) -> tuple[torch.Tensor | None, ...]:  # type: ignore[override]
        lib = load_kernel()
        assert lib is not None
        x, weight, bias, mean, invstd = ctx.saved_tensors
        n, c, h, w = x.shape
        grad_z = grad_z.to(torch.bfloat16)
        row_stride = _channels_last_row_stride(grad_z)
        if row_stride is None:
            grad_z = grad_z.contiguous(memory_format=torch.channels_last)
            row_stride = c
        grad_x = torch.empty_like(x, memory_format=torch.channels_last)
        grad_weight = torch.empty(c, dtype=torch.float32)
        grad_bias = torch.empty(c, dtype=torch.float32)
        rc = lib.bn_silu_backward(
            _ptr(x), _ptr(grad_z), row_stride, _ptr(grad_x), n * h * w, c, _ptr(weight), _ptr(bias), _ptr(mean),
            _ptr(invstd), _ptr(grad_weight), _ptr(grad_bias), torch.get_num_threads(),
        )
        if rc != 0:
            raise MemoryError(f"fused BatchNorm+SiLU backward ran out of memory for an input of shape {tuple(x.shape)}")
        return grad_x, grad_weight, grad_bias, None, None, None, None
