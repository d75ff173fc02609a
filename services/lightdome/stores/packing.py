"""Packing a BTF store: quantised, compressed storage of the arrays a renderer reads (docs/stores.md).

:func:`pack` rewrites the appearance and geometry arrays in place with a storage profile's dtypes (integers
with a float32 ``_scale`` companion) and Blosc/zstd, refits the residual coefficients against the
eigen-textures as stored, and replaces arrays a reader can derive (the texel normals) by their recipe.
``BTFStore.pack`` calls it; :meth:`BTFStore._a` reads what it wrote.
"""

from __future__ import annotations

import numpy as np

from lightdome.stores.btf import (
    APPEARANCE_ARRAYS,
    BITS_ARRAYS,
    BITS_ATTR,
    BITS_SUFFIX,
    COMPACT_ARRAY,
    DEFAULT_PROFILE,
    DELTA_ARRAYS,
    DELTA_ATTR,
    DERIVE_TOLERANCE,
    DERIVED,
    FIX_SUFFIX,
    GEOMETRY_ARRAYS,
    LAYOUT_ARRAYS,
    OFFSET_SUFFIX,
    PACKED_CHUNK_BYTES,
    SCALE_SUFFIX,
    STORAGE_PROFILES,
    VALUES_SUFFIX,
    ZSTD_LEVEL,
    BTFStore,
    best_shuffle,
    closest_barycentric,
    compact_entries,
    delta_encode,
    grid_points,
    on_vertex_grid,
    packed_chunks,
    packed_codec,
    quantise,
    quantise_affine,
)

FIX_MAX_FRACTION = 0.02  # texel faces listed as exceptions at most (beyond that the array is kept)


