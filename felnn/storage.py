"""Durable files: atomic writes, checksummed checkpoints and one run per folder.

Every file felnn writes goes through :func:`atomic_write_bytes`: the bytes go to a
temporary file with a unique name in the same folder, are flushed to disk, and then
replace the target in one ``os.replace``. A reader, a concurrent run or a kill at any
instant sees either the old file or the new one, never a torn one, and an interrupted
write never destroys the previous good file.

Checkpoints (:func:`save_checkpoint`) carry a SHA-256 digest of their contents, which
:func:`load_checkpoint` verifies; the previous good checkpoint is kept beside the
latest as ``<name>.prev.pt`` and used, with a warning, when the latest is damaged.

:class:`RunLock` makes a second run in the same folder refuse, naming the PID that
holds it. The lock is an ``flock`` on ``<folder>/.lock``, which the kernel releases
when its process exits in any way, so a lock left by a killed run is stale by
construction and is taken over.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import math
import os
import secrets
import signal
import warnings
from pathlib import Path

__all__ = [
    "CHECKPOINT_FORMAT",
    "CorruptFileError",
    "RunLock",
    "RunLockedError",
    "atomic_savefig",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "cache_dir",
    "digest",
    "finite_json",
    "load_checkpoint",
    "previous_checkpoint",
    "read_sealed_json",
    "save_checkpoint",
    "source_digest",
    "write_sealed_json",
]

#: Version of the checkpoint layout; a file of another version is refused.
CHECKPOINT_FORMAT = 2

#: Test hook: ``"<which>:<stage>:<signal>"`` sends ``signal`` to this process during an
#: atomic write, at ``stage`` ``"mid"`` (half the bytes written) or ``"replace"`` (all
#: written, not yet renamed). ``which`` is the n-th write of the process (1-based), a
#: file name (its first write), or ``name#k`` (its k-th write). Used by the
#: fault-injection tests.
FAULT_ENV = "FELNN_FAULT_WRITE"


class CorruptFileError(RuntimeError):
    """A file felnn wrote earlier is unreadable, truncated, or fails its checksum."""


class RunLockedError(RuntimeError):
    """Another live process holds the run folder."""


# ---------------------------------------------------------------------- atomic writes
_writes = 0


_writes_by_name: dict[str, int] = {}


def _fault(stage: str, path: Path) -> None:
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return
    try:
        which, at, sig = spec.rsplit(":", 2)
        signum = getattr(signal, sig if sig.startswith("SIG") else f"SIG{sig}")
    except (ValueError, AttributeError):
        raise ValueError(f"{FAULT_ENV}={spec!r} must be '<n or file name>:<mid|replace>:<signal>'") from None
    if which.isdigit():
        hit = _writes == int(which)
    else:
        name, _, k = which.partition("#")
        hit = path.name == name and _writes_by_name.get(name) == int(k or 1)
    if hit and at == stage:
        os.kill(os.getpid(), signum)


def _temp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` so that no reader or crash ever sees a partial file.

    Returns:
        The path written.
    """
    global _writes
    path = Path(path)
    _writes += 1
    _writes_by_name[path.name] = _writes_by_name.get(path.name, 0) + 1
    tmp = _temp_name(path)
    try:
        with open(tmp, "wb") as f:
            half = len(data) // 2
            f.write(data[:half])
            f.flush()
            _fault("mid", path)
            f.write(data[half:])
            f.flush()
            os.fsync(f.fileno())
        _fault("replace", path)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """:func:`atomic_write_bytes` of UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def finite_json(value):
    """``value`` with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(v) for v in value]
    return value


def atomic_write_json(path: str | Path, value, indent: int | None = 1) -> Path:
    """Write ``value`` as strict JSON (non-finite floats become null), atomically."""
    return atomic_write_text(path, json.dumps(finite_json(value), indent=indent, allow_nan=False))


