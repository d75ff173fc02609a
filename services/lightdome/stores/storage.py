"""How a packed BTF store keeps the arrays a renderer reads (docs/stores.md, "Storage").

The arrays a renderer reads, by kind (:data:`APPEARANCE_ARRAYS`, :data:`GEOMETRY_ARRAYS`; also what
:func:`lightdome.stores.bytes.byte_counts` counts as the renderer's), the storage profiles
(:data:`STORAGE_PROFILES`: dtype and quantisation of each array), the quantisers (:func:`quantise`,
:func:`quantise_affine`) and the Blosc/zstd codec (:func:`packed_codec`) that
:func:`lightdome.stores.packing.pack` writes with. ``lightdome.stores.btf`` re-exports every name.
"""

from __future__ import annotations

import numpy as np

# what a renderer reads of a finished store (lightdome.render.btfdata), by kind, for ``BTFStore.byte_counts``;
# a quantised array's ``<name>_scale`` companion counts with it
APPEARANCE_ARRAYS = ("phong/kd", "phong/ks", "phong/p", "phong/diffuse", "phong/lobe", "pca/mean", "pca/basis",
                     "pca/rank", "pca/coeffs", "samples/dirs", "samples/valid")
GEOMETRY_ARRAYS = ("mesh/vertices", "mesh/faces", "mesh/face_patch", "mesh/vertex_normals", "patches/texel_face",
                   "patches/texel_bary", "patches/uv_origin", "patches/uv_axes",
                   "patches/texel_position", "patches/texel_normal", "patches/texel_inside", "patches/frame",
                   "patches/centre", "samples/camera_position", "samples/lamp_position")
SCALE_SUFFIX, OFFSET_SUFFIX = "_scale", "_offset"
# a derived array's exceptions (patches/texel_face_fix: flat texel index, face), counted with it
FIX_SUFFIX = "_fix"
# a compact array's values (pca/coeffs_values: the coefficients of valid samples below each patch's rank)
VALUES_SUFFIX = "_values"
# an integer array stored as differences along axis 0 carries this attribute (``BTFStore.pack``: the mesh's
# vertices and triangles, whose neighbouring rows are close): values = cumulative sum along axis 0, wrapping
# in the array's dtype
DELTA_ATTR = "delta"
DELTA_ARRAYS = ("mesh/vertices", "mesh/faces")
# a boolean (P, M) array stored as bits: the array keeps its shape and no chunks, with this attribute, and
# ``<name>_bits`` (P, ceil(M/8)) uint8 holds np.packbits along axis 1 (sample m in bit 7 - m % 8 of byte m // 8)
BITS_ATTR, BITS_SUFFIX = "bits", "_bits"
BITS_ARRAYS = ("samples/valid",)
# the aligned mesh's vertices lie on a grid of power-of-two steps with at most 2^16 points along the
# longest side (1.95 µm on a 120 mm object): pack stores them as uint16 exactly, and every array derived
# from them stays derivable (vertices rounded to 13 bits had moved texels' closest faces)
VERTEX_GRID_BITS = 16

# storage of the arrays a renderer reads (``BTFStore.pack``, docs/stores.md "Storage"): array → (dtype,
# axes a quantisation scale is computed over (the scale is shared along them), None: a plain cast).
# "q8": 8-bit with a scale per patch and eigen-texture (basis), per patch and rank (coefficients), per
# patch and channel (kd, ks, mean); "q16": the same with 16 bits; "float16": a cast. Texel geometry is float16
# in every profile but "float32". Mesh vertices are not rounded by pack (13-bit vertices, 15 µm steps, moved
# the closest face of texels near ridges by 0.3 mm, so texel faces and barycentrics could no longer be
# derived): the pipeline puts them on the vertex grid, which pack stores exactly (VERTEX_GRID_BITS).
_GEOMETRY16 = {n: ("float16", None) for n in ("patches/texel_bary", "patches/texel_position",
                                               "patches/texel_normal")}
