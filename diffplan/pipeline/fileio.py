"""Every byte an artifact holds is written here, through ordinary file writes.

One place for the writes means one place where a full disk or a read-only
folder shows up: as an `OSError` (ENOSPC, EROFS, ...), which the cache turns
into a one-line error, never as a crash. Large arrays are not written through
a memory map: a page of a map that cannot be backed on a full disk kills the
process with SIGBUS, which nothing can catch. `NpyWriter` reserves the file's
whole size up front (`posix_fallocate`) and then writes it in order, so a disk
that is too small fails before the work starts.

Nothing here unpickles: `.npy` files are read with `allow_pickle=False` and
`.pt` files with `weights_only=True` by their readers.
"""
from __future__ import annotations

import errno
import io
import json
import os
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = [
    "DISK_ERRNOS", "write_bytes", "write_text", "write_json", "replace_text", "save_npy", "save_torch",
    "save_figure", "NpyWriter",
]

#: The errors that mean "the disk or folder cannot take this write", not a bug.
DISK_ERRNOS = frozenset({errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EPERM, errno.EDQUOT, errno.EFBIG})


def _open(path: Path) -> IO[bytes]:
    """The one call that opens an artifact file for writing (tests inject disk faults here)."""
    return open(path, "wb")


def write_bytes(path: Path | str, data: bytes) -> None:
    with _open(Path(path)) as f:
        f.write(data)


def write_text(path: Path | str, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: Path | str, obj: Any, **kwargs: Any) -> None:
    write_text(path, json.dumps(obj, **kwargs) + "\n")


def replace_text(path: Path | str, text: str) -> None:
    """A file outside the cache (a report, a sidecar, a new problem file) written whole or not at
    all: to a scratch name beside it, then renamed over it; the scratch file is removed on a fault."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write_text(tmp, text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def save_npy(path: Path | str, arr: np.ndarray) -> None:
    """`np.save` through a plain file (no pickled objects: object arrays are refused)."""
    arr = np.asanyarray(arr)
    if arr.dtype.hasobject:
        raise TypeError(f"refusing to save an object array to {path}")
    with _open(Path(path)) as f:
        np.save(f, arr, allow_pickle=False)


def save_torch(obj: Any, path: Path | str) -> None:
    """`torch.save` into memory, then one plain write: a full disk raises OSError, not a torch error."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    write_bytes(path, buf.getvalue())


def save_figure(fig, path: Path | str, **kwargs: Any) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png", **kwargs)
    write_bytes(path, buf.getvalue())


def _reserve(f: IO[bytes], nbytes: int) -> None:
    """Ask the filesystem for the blocks now; filesystems that cannot say are written as they come."""
    try:
        os.posix_fallocate(f.fileno(), 0, nbytes)
    except AttributeError:  # pragma: no cover - not on this platform
        pass
    except OSError as exc:
        if exc.errno in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
            return
        raise


class NpyWriter:
    """A `.npy` file of a known shape, written one leading-axis slice at a time, in order.

        with NpyWriter(path, (K, N, d), np.float32) as w:
            for k in range(K):
                w.write(k, snapshot_k)   # an (N, d) array
    """

    def __init__(self, path: Path | str, shape: tuple[int, ...], dtype=np.float32):
        self.path = Path(path)
        self.shape = tuple(int(s) for s in shape)
        self.dtype = np.dtype(dtype)
        header = io.BytesIO()
        np.lib.format.write_array_header_1_0(
            header, {"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False,
                     "shape": self.shape})
        self._header = header.getvalue()
        self._slice = int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize
        self.nbytes = len(self._header) + self.shape[0] * self._slice
        self._f = _open(self.path)
        try:
            _reserve(self._f, self.nbytes)
            self._f.write(self._header)
        except BaseException:
            self._f.close()
            raise
        self._next = 0

    def write(self, k: int, arr: np.ndarray) -> None:
        if k != self._next:
            raise ValueError(f"{self.path.name}: slice {k} written out of order (expected {self._next})")
        a = np.ascontiguousarray(arr, dtype=self.dtype)
        if a.shape != self.shape[1:]:
            raise ValueError(f"{self.path.name}: slice of shape {a.shape}, expected {self.shape[1:]}")
        self._f.write(a.tobytes())
        self._next += 1

    def close(self) -> None:
        if self._f.closed:
            return
        self._f.close()
        if self._next != self.shape[0]:
            raise ValueError(f"{self.path.name}: {self._next} of {self.shape[0]} slices written")

    def __enter__(self) -> "NpyWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self._f.close()
