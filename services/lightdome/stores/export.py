"""A store as a zip stream, read and sent a chunk at a time (memory stays at one chunk, whatever its size).

Entries are stored, not compressed: zarr chunks are compressed already. The archive holds the store's
folder, ``<id>.zarr/...``, so unpacking it gives a store any zarr reader opens.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Iterator
from pathlib import Path

CHUNK = 1 << 20


class ExportTooLarge(ValueError):
    pass


def files_of(store: Path, max_bytes: int, max_files: int = 1_000_000) -> list[tuple[str, Path, int]]:
    """(name in the archive, path, size) of every file of ``store``; ExportTooLarge past the limits.
    Symbolic links inside the store are skipped (an export never reads outside the store)."""
    out, total = [], 0
    for dirpath, dirnames, names in os.walk(store):
        dirnames[:] = sorted(d for d in dirnames if not os.path.islink(os.path.join(dirpath, d)))
        for name in sorted(names):
            path = Path(dirpath, name)
            if path.is_symlink() or not path.is_file():
                continue
            size = path.stat().st_size
            total += size
            out.append((f"{store.name}/{path.relative_to(store).as_posix()}", path, size))
            if total > max_bytes or len(out) > max_files:
                raise ExportTooLarge(f"{store.name} is larger than this service exports ({max_bytes} bytes, "
                                     f"{max_files} files); copy it from the objects folder instead")
    return out


class _Sink:
    """A write-only file that hands out what was written since the last :meth:`take`."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []
        self._pos = 0

    def write(self, b) -> int:
        self._parts.append(bytes(b))
        self._pos += len(b)
        return len(b)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def take(self) -> bytes:
        out, self._parts = b"".join(self._parts), []
        return out


def zip_stream(files: list[tuple[str, Path, int]], chunk: int = CHUNK) -> Iterator[bytes]:
    """The zip archive of ``files`` (from :func:`files_of`), piece by piece."""
    sink = _Sink()
    with zipfile.ZipFile(sink, "w", zipfile.ZIP_STORED) as zf:
        for arcname, path, size in files:
            info = zipfile.ZipInfo(arcname, date_time=(1980, 1, 1, 0, 0, 0))  # same bytes for the same store
            info.file_size = size
            with open(path, "rb") as src, zf.open(info, "w") as dst:
                while block := src.read(chunk):
                    dst.write(block)
                    yield sink.take()
            yield sink.take()
    yield sink.take()
