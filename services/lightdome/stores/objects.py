"""Delete and rename of the BTF stores in an objects folder (``<root>/<id>.zarr``), never under a writer.

A job writes its store beside the object as ``<id>.zarr.partial-<job>`` and renames it into place when it
succeeds (``lightdome.pipeline.stages.partial_path``); while such a partial store is not failed or
cancelled, someone is writing that object, so delete and rename refuse (:class:`StoreBusy`). No job writes
an object in place, so a store that still says ``status: running`` was left by an interrupted writer
(an in-process run, an older version): it can be deleted, not renamed. Delete
first renames the store to a name no reader lists (``<id>.zarr.deleted-<random>``), then removes it, so a
reader sees the whole store or nothing. Rename never replaces an existing target (``RENAME_NOREPLACE``).
"""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path

from lightdome.stores.capture import group_attrs, is_capture_store

# a partial store in these states will never be installed (the job failed or was cancelled)
_DEAD_STATES = ("failed", "cancelled")


class StoreMissing(LookupError):
    pass


class StoreBusy(RuntimeError):
    """A job is writing the store (or the name), or the store is not a BTF store this folder may touch."""


class StoreExists(FileExistsError):
    pass


def writers(root: Path, object_id: str) -> list[str]:
    """Why ``<id>.zarr`` is being written, one sentence per writer (empty: nobody writes it)."""
    out = []
    for partial in sorted(root.glob(f"{object_id}.zarr.partial-*")):
        job = partial.name.rsplit(".partial-", 1)[1]
        status = (group_attrs(partial) or {}).get("status")  # unreadable: still being created
        if status not in _DEAD_STATES:
            out.append(f"job {job} is writing a new store for {object_id!r} ({partial.name}, status "
                       f"{status or 'starting'})")
    return out


def _check_deletable(root: Path, object_id: str) -> Path:
    store = root / f"{object_id}.zarr"
    if not store.is_symlink() and not (store / "zarr.json").exists():
        raise StoreMissing(f"unknown object {object_id!r} (no store {store.name} in the objects folder)")
    if is_capture_store(store):
        raise StoreBusy(f"{store.name} is a capture store; captures are never deleted or renamed here")
    busy = writers(root, object_id)
    if busy:
        raise StoreBusy("; ".join(busy) + "; wait for the job or cancel it first")
    return store


def _rename_noreplace(src: Path, dst: Path) -> None:
    """``src`` -> ``dst``, failing with StoreExists if ``dst`` exists (atomically where Linux allows)."""
    import ctypes

    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        fn = None
    if fn is not None:
        at_fdcwd, rename_noreplace = -100, 1
        if fn(at_fdcwd, os.fsencode(str(src)), at_fdcwd, os.fsencode(str(dst)), rename_noreplace) == 0:
            return
        err = ctypes.get_errno()
        if err == 17:  # EEXIST
            raise StoreExists(f"{dst.name} already exists")
        if err not in (22, 38, 95):  # EINVAL, ENOSYS, EOPNOTSUPP: the file system cannot; fall back
            raise OSError(err, os.strerror(err), str(src))
    if dst.exists() or dst.is_symlink():
        raise StoreExists(f"{dst.name} already exists")
    os.rename(src, dst)


def delete(root: str | Path, object_id: str) -> None:
    """Remove ``<id>.zarr``: out of sight at once (a rename), then from the disk."""
    root = Path(root)
    store = _check_deletable(root, object_id)
    trash = root / f"{object_id}.zarr.deleted-{uuid.uuid4().hex[:12]}"
    os.rename(store, trash)
    if trash.is_symlink():
        trash.unlink()
    else:
        shutil.rmtree(trash, ignore_errors=True)  # what is left is named .deleted-: never listed


def rename(root: str | Path, object_id: str, new_id: str) -> None:
    """``<id>.zarr`` -> ``<new_id>.zarr``; StoreExists when the new name is taken, StoreBusy when a job
    writes either name."""
    root = Path(root)
    store = _check_deletable(root, object_id)
    if (group_attrs(store) or {}).get("status") == "running":
        raise StoreBusy(f"{store.name} is incomplete (status 'running', left by an interrupted writer); "
                        "delete it or process the capture again")
    target = root / f"{new_id}.zarr"
    if target.exists() or target.is_symlink():
        raise StoreExists(f"object {new_id!r} already exists ({target.name}); choose another name or "
                          "delete it first")
    busy = [w for w in writers(root, new_id) if ".partial-" in w]
    if busy:
        raise StoreBusy("; ".join(busy) + "; choose another name")
    try:
        _rename_noreplace(store, target)
    except StoreExists as exc:
        raise StoreExists(f"object {new_id!r} already exists ({target.name})") from exc
