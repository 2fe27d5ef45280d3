"""Small C kernels beside the torch code, compiled on first use and cached.

The batched engine's inner loops (one control period of B arms, one learning step of
B learners) are many tiny operations per arm: in torch each is a kernel launch over
the batch, and the launches, not the arithmetic, bound the speed. Here they are plain
C loops with the arm index innermost, which the compiler vectorizes across arms.

:func:`load` compiles ``<name>.c`` of this folder with the system C compiler (``cc``,
or ``$CC``) into the per-user cache (``felnn.storage.cache_dir("native")``), named by a
hash of the source, the flags and the CPU, written atomically, and loads it with
ctypes. Without a compiler, or with ``FELNN_NATIVE=0`` (read when a kernel is first
loaded in a process), it returns None and the callers take their torch path (same
numbers to rounding, slower on CPU).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from functools import cache
from pathlib import Path

import numpy as np

from felnn import storage

__all__ = ["NATIVE_ENV", "as_pointer", "available", "function", "load"]

#: Set to ``0`` to never compile or load a kernel (the torch paths are then used).
NATIVE_ENV = "FELNN_NATIVE"

_HERE = Path(__file__).parent
# -march=native: the library is keyed by the CPU it was built on (below), so a cache
# shared between machines never serves one CPU's code to another. libmvec gives the
# arm loops vectorized sin, cos and tanh without -ffast-math (which would drop NaN).
# -ffp-contract=off: no fused multiply-add, so that a loop's vector body and its
# scalar remainder give the same bits (an arm's result never depends on its lane).
_FLAGS = ["-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-fopenmp-simd", "-fPIC", "-shared"]
_LIBMVEC = ["-DFELNN_LIBMVEC", "-lmvec"]


def _cpu_signature() -> str:
    text = platform.machine() + platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "model name", "Features", "CPU part")):
                    text += line
                    if line.startswith(("flags", "Features")):
                        break
    except OSError:
        pass
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def available() -> bool:
    """Whether native kernels may be used here (``FELNN_NATIVE`` not ``0`` and a C compiler)."""
    if os.environ.get(NATIVE_ENV, "1").strip() in ("0", "false", "no", "off"):
        return False
    return shutil.which(os.environ.get("CC", "cc")) is not None


def _compiler_signature() -> str:
    """The compiler and its version: part of a library's name, so that another compiler
    never serves a library built by this one."""
    cc = os.environ.get("CC", "cc")
    try:
        done = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30)
        return cc + (done.stdout.splitlines() or [""])[0]
    except (OSError, subprocess.SubprocessError):
        return cc


def _compile(source: Path, target: Path) -> bool:
    cc = os.environ.get("CC", "cc")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / target.name
        # libmvec is glibc's (elsewhere, musl or macOS, the scalar libm is used), and a
        # compiler without -march=native gets the generic target.
        generic = [f for f in _FLAGS if f != "-march=native"]
        for flags, extra in ((_FLAGS, _LIBMVEC), (_FLAGS, []), (generic, [])):
            cmd = [cc, *flags, str(source), "-o", str(out), *extra, "-lm"]
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode == 0:
                storage.atomic_write_bytes(target, out.read_bytes())
                return True
        warnings.warn(f"could not compile {source.name} ({' '.join(cmd)}): {done.stderr.strip()[:500]}", stacklevel=3)
        return False


@cache
def load(name: str) -> ctypes.CDLL | None:
    """The compiled kernel library ``name`` (``felnn/native/<name>.c``), or None when
    native kernels are unavailable (see the module docstring)."""
    if not available():
        return None
    source = _HERE / f"{name}.c"
    key = hashlib.sha256(source.read_bytes() + " ".join(_FLAGS + _LIBMVEC).encode() + _cpu_signature().encode()
                         + _compiler_signature().encode())  # fmt: skip
    target = storage.cache_dir("native") / f"{name}-{key.hexdigest()[:16]}.so"
    if not target.exists() and not _compile(source, target):
        return None
    try:
        return ctypes.CDLL(str(target))
    except OSError as e:
        warnings.warn(f"could not load {target}: {e}; using the torch path", stacklevel=2)
        return None


#: Argument kinds of :func:`function`: ``"i"`` a C int, ``"d"`` a double, ``"p"`` a pointer.
_KINDS = {"i": ctypes.c_int, "d": ctypes.c_double, "p": ctypes.c_void_p}


@cache
def function(name: str, symbol: str, signature: str):
    """The typed C function ``symbol`` of kernel library ``name`` (int result), or None
    when native kernels are unavailable; ``signature`` gives each argument's kind
    (``"i"``, ``"d"``, ``"p"``), e.g. ``"iipd"``."""
    lib = load(name)
    if lib is None:
        return None
    fn = getattr(lib, symbol)
    fn.restype = ctypes.c_int
    fn.argtypes = [_KINDS[k] for k in signature]
    return fn


def as_pointer(array: np.ndarray, dtype=np.float64) -> int:
    """The address of a C-contiguous numpy array of ``dtype``, for a kernel argument
    (the caller keeps the array alive over the call)."""
    if array.dtype != dtype or not array.flags.c_contiguous:
        raise ValueError(f"native kernels need C-contiguous {np.dtype(dtype).name} arrays, got {array.dtype}")
    return array.ctypes.data
