"""Damaged stores: reads that name the store, the array and the chunk that could not be read.

A truncated or corrupt chunk makes zarr's codec raise (``RuntimeError: Zstd decompression error``) with
nothing in the message to say where; a missing array raises a bare ``KeyError``; a garbage ``zarr.json``
raises ``JSONDecodeError``. :func:`read` turns all of them into :class:`DamagedStore`, whose message is one
line: ``<store>: array 'images' chunk (3, 0, 0, 0) (images/c/3/0/0/0) cannot be read: <codec error>``.
A store that cannot be *reached* (:data:`UNREACHABLE`: the network or the object store is away) is not
damaged: those errors pass through as they are, so a job retries rather than failing.
"""

from __future__ import annotations

import itertools
import math

import numpy as np


def _unreachable() -> tuple[type[BaseException], ...]:
    kinds: list[type[BaseException]] = [ConnectionError, TimeoutError, BlockingIOError, InterruptedError]
    try:  # botocore's connection and HTTP client errors (S3 through s3fs) are not the builtin ConnectionError
        from botocore.exceptions import ConnectionError as BotoConnectionError
        from botocore.exceptions import HTTPClientError
    except ImportError:  # no S3 support installed
        return tuple(kinds)
    return (*kinds, BotoConnectionError, HTTPClientError)


UNREACHABLE = _unreachable()  # a store, or the network to it, away for now: not a damaged store


class DamagedStore(ValueError):
    """A store whose metadata or data cannot be read. ``store``, ``array`` and ``chunk`` say where."""

    def __init__(self, message: str, *, store: str = "", array: str | None = None,
                 chunk: tuple[int, ...] | None = None) -> None:
        super().__init__(message)
        self.store, self.array, self.chunk = store, array, chunk


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def bad_chunk(arr, limit: int = 100_000) -> tuple[int, ...] | None:
    """The first chunk of ``arr`` that cannot be decoded (None if all can, or the grid is too large)."""
    shape, chunks = tuple(arr.shape), tuple(arr.chunks)
    if not shape:
        return None
    grid = [max(1, math.ceil(s / c)) for s, c in zip(shape, chunks, strict=True)]
    if math.prod(grid) > limit:
        return None
    for idx in itertools.product(*(range(n) for n in grid)):
        sel = tuple(slice(i * c, min((i + 1) * c, s)) for i, c, s in zip(idx, chunks, shape, strict=True))
        try:
            arr[sel]
        except Exception:
            return idx
    return None


def array(group, name: str, store: str):
    """``group[name]``, or :class:`DamagedStore` when the array is missing or its metadata unreadable."""
    try:
        return group[name]
    except KeyError as exc:
        raise DamagedStore(f"{store}: array {name!r} is missing", store=store, array=name) from exc
    except UNREACHABLE:
        raise
    except Exception as exc:
        raise DamagedStore(f"{store}: array {name!r} has unreadable metadata ({_one_line(exc)})",
                           store=store, array=name) from exc


def read(group, name: str, store: str, sel=Ellipsis) -> np.ndarray:
    """``group[name][sel]`` as a numpy array; on failure :class:`DamagedStore` naming array and chunk."""
    arr = array(group, name, store)
    try:
        return np.asarray(arr[sel])
    except UNREACHABLE:
        raise
    except Exception as exc:
        chunk = bad_chunk(arr)
        where = ""
        if chunk is not None:
            where = f" chunk {chunk} ({name}/c/{'/'.join(map(str, chunk))})"
        raise DamagedStore(f"{store}: array {name!r}{where} cannot be read ({_one_line(exc)})",
                           store=store, array=name, chunk=chunk) from exc


def open_group(url: str, mode: str, store_kind: str):
    """``zarr.open_group``; a garbage ``zarr.json`` becomes :class:`DamagedStore` (missing group: as zarr)."""
    import json

    import zarr

    try:
        # a store opened to write must see what it writes: zarr would look new arrays up in the root's
        # consolidated metadata (written by finalise), which still describes the old ones
        return zarr.open_group(url, mode=mode, zarr_format=3, **({} if mode == "r" else {"use_consolidated": False}))
    except (FileNotFoundError, zarr.errors.GroupNotFoundError, FileExistsError, zarr.errors.ContainsGroupError,
            zarr.errors.ContainsArrayError):
        raise
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError, ValueError, KeyError) as exc:
        raise DamagedStore(f"{url}: the {store_kind} store's zarr.json cannot be read ({_one_line(exc)})",
                           store=url, array=None) from exc