def _sealed_digest(value: dict) -> str:
    body = {k: v for k, v in value.items() if k != "sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, allow_nan=False).encode()).hexdigest()


def write_sealed_json(path: str | Path, value: dict) -> Path:
    """Write a JSON object atomically with a SHA-256 of its canonical form in its
    ``"sha256"`` field (non-finite numbers become null), for :func:`read_sealed_json`."""
    body = finite_json(value)
    return atomic_write_json(path, {**body, "sha256": _sealed_digest(body)}, indent=None)


def read_sealed_json(path: str | Path, what: str = "cache entry") -> dict | None:
    """The object :func:`write_sealed_json` wrote, without its digest; None if the file
    is missing, and None with a warning (naming ``what`` and the path) if it is
    unreadable, not an object, or fails its checksum (damaged or edited)."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        warnings.warn(f"{what} {path} is unreadable ({e}); recomputing it", stacklevel=2)
        return None
    if not isinstance(data, dict) or data.get("sha256") != _sealed_digest(data):
        warnings.warn(f"{what} {path} fails its checksum (damaged); recomputing it", stacklevel=2)
        return None
    data.pop("sha256")
    return data


def atomic_savefig(fig, path: str | Path, **kwargs) -> Path:
    """``fig.savefig`` into memory, then :func:`atomic_write_bytes`."""
    path = Path(path)
    buf = io.BytesIO()
    fig.savefig(buf, format=path.suffix.lstrip(".") or "png", **kwargs)
    return atomic_write_bytes(path, buf.getvalue())


# ---------------------------------------------------------------------- checkpoints
def _feed(h, value) -> None:
    import torch  # here, not at the top: the command line imports this module first

    if isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        if t.numel():
            h.update(t.view(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(value, dict):
        h.update(f"D{len(value)}".encode())
        for k in sorted(value, key=repr):
            _feed(h, k)
            _feed(h, value[k])
    elif isinstance(value, (list, tuple)):
        h.update(f"{'L' if isinstance(value, list) else 'U'}{len(value)}".encode())
        for v in value:
            _feed(h, v)
    elif value is None or isinstance(value, (bool, int, float, str)):
        h.update(f"{type(value).__name__}:{value!r};".encode())
    else:
        raise TypeError(f"checkpoints hold tensors and plain data only, got {type(value).__name__}")


def digest(value) -> str:
    """SHA-256 of tensors and plain data (dicts, lists, tuples, numbers, strings, None).

    Covers every tensor's dtype, shape and bytes, and every key and value, so that one
    flipped bit anywhere changes it.
    """
    h = hashlib.sha256()
    _feed(h, value)
    return h.hexdigest()


def previous_checkpoint(path: str | Path) -> Path:
    """Where the checkpoint before ``path`` is kept: ``checkpoint.pt`` -> ``checkpoint.prev.pt``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def save_checkpoint(path: str | Path, data: dict) -> Path:
    """Write ``data`` (tensors and plain data) with its digest, keeping the previous one.

    The file loads with ``torch.load(path, weights_only=True)``; its keys are those of
    ``data`` plus ``"format"`` and ``"sha256"``. At every instant ``path`` is a complete
    checkpoint (the old or the new one).
    """
    import torch

    path = Path(path)
    if "sha256" in data or "format" in data:
        raise ValueError("checkpoint data must not use the reserved keys 'sha256' and 'format'")
    payload = {**data, "format": CHECKPOINT_FORMAT}
    payload["sha256"] = digest(payload)
    buf = io.BytesIO()
    torch.save(payload, buf)
    if path.exists():
        # The latest becomes the previous one only if it verifies (a damaged latest must
        # never replace a good previous one) and differs from the new one. A copy, not a
        # hard link, so that damage to one file cannot reach the other.
        try:
            current = _read_checkpoint(path)
        except CorruptFileError:
            current = None
        if current is not None and digest({**current, "format": CHECKPOINT_FORMAT}) != payload["sha256"]:
            atomic_write_bytes(previous_checkpoint(path), path.read_bytes())
    return atomic_write_bytes(path, buf.getvalue())


def _read_checkpoint(path: Path) -> dict:
    import torch

    try:
        data = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as e:  # torch raises RuntimeError, UnpicklingError, EOFError, ...
        raise CorruptFileError(f"{path} is not a readable checkpoint (truncated or damaged: {type(e).__name__})") from e
    if not isinstance(data, dict) or "sha256" not in data:
        raise CorruptFileError(f"{path} is not a felnn checkpoint (no checksum)")
    if data.get("format") != CHECKPOINT_FORMAT:
        raise CorruptFileError(
            f"{path} has checkpoint format {data.get('format')!r}; this felnn reads format {CHECKPOINT_FORMAT}"
        )
    stored = data.pop("sha256")
    try:
        actual = digest(data)
    except TypeError as e:
        raise CorruptFileError(f"{path} holds data a checkpoint never holds: {e}") from e
    if stored != actual:
        raise CorruptFileError(f"{path} fails its checksum (the file is damaged)")
    del data["format"]
    return data


def load_checkpoint(path: str | Path) -> tuple[dict, Path] | None:
    """Read and verify the checkpoint at ``path``, falling back to the previous one.

    Returns:
        ``(data, path_read)``, or None when neither file exists.

    Raises:
        CorruptFileError: Every checkpoint that exists is damaged.
    """
    path = Path(path)
    errors = []
    for candidate in (path, previous_checkpoint(path)):
        if not candidate.exists():
            continue
        try:
            data = _read_checkpoint(candidate)
        except CorruptFileError as e:
            errors.append(str(e))
            continue
        if errors:
            warnings.warn(f"{errors[0]}; resuming from the previous checkpoint {candidate}", stacklevel=2)
        return data, candidate
    if errors:
        raise CorruptFileError("; ".join(errors))
    return None


# ---------------------------------------------------------------------- private cache
#: Environment variable that overrides the cache folder.
CACHE_ENV = "FELNN_CACHE"


def cache_dir(*parts: str) -> Path:
    """A folder of the per-user cache, created private (mode 0700).

    The root is ``$FELNN_CACHE``, else ``$XDG_CACHE_HOME/felnn``, else
    ``~/.cache/felnn``. Generated code is imported from here, so a folder that another
    user owns is refused, and the subfolders (and a root felnn creates) are made private.

    Raises:
        PermissionError: The folder belongs to another user.
    """
    root = os.environ.get(CACHE_ENV)
    if not root:
        base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        root = str(Path(base) / "felnn")
    folder = Path(root, *parts)
    for level in [Path(root), *[Path(root, *parts[: i + 1]) for i in range(len(parts))]]:
        created = not level.exists()
        level.mkdir(parents=True, exist_ok=True, mode=0o700)
        st = level.stat()
        if hasattr(os, "getuid") and st.st_uid != os.getuid():
            raise PermissionError(
                f"cache folder {level} belongs to another user (uid {st.st_uid}); set {CACHE_ENV} to a folder of yours"
            )
        # Only the folders felnn made are made private: a root the user chose keeps its
        # mode; what felnn imports lives in its own private subfolders below it.
        if created or level != Path(root):
            if st.st_mode & 0o077:
                os.chmod(level, 0o700)
    return folder


@functools.cache
def source_digest() -> str:
    """SHA-256 of felnn's own code, Python and the native kernels' C: part of every
    cache key, so that a change to the code invalidates what it computed. Read once per
    process (a sweep keys every point with it)."""
    root = Path(__file__).parent
    digest = hashlib.sha256()
    for path in sorted([*root.rglob("*.py"), *root.rglob("*.c")]):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# ---------------------------------------------------------------------- run lock
try:
    import fcntl
except ImportError:  # Windows
    fcntl = None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class RunLock:
    """Exclusive use of a run folder by this process, as a context manager.

    Args:
        folder: The run folder; the lock file is ``folder / ".lock"``.

    Raises:
        RunLockedError: On entry, when another live process holds the folder.
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.path = self.folder / ".lock"
        self._fd: int | None = None

    def _holder(self) -> str:
        try:
            text = self.path.read_text().strip()
        except OSError:
            text = ""
        return f"PID {text}" if text.isdigit() else "a process whose PID is not yet written"

    def acquire(self) -> RunLock:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            if fcntl is not None:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    raise RunLockedError(
                        f"{self.folder} is in use by another felnn run ({self._holder()}); "
                        "wait for it to finish, or give this run another name"
                    ) from None
            else:
                text = os.read(fd, 64).decode(errors="replace").strip()
                if text.isdigit() and int(text) != os.getpid() and _pid_alive(int(text)):
                    raise RunLockedError(f"{self.folder} is in use by another felnn run (PID {text})")
            os.ftruncate(fd, 0)
            os.lseek(fd, 0, os.SEEK_SET)
            os.write(fd, f"{os.getpid()}\n".encode())
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        self._remove_stale_temporaries()
        return self

    def _remove_stale_temporaries(self) -> None:
        # Temporaries of killed writers: ".<name>.<pid>.<token>.tmp".
        for tmp in self.folder.glob(".*.tmp"):
            parts = tmp.name.split(".")
            if len(parts) >= 4 and parts[-3].isdigit() and not _pid_alive(int(parts[-3])):
                tmp.unlink(missing_ok=True)

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            os.ftruncate(self._fd, 0)
        except OSError:
            pass
        if fcntl is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