def pack(store: BTFStore, profile: str = DEFAULT_PROFILE, level: int = ZSTD_LEVEL, *, derive: bool = True,
         normal_smoothing_mm: float | None = None) -> dict:
    """Rewrite the arrays a renderer reads (:data:`APPEARANCE_ARRAYS`, :data:`GEOMETRY_ARRAYS`) in place
    with the dtypes of ``STORAGE_PROFILES[profile]`` and Blosc/zstd ``level`` with byte shuffle; names
    and shapes stay, chunks grow to :func:`packed_chunks`. A quantised array ``a`` is stored as integers
    with a float32 companion ``a_scale`` (size 1 on the axes it is shared along): value = a × a_scale. The coefficients are first
    refitted (least squares, per patch) against the eigen-textures as stored, so that a reader's
    ``coeffs @ basis`` is the nearest to the unpacked store's; then they are stored. Idempotent up to
    rounding; ``attrs.storage`` records the profile. Returns that record. Needs a writable store.

    ``derive``: the :data:`DERIVED` arrays whose derivation comes within :data:`DERIVE_TOLERANCE` of
    the stored values keep no chunks (the texel normals from ``mesh/vertex_normals``, written here: the
    pipeline's smoothed vertex normals, ``normal_smoothing_mm`` or the store's
    ``provenance.parameters.normal_smoothing_mm``); readers of :meth:`_a` derive them."""
    spec = STORAGE_PROFILES[profile]
    g = store.group
    names = [n for n in APPEARANCE_ARRAYS + GEOMETRY_ARRAYS if n in g]
    data = {n: store._a(n) for n in names}
    if "pca/coeffs" in data and "samples/valid" in g:
        # the renderer interpolates between valid samples only: the coefficients fill gave the others are
        # never read (an unpacked store keeps them), and at 1,000 frames they were 40 % of the store
        valid = np.asarray(store._a("samples/valid"), bool)
        data["pca/coeffs"] = np.where(valid[..., None], data["pca/coeffs"], 0).astype(np.float32)
    new: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
    def stored(n, x):  # (stored values, scale or None, offset or None)
        dtype, axes, *more = spec.get(n, (None, None))
        if dtype is None:  # not in the profile: as it is (float32 where it was quantised)
            return x, None, None
        if axes is None:
            return x.astype(dtype), None, None
        if more[1:] == ["affine"]:
            return quantise_affine(x, dtype, axes, more[0])
        return (*quantise(x, dtype, axes, *more), None)

    for n in names:
        new[n] = stored(n, data[n])
    grid = on_vertex_grid(data["mesh/vertices"]) if "mesh/vertices" in data else None
    if grid is not None:  # the pipeline's vertices (align): exact as uint16 steps from the grid's origin
        q, step, origin = grid
        new["mesh/vertices"] = (q, np.full((1, 3), step, np.float32), origin[None].astype(np.float32))
    if "pca/basis" in new and "pca/coeffs" in new and "pca/rank" in g:
        q, sc, _ = new["pca/basis"]
        as_read = q.astype(np.float32) * sc if sc is not None else q.astype(np.float32)
        coeffs = _refit(store, data["pca/coeffs"], data["pca/basis"], as_read)
        new["pca/coeffs"] = stored("pca/coeffs", coeffs)
    record = {}

    def write(n):
        q, sc, off = new[n]
        old = g[n]
        chunks, fill = packed_chunks(tuple(old.chunks), q), old.fill_value
        # written through the arrays create_array returns: the group's consolidated metadata (a packed
        # store packed again) still describes the old ones
        compact = n == COMPACT_ARRAY and q.ndim == 3 and "samples/valid" in g and "pca/rank" in g
        delta = n in DELTA_ARRAYS and q.dtype.kind in "iu" and q.ndim == 2
        bits = n in BITS_ARRAYS and q.dtype == bool and q.ndim == 2
        # a compact or bits array writes no chunks of its own, and differences take the byte shuffle: no
        # shuffle to choose for them
        codec = packed_codec(level, "shuffle" if compact or delta or bits else best_shuffle(q, level, chunks[0]))
        filters = None
        if delta:
            # neighbouring vertices and triangles are close: their differences, one coordinate (corner)
            # after the other (zarr's transpose codec), pack 2.7× (vertices) and 5× (triangles) smaller
            # than the values (the paper-scale can: 123 → 45 kB and 37 → 7 kB)
            from zarr.codecs import TransposeCodec

            q, filters = delta_encode(q), [TransposeCodec(order=(1, 0))]
        arr = g.create_array(n, shape=q.shape, chunks=chunks, dtype=q.dtype, fill_value=0 if compact else fill,
                             compressors=codec, filters=filters, overwrite=True)
        if delta:
            arr.attrs[DELTA_ATTR] = ("stored as differences along axis 0 (the first row as it is): values = "
                                     "cumulative sum along axis 0 in the array's dtype (wrapping)")
        vname, bname = n + VALUES_SUFFIX, n + BITS_SUFFIX
        if bits:
            # eight samples a byte: at 1,080 frames of 640×480 the bytes of the bools packed to 61 kB, their
            # bits to 19 kB (the store 191:1 -> 203:1); the array keeps its shape and no chunks
            packed = np.packbits(q, axis=1)
            g.create_array(bname, shape=packed.shape, chunks=(min(chunks[0], packed.shape[0]), packed.shape[1]),
                           dtype="uint8", fill_value=0, compressors=packed_codec(level), overwrite=True)[...] = packed
            arr.attrs[BITS_ATTR] = (f"{bname}: np.packbits along axis 1, sample m in bit 7 - m % 8 of byte m // 8 "
                                    "(the highest bit first)")
            store.__dict__.pop("_derived_cache", None)
        elif compact:
            # only the entries a renderer reads (valid samples, ranks below the patch's), patch by patch and
            # rank by rank: the zeros of the (P, M, K) layout cost 30 % of the coefficients' bytes at 1,080
            # frames; the full array keeps its shape and no chunks (BTFStore._expanded)
            keep = compact_entries(np.asarray(data["samples/valid"]), np.asarray(g["pca/rank"][...]), q.shape[2])
            values = np.ascontiguousarray(q.transpose(0, 2, 1))[keep]
            step = max(1, PACKED_CHUNK_BYTES // max(values.itemsize, 1))
            g.create_array(vname, shape=values.shape, chunks=(min(step, max(values.size, 1)),), dtype=q.dtype,
                           fill_value=0, compressors=packed_codec(level, best_shuffle(values, level)),
                           overwrite=True)[...] = values
            arr.attrs["compact"] = (f"{vname}: the entries of the valid samples (samples/valid) below each "
                                    "patch's rank (pca/rank), patch by patch, rank by rank, sample by sample; "
                                    "every other entry is 0")
            store.__dict__.pop("_derived_cache", None)
        else:
            arr[...] = q
        for companion, used in ((vname, compact), (bname, bits)):  # an earlier packing's, no longer true
            if not used and companion in g:
                del g[companion]
        sname = n + SCALE_SUFFIX
        if sc is not None:
            g.create_array(sname, shape=sc.shape, chunks=(min(chunks[0], sc.shape[0]),) + sc.shape[1:],
                           dtype=sc.dtype, fill_value=0, compressors=packed_codec(level), overwrite=True)[...] = sc
        elif sname in g:
            del g[sname]
        oname = n + OFFSET_SUFFIX
        if off is not None:
            g.create_array(oname, shape=off.shape, chunks=(min(chunks[0], off.shape[0]),) + off.shape[1:],
                           dtype="float32", fill_value=0, compressors=packed_codec(level), overwrite=True)[...] = off
        elif oname in g:
            del g[oname]
        record[n] = {"dtype": str(q.dtype), **({"scale": sname} if sc is not None else {}),
                     **({"offset": oname} if off is not None else {}), **({"values": vname} if compact else {}),
                     **({"delta": "axis 0"} if delta else {}), **({"bits": bname} if bits else {})}

    for n in names:  # derivable arrays later: written only where the derivation does not hold
        if not (derive and n in DERIVED):
            write(n)
    storage = {"profile": profile, "codec": f"blosc zstd {level} shuffle", "arrays": record}
    if derive:
        storage["derived"], storage["derive_errors"] = _derive_arrays(store, data, level, normal_smoothing_mm,
                                                                           write)
        for n in storage["derived"]:  # (the recipe is the array's own attribute ``derived``: not twice)
            record[n] = {"dtype": str(g[n].dtype), "derived": True}
    g.attrs["storage"] = storage
    return storage

def _derive_arrays(store: BTFStore, data: dict, level: int, normal_smoothing_mm: float | None, write
                   ) -> tuple[list[str], dict[str, float]]:
    """Drop the chunks of every :data:`DERIVED` array that can be derived within tolerance of ``data``
    (the values before packing) and ``write(name)`` the others, in the order they derive from each
    other; returns (the arrays dropped, the largest error of each tried)."""
    g = store.group
    have = {n for n in DERIVED if n in g}
    radius = normal_smoothing_mm
    if radius is None:
        radius = (store.provenance.get("parameters") or {}).get("normal_smoothing_mm")
    if "patches/texel_normal" in have and radius is not None:
        # derived on reading from the vertices as stored (no chunks): 30 ms for 13,000 vertices
        shape = (len(store._a("mesh/vertices")), 3)
        g.create_array("mesh/vertex_normals", shape=shape, chunks=shape, dtype="float32", fill_value=0,
                       compressors=packed_codec(level), overwrite=True)
        g["mesh/vertex_normals"].attrs.update(derived=DERIVED["mesh/vertex_normals"], smoothing_mm=float(radius))
        store.__dict__.pop("_derived_cache", None)
    # the faces as a reader gets them (derived, in a store packed before)
    face0 = np.asarray(store._a("patches/texel_face")) if "patches/texel_face" in g else None
    ok = face0 >= 0 if face0 is not None else None

    mesh: dict[str, np.ndarray] = {}

    def triangles(face) -> np.ndarray:
        """(n, 3, 3) the corners of mesh faces ``face`` (the mesh read once)."""
        if not mesh:
            mesh["v"] = np.asarray(store._a("mesh/vertices"), np.float64)
            mesh["f"] = np.asarray(store._a("mesh/faces"), np.int64)
        return mesh["v"][mesh["f"][np.asarray(face, np.int64)]]

    def face_distances(new, old):
        """(P, S, S): the distance between a texel's points on its derived and its stored face (0 where they
        are the same face, inf where only one of them is a face)."""
        out = np.where((new >= 0) != (old >= 0), np.inf, 0.0)
        differ = (new >= 0) & (old >= 0) & (new != old)
        if differ.any():
            grid = grid_points(store._a("patches/uv_origin"), store._a("patches/uv_axes"), store.patch_size)
            x = grid[differ]
            pts = []
            for f in (new[differ], old[differ]):
                tri = triangles(f)
                pts.append(np.einsum("nk,nkj->nj", closest_barycentric(x, tri), tri))
            out[differ] = np.linalg.norm(pts[0] - pts[1], axis=1)
        return out

    def bary_distances(new, old, face):
        """(n,) mm between the points two barycentrics give on the same faces: what a reader gets from them.
        Barycentrics themselves are ill-conditioned on sliver faces (a 0.05 mm edge on the dog's scan: 3e-3
        apart in barycentrics for 0.2 µm on the surface), so they are not compared directly."""
        if not len(face):
            return np.zeros(0)
        return np.linalg.norm(np.einsum("nk,nkj->nj", new - old, triangles(face)), axis=1)

    def fix_of(new, old):
        """Texels whose derived face is not the stored one: few (ties at ridges that the closest-point
        query decides differently), listed in the fix array, so the derived faces are the stored ones."""
        differ = np.asarray(new) != np.asarray(old)
        return differ if differ.sum() <= FIX_MAX_FRACTION * differ.size else np.zeros_like(differ)

    def unit(a):  # θ, φ (degrees) pairs → unit vectors
        t, p = np.radians(a[..., 0::2]), np.radians(a[..., 1::2])
        return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1)

    def error(name, new, old):
        new, old = np.asarray(new, np.float64), np.asarray(old, np.float64)
        if name == "samples/dirs":
            return float(np.degrees(np.arccos(np.clip(np.sum(unit(new) * unit(old), -1), -1, 1))).max())
        if name == "patches/texel_face":  # the same point on the surface, texels the fix list corrects aside
            return float(face_distances(new, old)[~fix_of(new, old)].max(initial=0.0))
        if name in LAYOUT_ARRAYS or name == "patches/texel_inside":  # per patch, or every texel
            return float(np.abs(new - old).max(initial=0.0)) if new.shape == old.shape else float("inf")
        sel = ok
        if name == "patches/texel_bary":  # the same face: the same point on it
            sel = ok & (np.asarray(store._a("patches/texel_face")) == face0)
            return float(bary_distances(new[sel], old[sel], face0[sel]).max(initial=0.0))
        new, old = new[sel], old[sel]
        if name == "patches/texel_normal":
            return float(np.degrees(np.arccos(np.clip(np.sum(new * old, -1), -1, 1))).max())
        return float(np.abs(new - old).max())

    needs = {**{n: ("mesh/vertices", "mesh/faces", "mesh/face_patch") for n in LAYOUT_ARRAYS},
             "patches/texel_inside": ("patches/texel_face", "mesh/face_patch", "patches/uv_origin",
                                      "patches/uv_axes"),
             "patches/texel_face": ("patches/uv_origin", "patches/uv_axes", "mesh/vertices", "mesh/faces"),
             "samples/dirs": ("patches/frame", "patches/centre", "samples/lamp_position",
                              "samples/camera_position"),
             "patches/texel_bary": ("patches/uv_origin", "patches/uv_axes", "patches/texel_face"),
             "patches/texel_position": ("patches/texel_face", "mesh/vertices", "mesh/faces"),
             "patches/texel_normal": ("patches/texel_face", "mesh/vertex_normals")}
    dropped, errors = (["mesh/vertex_normals"] if "mesh/vertex_normals" in g else []), {}
    store.__dict__.pop("_derived_cache", None)
    # in the order they derive from each other (the layout from the mesh, the texels from the layout)
    for name in (*LAYOUT_ARRAYS, "samples/dirs", "patches/texel_face", "patches/texel_bary",
                 "patches/texel_position", "patches/texel_normal", "patches/texel_inside"):
        if name not in have:
            continue
        uses_faces = name not in LAYOUT_ARRAYS and name != "samples/dirs"
        if any(n not in g for n in needs[name]) or (ok is None and uses_faces):
            write(name)
            store.__dict__.pop("_derived_cache", None)  # derived from what was just written
            continue
        fix = name + FIX_SUFFIX
        if fix in g:  # an earlier packing's: the derivation is judged on its own
            del g[fix]
            store.__dict__.pop("_derived_cache", None)
        try:
            derived = store._derived(name)
            err = error(name, derived, data[name])
        except Exception:  # something to derive from is not as documented: keep the array
            err = float("inf")
        errors[name] = round(err, 6)
        if not err <= DERIVE_TOLERANCE[name]:
            write(name)
            store.__dict__.pop("_derived_cache", None)
            continue
        if name == "patches/texel_face":
            stored_face = np.asarray(data[name]).astype(np.int32)
            at = np.flatnonzero(fix_of(np.asarray(derived), stored_face).reshape(-1))
            if at.size:
                pairs = np.stack([at, stored_face.reshape(-1)[at]], 1).astype(np.int32)
                g.create_array(fix, shape=pairs.shape, chunks=pairs.shape, dtype="int32", fill_value=0,
                               compressors=packed_codec(level, best_shuffle(pairs, level)),
                               overwrite=True)[...] = pairs
                store.__dict__.pop("_derived_cache", None)
            errors[name + "_fixed_texels"] = int(at.size)
        old = g[name]
        shape, chunks, dtype, fill = old.shape, old.chunks, old.dtype, old.fill_value
        g.create_array(name, shape=shape, chunks=chunks, dtype=dtype, fill_value=fill,
                       compressors=packed_codec(level), overwrite=True)  # no chunks: all derived
        g[name].attrs["derived"] = DERIVED[name]
        dropped.append(name)
    if "mesh/vertex_normals" in dropped and "patches/texel_normal" not in dropped:
        del g["mesh/vertex_normals"]  # nothing derives from it: the texel normals are stored
        dropped.remove("mesh/vertex_normals")
    store.__dict__.pop("_derived_cache", None)
    return dropped, errors