STORAGE_PROFILES: dict[str, dict[str, tuple]] = {
    "float32": {n: ("float32", None) for n in ("phong/kd", "phong/ks", "pca/mean", "pca/basis", "pca/coeffs")},
    "float16": {**{n: ("float16", None) for n in ("phong/kd", "phong/ks", "pca/mean", "pca/basis",
                                                   "pca/coeffs")}, **_GEOMETRY16},
    "q16": {"phong/kd": ("int16", (1, 2)), "phong/ks": ("int16", (1, 2)), "pca/mean": ("int16", (1, 2)),
            "pca/basis": ("int16", (2, 3, 4)), "pca/coeffs": ("int16", (1,)), **_GEOMETRY16},
    "q8": {"phong/kd": ("int8", (1, 2)), "phong/ks": ("int8", (1, 2)), "pca/mean": ("int8", (1, 2)),
           "pca/basis": ("int8", (2, 3, 4)), "pca/coeffs": ("int8", (1,)), **_GEOMETRY16},
}
# fewer levels in the same int8 (zstd packs the lower entropy): kd, ks, mean and eigen-textures with 2^(b-1)-1
# levels each side of zero, coefficients 8-bit
for _b in (6, 5, 4, 3):
    STORAGE_PROFILES[f"q{_b}"] = {**STORAGE_PROFILES["q8"], **{
        n: ("int8", axes, _b) for n, axes in (("phong/kd", (1, 2)), ("phong/ks", (1, 2)), ("pca/mean", (1, 2)),
                                              ("pca/basis", (2, 3, 4)))}}
# "q43": kd with 4 bits (q4), ks, mean and eigen-textures with 3 (q3)
STORAGE_PROFILES["q43"] = {**STORAGE_PROFILES["q3"], "phong/kd": STORAGE_PROFILES["q4"]["phong/kd"]}
# "q43c<b>": q43 with the coefficients given 2^(b-1)-1 levels each side of zero: at 1,080 frames the
# coefficients are the store's largest array, and 4 bits cost 0.02 dB more than 8 (docs/stores.md)
for _b in (6, 5, 4, 3):
    STORAGE_PROFILES[f"q43c{_b}"] = {**STORAGE_PROFILES["q43"], "pca/coeffs": ("int8", (1,), _b)}
DEFAULT_PROFILE = "q43c4"  # what the pipeline's finalise packs with
# "a<b>": kd and ks with 2^b levels between each patch and channel's minimum and maximum (uint8 with an
# ``_offset`` companion: value = a × a_scale + a_offset), eigen-textures and mean as q<b+1>, coefficients 8-bit
for _b in (5, 4, 3):
    STORAGE_PROFILES[f"a{_b}"] = {**STORAGE_PROFILES[f"q{_b + 1}" if _b + 1 in (6, 5, 4) else "q4"],
                                  "phong/kd": ("uint8", (1, 2), _b, "affine"),
                                  "phong/ks": ("uint8", (1, 2), _b, "affine")}
# the Blosc/zstd level of packed arrays: Blosc's 9 is zstd's slowest (22), which on the paper-scale can
# packed the store 3 % smaller (12.4:1 instead of 12.0:1) for 5 s more of the job (3.4 s of them on the
# coefficients, for 4 kB)
ZSTD_LEVEL = 8
PACKED_CHUNK_BYTES = 4 << 20  # uncompressed bytes per chunk of a packed array, at most (packed_chunks)


