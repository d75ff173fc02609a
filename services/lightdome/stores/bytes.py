"""Honest bytes of a BTF store (docs/stores.md, "Bytes"): what a renderer reads against what was captured.

:func:`byte_counts` lists every object of the store as stored (compressed chunks and ``zarr.json`` files,
through fsspec for a URL) and sorts them into the renderer's appearance, geometry and metadata
(:data:`~lightdome.stores.storage.APPEARANCE_ARRAYS`, :data:`~lightdome.stores.storage.GEOMETRY_ARRAYS`)
and everything else; :func:`object_pixels` is the raw captured pixels it is measured against.
``BTFStore.byte_counts`` and ``BTFStore.object_pixels`` delegate here.
"""

from __future__ import annotations

import numpy as np
import zarr

from lightdome.stores.storage import (
    APPEARANCE_ARRAYS,
    BITS_SUFFIX,
    FIX_SUFFIX,
    GEOMETRY_ARRAYS,
    OFFSET_SUFFIX,
    SCALE_SUFFIX,
    VALUES_SUFFIX,
)


def listing(group: zarr.Group, url: str = "") -> dict[str, int]:
    """key → bytes of every object of the store as stored (chunks after the codecs, zarr.json files),
    through fsspec for a URL (s3://…, with the usual fsspec configuration) and for a local path; without
    ``url``, through the group's zarr store."""
    if url:
        import fsspec

        fs, root = fsspec.core.url_to_fs(url)
        root = root.rstrip("/")
        found = fs.find(root, detail=True)
        return {k[len(root):].lstrip("/"): int(v.get("size") or 0) for k, v in found.items()
                if v.get("type", "file") == "file"}
    from zarr.core.sync import sync

    store = group.store

    async def sizes():
        return {k: await store.getsize(k) async for k in store.list()}

    return sync(sizes())


def object_pixels(group: zarr.Group) -> tuple[int, int, str]:
    """(object pixels summed over the frames, frames, source): the pixels of the capture's images that
    show the object, from the pipeline's silhouette masks (``silhouettes/masks``, one per captured frame),
    read frame by frame. Without masks: the observed texels (``samples/texels_seen``) summed over
    samples, a stand-in (texels are finer than pixels, so it overstates the pixels)."""
    g = group
    if "silhouettes/masks" in g:
        arr = g["silhouettes/masks"]
        n = sum(int(np.count_nonzero(arr[i])) for i in range(arr.shape[0]))
        return n, int(arr.shape[0]), "silhouettes/masks"
    seen = np.asarray(g["samples/texels_seen"][...]).astype(np.int64)
    return int(seen.sum()), int(seen.shape[1]), "samples/texels_seen"


def byte_counts(sizes: dict[str, int], pixels: tuple[int, int, str]) -> dict:
    """Honest bytes of the store (docs/stores.md, "Bytes") from its :func:`listing` ``sizes`` and its
    :func:`object_pixels` ``pixels``: every byte a renderer reads to render the object, as stored
    (compressed chunks and metadata), split into ``appearance`` (:data:`APPEARANCE_ARRAYS`), ``geometry``
    (:data:`GEOMETRY_ARRAYS`) and ``metadata`` (the root ``zarr.json`` with its consolidated metadata and
    the ``zarr.json`` of those arrays and their groups), their sum ``renderer``; ``other`` = everything
    else (intermediate results, quality figures), ``total`` = the whole store; ``arrays`` = chunk bytes
    per array. Against the raw captured pixels of the object: ``raw_object_bytes`` = object pixels over
    all frames × 3 (8-bit RGB) and ``compression_ratio`` = raw_object_bytes / renderer."""
    kind_of = {n: "appearance" for n in APPEARANCE_ARRAYS} | {n: "geometry" for n in GEOMETRY_ARRAYS}
    for n, k in list(kind_of.items()):
        kind_of[n + SCALE_SUFFIX] = kind_of[n + OFFSET_SUFFIX] = kind_of[n + FIX_SUFFIX] = k
        kind_of[n + VALUES_SUFFIX] = kind_of[n + BITS_SUFFIX] = k
    groups = {n.rsplit("/", 1)[0] for n in kind_of}
    out = {"appearance": 0, "geometry": 0, "metadata": 0, "other": 0}
    arrays: dict[str, int] = {}
    for key, size in sizes.items():
        if key == "zarr.json" or key.endswith("/zarr.json"):
            node = key[: -len("zarr.json")].rstrip("/")
            out["metadata" if node == "" or node in kind_of or node in groups else "other"] += size
            continue
        name = key.split("/c/", 1)[0] if "/c/" in key else key.rsplit("/", 1)[0]
        arrays[name] = arrays.get(name, 0) + size
        out[kind_of.get(name, "other")] += size
    renderer = out["appearance"] + out["geometry"] + out["metadata"]
    n_pixels, frames, source = pixels
    raw = n_pixels * 3
    return {**out, "renderer": renderer, "total": renderer + out["other"],
            "arrays": dict(sorted(arrays.items(), key=lambda kv: -kv[1])),
            "object_pixels": n_pixels, "frames": frames, "pixels_source": source,
            "raw_object_bytes": raw, "compression_ratio": raw / renderer if renderer else None}