def _refit(store: BTFStore, coeffs: np.ndarray, basis: np.ndarray, stored: np.ndarray) -> np.ndarray:
    """(P, M, K) coefficients c' minimising ‖c'·stored − c·basis‖ per patch and sample (rows beyond each
    patch's rank stay zero)."""
    P, K = basis.shape[:2]
    rank = np.asarray(store.group["pca/rank"][...]).astype(np.int64)
    out = np.zeros(coeffs.shape, np.float32)
    step = max(1, store.block_size if "block_size" in store.group.attrs else 64)
    for a in range(0, P, step):
        sl = slice(a, min(a + step, P))
        b = basis[sl].reshape(-1, K, basis[0, 0].size).astype(np.float64)
        s = stored[sl].reshape(b.shape).astype(np.float64)
        keep = np.arange(K)[None, :] < rank[sl, None]  # (p, K)
        b, s = b * keep[..., None], s * keep[..., None]
        A = np.einsum("pkt,pjt->pkj", b, s)  # basis · storedᵀ
        G = np.einsum("pkt,pjt->pkj", s, s) + np.einsum("pk,kj->pkj", ~keep, np.eye(K))
        T = np.linalg.solve(G, np.swapaxes(A, 1, 2))  # G⁻¹ Aᵀ, so c' = c A G⁻¹ = c Tᵀ
        out[sl] = np.einsum("pmk,pjk->pmj", coeffs[sl].astype(np.float64), T) * keep[:, None, :]
    return out