def vertex_grid(vertices: np.ndarray) -> tuple[float, np.ndarray]:
    """(step, origin (3,)) of the vertex grid of ``vertices`` (V, 3) mm: step the smallest power of two
    with at most 2^VERTEX_GRID_BITS - 1 steps across the longest side, origin the minimum per axis rounded
    down to a multiple of step. Every point of the grid, origin + q × step with q < 2^16, is exact in
    float32, and so is the reader's float32 ``q × step + origin``."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    if not len(v):
        return 1.0, np.zeros(3)
    extent = float(np.max(v.max(0) - v.min(0)))
    step = 2.0 ** np.ceil(np.log2(max(extent, 1e-9) / (2 ** VERTEX_GRID_BITS - 2)))
    return float(step), np.floor(v.min(0) / step) * step


def _grid_steps(vertices: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """(q, step, origin): the nearest point of the :func:`vertex_grid` to each vertex, in whole steps
    (float64) from the origin."""
    step, origin = vertex_grid(vertices)
    return np.rint((np.asarray(vertices, np.float64) - origin) / step), step, origin


def snap_to_vertex_grid(vertices: np.ndarray) -> np.ndarray:
    """``vertices`` (V, 3) moved to the nearest point of their :func:`vertex_grid` (at most half a step,
    under 1 µm for objects up to 128 mm), float32."""
    q, step, origin = _grid_steps(vertices)
    return (q * step + origin).astype(np.float32)


def on_vertex_grid(vertices: np.ndarray) -> tuple[np.ndarray, float, np.ndarray] | None:
    """(q uint16, step, origin) when ``vertices`` lie exactly on their :func:`vertex_grid`, else None."""
    v = np.asarray(vertices)
    q, step, origin = _grid_steps(v)
    if len(v) and (q.min() < 0 or q.max() >= 2 ** VERTEX_GRID_BITS):
        return None
    back = q.astype(np.float32) * np.float32(step) + origin.astype(np.float32)
    if not np.array_equal(back, v.astype(np.float32)):
        return None
    return q.astype(np.uint16), step, origin


def delta_encode(values: np.ndarray) -> np.ndarray:
    """Differences along axis 0 (the first row as it is), wrapping in the dtype: :data:`DELTA_ATTR`."""
    a = np.asarray(values)
    out = a.copy()
    out[1:] = a[1:] - a[:-1]
    return out


def delta_decode(stored: np.ndarray) -> np.ndarray:
    """The values of an array stored by :func:`delta_encode`."""
    a = np.asarray(stored)
    return np.cumsum(a, axis=0, dtype=a.dtype) if len(a) else a


def packed_codec(level: int = ZSTD_LEVEL, shuffle: str = "shuffle"):
    """Blosc (a core zarr v3 codec) with zstd and byte shuffle (or ``"bitshuffle"``), as ``BTFStore.pack``
    writes arrays."""
    from zarr.codecs import BloscCodec

    return BloscCodec(cname="zstd", clevel=level, shuffle=shuffle)


def packed_chunks(chunks: tuple[int, ...], values: np.ndarray) -> tuple[int, ...]:
    """Chunks of a packed array: along axis 0 a whole number of its present chunks (the pipeline's blocks
    of patches), up to :data:`PACKED_CHUNK_BYTES` of ``values``; the other axes as they are. Nothing
    writes blocks after packing, and every chunk costs a file (an S3 object) and zarr's work per chunk:
    at the block size, packing the paper-scale can wrote 57 chunks per array, and that, not the codec,
    was most of its time."""
    rows = max(int(values.shape[0]), 1) if values.ndim else 1
    row_bytes = max(values.nbytes // rows, 1)
    per = max(1, PACKED_CHUNK_BYTES // max(chunks[0] * row_bytes, 1))
    return (min(chunks[0] * per, rows),) + tuple(chunks[1:])


def best_shuffle(values: np.ndarray, level: int = ZSTD_LEVEL, rows: int | None = None) -> str:
    """``"bitshuffle"`` where it packs ``values`` smaller than the byte shuffle (multi-byte integers whose
    high bits change slowly, such as triangle indices), else ``"shuffle"``; tried on the first ``rows``
    along axis 0 (a chunk; all of it when None)."""
    a = np.ascontiguousarray(values if rows is None else values[:rows])
    if a.dtype.kind not in "iu" or a.dtype.itemsize < 2 or a.size == 0:
        return "shuffle"
    from numcodecs import Blosc

    size = {name: len(Blosc(cname="zstd", clevel=level, shuffle=mode).encode(a))
            for name, mode in (("shuffle", Blosc.SHUFFLE), ("bitshuffle", Blosc.BITSHUFFLE))}
    return min(size, key=size.get)


def quantise(x: np.ndarray, dtype: str, axes: tuple[int, ...], bits: int | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """(q, scale): signed integers of ``dtype`` with ``x ≈ q * scale`` (round to nearest), one scale (float32,
    size 1 on ``axes``) per slice over ``axes``: max |x| / (2^(bits-1) - 1), 1 where a slice is all zero;
    ``bits`` defaults to the dtype's."""
    top = np.iinfo(dtype).max if bits is None else 2 ** (bits - 1) - 1
    x = np.asarray(x, np.float64)
    peak = np.max(np.abs(x), axis=axes, keepdims=True) if x.size else np.ones([1] * x.ndim)
    scale = _scale_dtype(np.where(peak > 0, peak / top, 1.0))
    q = np.clip(np.rint(x / scale.astype(np.float64)), -top, top).astype(dtype)
    return q, scale


def _scale_dtype(scale: np.ndarray) -> np.ndarray:
    """Scales as float16 (rounded up, so no value overflows) where float16 holds them to 1e-3, else float32."""
    s16 = np.nextafter(scale.astype(np.float16), np.float16(np.inf))
    if np.all(np.isfinite(s16)) and np.all(np.abs(s16.astype(np.float64) / scale - 1) < 2e-3):
        return s16
    return scale.astype(np.float32)


def quantise_affine(x: np.ndarray, dtype: str, axes: tuple[int, ...], bits: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q, scale, offset): unsigned integers in [0, 2^bits - 1] with ``x ≈ q * scale + offset``, offset = the
    minimum and scale = (max - min) / (2^bits - 1) of each slice over ``axes`` (1 where it is constant)."""
    top = 2 ** bits - 1
    x = np.asarray(x, np.float64)
    lo = np.min(x, axis=axes, keepdims=True)
    hi = np.max(x, axis=axes, keepdims=True)
    scale = _scale_dtype(np.where(hi > lo, (hi - lo) / top, 1.0))
    q = np.clip(np.rint((x - lo) / scale.astype(np.float64)), 0, top).astype(dtype)
    return q, scale, lo.astype(np.float32)
