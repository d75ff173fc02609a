"""The BTF store: one zarr v3 group per object (layout in docs/stores.md, section "BTF store").

Writer and reader in one class. The pipeline creates the group once (:meth:`BTFStore.create`), its stages
add arrays, and the block tasks of the chord each write only the chunks of their own block of patches
(every per-patch array is chunked along P in blocks of ``block_size``), so concurrent workers never
touch the same chunk and re-running a task rewrites the same chunks with the same bytes.

Readers (the render service, or anybody with plain zarr-python) use :meth:`BTFStore.open` and the
properties below; :meth:`BTFStore.reconstruct` is the documented formula.

Kept apart: the renderer's arrays, storage profiles and quantisers (:mod:`lightdome.stores.storage`) and
the derived arrays (:mod:`lightdome.stores.derived`), whose names this module re-exports; the byte
accounting (:mod:`lightdome.stores.bytes`) and packing (:mod:`lightdome.stores.packing`), which
:meth:`BTFStore.byte_counts` and :meth:`BTFStore.pack` delegate to.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import zarr

from lightdome.core import reflectance
from lightdome.core.btf import reconstruct as _reconstruct
from lightdome.core.conventions import normalize
from lightdome.core.reflectance import half_vector_terms, texel_phong_factors
from lightdome.stores import bytes as _bytes
from lightdome.stores import damage
from lightdome.stores.capture import software_versions
from lightdome.stores.damage import DamagedStore  # noqa: F401 (re-exported)
from lightdome.stores.derived import (  # noqa: F401 (re-exported: packing, tests)
    DERIVE_TOLERANCE,
    DERIVED,
    LAYOUT_ARRAYS,
    closest_barycentric,
    derive,
    grid_points,
)
from lightdome.stores.storage import (  # noqa: F401 (re-exported: packing, tests, bench)
    APPEARANCE_ARRAYS,
    BITS_ARRAYS,
    BITS_ATTR,
    BITS_SUFFIX,
    DEFAULT_PROFILE,
    DELTA_ARRAYS,
    DELTA_ATTR,
    FIX_SUFFIX,
    GEOMETRY_ARRAYS,
    OFFSET_SUFFIX,
    PACKED_CHUNK_BYTES,
    SCALE_SUFFIX,
    STORAGE_PROFILES,
    VALUES_SUFFIX,
    ZSTD_LEVEL,
    best_shuffle,
    delta_decode,
    delta_encode,
    on_vertex_grid,
    packed_chunks,
    packed_codec,
    quantise,
    quantise_affine,
)

BTF_VERSION = 1
COMPACT_ARRAY = "pca/coeffs"  # the array pack may store compact (BTFStore._expanded)


def compact_entries(valid, rank, K: int) -> np.ndarray:
    """(P, K, M) bool: the entries of a compact ``pca/coeffs`` that are stored, rank-major within each
    patch: valid samples below the patch's rank."""
    valid = np.asarray(valid, bool)
    rank = np.asarray(rank, np.int64)
    return (np.arange(K)[None, :, None] < rank[:, None, None]) & valid[:, None, :]

PHONG_FORMULA = ("I = kd*max(n.l,0)*D + ks*max(r.v,0)^p + mean + sum_k coeffs[p,m,k]*basis[p,k]; "
                 "D = 1 where phong/diffuse is 0 (Lambert), else attrs.diffuse_formula (coupled); "
                 "l, v = unit vectors of samples/dirs (theta, phi in degrees) in the patch frame "
                 "(rows t, b, n of patches/frame; n = +z); r = (-l_x, -l_y, l_z) is l mirrored about n; "
                 "8-bit units, clip to [0, 255] for display")

# per-patch quality figures written by the block tasks (chunked like every per-patch array)
QUALITY_ARRAYS = {
    "rank_no_clamp": "int16", "rank_pca_only": "int16", "rms_error": "float32", "rel_error": "float32",
    "phong_rms": "float32", "n_clamped": "int32", "n_valid_samples": "int32",
}
EXCLUSION_KINDS = ("outside", "occluded", "backfacing", "grazing", "shadowed", "saturated")


class NotABTFStore(ValueError):
    pass


@dataclass
class BTFStore:
    group: zarr.Group
    url: str = ""

    # ---- creation / opening -------------------------------------------------------------------------
    @classmethod
    def create(cls, url: str, *, overwrite: bool = True, attrs: dict | None = None) -> BTFStore:
        """An empty BTF group (arrays are added by :meth:`init_arrays` and the stages)."""
        g = zarr.open_group(url, mode="w" if overwrite else "w-", zarr_format=3)
        base = {"lightdome_btf_version": BTF_VERSION, "phong_formula": PHONG_FORMULA,
                "phong_normals": "patch", "pca_centered": False, "status": "running",
                "versions": software_versions()}
        base.update(attrs or {})
        g.attrs.update(base)
        return cls(g, url)

    @classmethod
    def open(cls, url: str, mode: str = "r") -> BTFStore:
        """Open an existing store (read-only by default); :class:`DamagedStore` for a garbage
        ``zarr.json``, :class:`NotABTFStore` where there is no group or it is not a BTF store."""
        try:
            g = damage.open_group(url, mode, "BTF")
        except (FileNotFoundError, zarr.errors.GroupNotFoundError) as exc:
            raise NotABTFStore(f"{url}: no zarr group there") from exc
        if "lightdome_btf_version" not in g.attrs:
            raise NotABTFStore(f"{url} is not a lightdome BTF store")
        return cls(g, url)

    def init_arrays(self, *, n_patches: int, patch_size: int, n_samples: int, block_size: int,
                    max_rank: int) -> None:
        """Create every per-patch array, chunked along P by ``block_size`` (idempotent)."""
        P, S, M, B, K = n_patches, patch_size, n_samples, block_size, max_rank
        spec = {
            "patches/texel_face": ((P, S, S), "int32", -1),
            "patches/texel_bary": ((P, S, S, 3), "float32", 0),
            "patches/texel_position": ((P, S, S, 3), "float32", 0),
            "patches/texel_normal": ((P, S, S, 3), "float32", 0),
            "patches/texel_inside": ((P, S, S), "bool", False),
            "patches/frame": ((P, 3, 3), "float32", 0),
            "patches/uv_origin": ((P, 3), "float32", 0),
            "patches/uv_axes": ((P, 2, 3), "float32", 0),
            "patches/centre": ((P, 3), "float32", 0),
            "samples/dirs": ((P, M, 4), "float32", 0),
            "samples/valid": ((P, M), "bool", False),
            "samples/filled": ((P, M), "bool", False),
            "samples/texels_seen": ((P, M), "int16", 0),
            "samples/excluded": ((P, len(EXCLUSION_KINDS)), "int32", 0),
            "phong/kd": ((P, S, S, 3), "float32", 0),
            "phong/ks": ((P, S, S, 3), "float32", 0),
            "phong/p": ((P,), "float32", 0),
            "phong/diffuse": ((P,), "uint8", 0),
            "phong/lobe": ((P,), "uint8", 0),
            "pca/mean": ((P, S, S, 3), "float16", 0),
            "pca/basis": ((P, K, S, S, 3), "float16", 0),
            "pca/rank": ((P,), "int16", 0),
            "pca/coeffs": ((P, M, K), "float32", 0),
        }
        for name, dtype in QUALITY_ARRAYS.items():
            spec[f"quality/{name}"] = ((P,), dtype, 0)
        g = self.group
        for name, (shape, dtype, fill) in spec.items():
            chunks = (B,) + tuple(shape[1:])
            if name in g and tuple(g[name].shape) == shape and tuple(g[name].chunks) == chunks:
                continue
            g.create_array(name, shape=shape, chunks=chunks, dtype=dtype, fill_value=fill, overwrite=True)
        nb = -(-P // B)
        if "blocks/done" not in g or g["blocks/done"].shape != (nb,):
            g.create_array("blocks/done", shape=(nb,), chunks=(1,), dtype="bool", fill_value=False,
                           overwrite=True)
        g.attrs.update({"n_patches": P, "patch_size": S, "n_samples": M, "block_size": B, "max_rank": K,
                        "n_blocks": nb})

    def write_array(self, name: str, data, chunks=None) -> None:
        """Whole-array write (for the sequential stages: masks, hull, mesh)."""
        data = np.asarray(data)
        self.group.create_array(name, shape=data.shape, dtype=data.dtype,
                                chunks=chunks or data.shape or (1,), overwrite=True)
        self.group[name][...] = data

    def write_block(self, start: int, stop: int, arrays: dict[str, np.ndarray]) -> None:
        """Write the rows [start, stop) of per-patch arrays (one block = whole chunks)."""
        for name, value in arrays.items():
            self.group[name][start:stop] = np.asarray(value)

    def init_texel_observations(self) -> None:
        """Create ``samples/texel_observations`` (P, S, S) int16, 0: the valid samples that observed each texel,
        written by the blocks with their rows (0: never seen, the fill stage's input)."""
        P, S, B = self.n_patches, self.patch_size, self.block_size
        self.group.create_array("samples/texel_observations", shape=(P, S, S), chunks=(B, S, S), dtype="int16",
                                fill_value=0, overwrite=True)

    def write_patch_layout(self, **arrays: np.ndarray) -> None:
        """Write whole ``patches/<name>`` arrays (texel_face, texel_bary, ..., centre) created by :meth:`init_arrays`."""
        for name, value in arrays.items():
            self.group[f"patches/{name}"][...] = value

    def write_hull(self, vertices: np.ndarray, faces: np.ndarray, occupancy: np.ndarray, grid: dict) -> None:
        """The visual hull: its mesh, the carved voxels and their grid (``attrs.hull_grid``)."""
        self.write_array("hull/vertices", vertices)
        self.write_array("hull/faces", faces)
        self.write_array("hull/occupancy", occupancy)
        self.update_attrs(hull_grid=grid)

    def mark_block_done(self, block: int) -> None:
        """Mark ``block`` written (``blocks/done``), after its :meth:`write_block`."""
        self.group["blocks/done"][block] = True

    def write_fill(self, filled: np.ndarray) -> None:
        """Which samples the fill stage filled (P, M) (their coefficients: :meth:`write_block`)."""
        self.group["samples/filled"][...] = filled

    def write_phong(self, **arrays: np.ndarray) -> None:
        """Write whole ``phong/<name>`` arrays (kd, ks, p, diffuse, lobe) as stored (:meth:`phong_arrays`)."""
        for name, value in arrays.items():
            self.group[f"phong/{name}"][...] = value

    def update_attrs(self, **kw) -> None:
        self.group.attrs.update(kw)

    def merge_attr(self, key: str, value: dict) -> None:
        cur = dict(self.group.attrs.get(key) or {})
        cur.update(value)
        self.group.attrs[key] = cur

    # ---- reading ------------------------------------------------------------------------------------
    @property
    def attrs(self) -> dict:
        return dict(self.group.attrs)

    def _a(self, name: str, sel=Ellipsis) -> np.ndarray:
        """``name[sel]``; :class:`DamagedStore` naming the array (and chunk) if it cannot be read. A quantised
        array (one with a ``<name>_scale`` companion, :meth:`pack`) comes back as float32 values: ``sel`` is
        then ``...``, an int or a slice along the first axis (P)."""
        where = self.url or "BTF store"
        if name == COMPACT_ARRAY and name in self.group and self.group[name].attrs.get("compact"):
            data = self._expanded(name)[sel]
        elif name in DELTA_ARRAYS and name in self.group and self.group[name].attrs.get(DELTA_ATTR):
            data = delta_decode(damage.read(self.group, name, where))[sel]  # differences along axis 0
        elif name in BITS_ARRAYS and name in self.group and self.group[name].attrs.get(BITS_ATTR):
            data = self._unpacked_bits(name)[sel]
        else:
            data = damage.read(self.group, name, where, sel)  # DamagedStore first, for any array
        if name in DERIVED and self.group[name].attrs.get("derived"):
            return self._derived(name)[sel]
        scale_name = name + SCALE_SUFFIX
        if scale_name not in self.group:
            return data
        scale = damage.read(self.group, scale_name, where, sel)
        out = data.astype(np.float32) * scale
        if name + OFFSET_SUFFIX in self.group:
            out = out + damage.read(self.group, name + OFFSET_SUFFIX, where, sel)
        return out.astype(np.float32)

    def _unpacked_bits(self, name: str) -> np.ndarray:
        """A boolean array stored as bits (:data:`BITS_ATTR`: ``<name>_bits``, np.packbits along axis 1)."""
        cache = self.__dict__.setdefault("_derived_cache", {})
        if name not in cache:
            where = self.url or "BTF store"
            shape = self.group[name].shape
            packed = damage.read(self.group, name + BITS_SUFFIX, where)
            if packed.shape != (shape[0], -(-shape[1] // 8)):
                raise DamagedStore(f"{where}: {name}{BITS_SUFFIX} has shape {packed.shape}, {name} {shape} "
                                   f"calls for {(shape[0], -(-shape[1] // 8))}")
            cache[name] = np.unpackbits(packed, axis=1, count=shape[1]).astype(bool)
        return cache[name]

    def _expanded(self, name: str) -> np.ndarray:
        """A compact array (``pca/coeffs`` of a packed store, attribute ``compact``) as stored integers in its
        full shape (P, M, K): ``<name>_values`` holds, patch by patch and rank by rank, the entries of the
        valid samples (``samples/valid``) below the patch's rank (``pca/rank``); every other entry is 0."""
        cache = self.__dict__.setdefault("_derived_cache", {})
        if name not in cache:
            where = self.url or "BTF store"
            values = damage.read(self.group, name + VALUES_SUFFIX, where)
            keep = compact_entries(self._a("samples/valid"),
                                   damage.read(self.group, "pca/rank", where), self.group[name].shape[2])
            if int(keep.sum()) != values.size:
                raise DamagedStore(f"{where}: {name}{VALUES_SUFFIX} holds {values.size} values, samples/valid "
                                   f"and pca/rank call for {int(keep.sum())}")
            full = np.zeros(keep.shape, values.dtype)  # (P, K, M): rank-major within a patch
            full[keep] = values
            cache[name] = full.transpose(0, 2, 1)
        return cache[name]

    def _derived(self, name: str) -> np.ndarray:
        """A :data:`DERIVED` array computed from the arrays it derives from (cached, float32)."""
        cache = self.__dict__.setdefault("_derived_cache", {})
        if name not in cache:
            cache[name] = derive(self, name)
        return cache[name]

    def has(self, name: str) -> bool:
        return name in self.group

    @property
    def patch_size(self) -> int:
        return int(self.group.attrs["patch_size"])

    @property
    def n_patches(self) -> int:
        return int(self.group.attrs["n_patches"])

    @property
    def n_samples(self) -> int:
        return int(self.group.attrs["n_samples"])

    @property
    def block_size(self) -> int:
        return int(self.group.attrs["block_size"])

    @property
    def max_rank(self) -> int:
        return int(self.group.attrs["max_rank"])

    @property
    def quality(self) -> dict:
        return dict(self.group.attrs.get("quality") or {})

    @property
    def provenance(self) -> dict:
        return dict(self.group.attrs.get("provenance") or {})

    @cached_property
    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """(vertices (V,3) float32 mm, faces (F,3) int32) of the aligned mesh, object frame."""
        return self._a("mesh/vertices"), self._a("mesh/faces")

    @cached_property
    def face_patch(self) -> np.ndarray:
        """(F,) patch of each mesh face."""
        return self._a("mesh/face_patch")

    @cached_property
    def frames(self) -> np.ndarray:
        """(P,3,3) rows t, b, n of each patch frame, object frame."""
        return self._a("patches/frame")

    @cached_property
    def patch_layout(self) -> dict[str, np.ndarray]:
        names = ("texel_face", "texel_bary", "texel_position", "texel_normal", "texel_inside", "frame",
                 "uv_origin", "uv_axes", "centre")
        return {n: self._a(f"patches/{n}") for n in names}

    @cached_property
    def dirs(self) -> np.ndarray:
        """(P, M, 4) local θl, φl, θv, φv in degrees."""
        return self._a("samples/dirs")

    @cached_property
    def valid(self) -> np.ndarray:
        return self._a("samples/valid")

    @cached_property
    def filled(self) -> np.ndarray:
        return self._a("samples/filled")

    @cached_property
    def phong(self) -> dict[str, np.ndarray]:
        """kd, ks (P,S,S,3), p (P,), diffuse and lobe (P,): each patch's diffuse model and specular lobe
        (:meth:`diffuse_models`, :meth:`lobes`)."""
        return {"kd": self._a("phong/kd"), "ks": self._a("phong/ks"), "p": self._a("phong/p"),
                "diffuse": self.diffuse_models(), "lobe": self.lobes()}

    def lobes(self) -> np.ndarray:
        """(P,) int: each patch's specular lobe, an index into ``lightdome.core.reflectance.LOBES`` (mapped
        through the names the store recorded, ``attrs.lobes``; all Phong in stores without ``phong/lobe``)."""
        if self.has("phong/lobe"):
            return reflectance.stored_indices(self._a("phong/lobe"), self.attrs.get("lobes"), "specular")
        return np.zeros(self.n_patches, np.int64)

    def diffuse_models(self) -> np.ndarray:
        """(P,) int: each patch's diffuse model, an index into ``lightdome.core.reflectance.DIFFUSE_MODELS``
        (through ``attrs.diffuse_models``; all Lambert in stores without ``phong/diffuse``)."""
        if self.has("phong/diffuse"):
            return reflectance.stored_indices(self._a("phong/diffuse"), self.attrs.get("diffuse_models"),
                                              "diffuse")
        return np.zeros(self.n_patches, np.int64)

    @cached_property
    def rank(self) -> np.ndarray:
        return self._a("pca/rank")

    def basis(self, p: int) -> np.ndarray:
        """(rank_p, S, S, 3) eigen-textures of patch p (float32)."""
        k = int(self.group["pca/rank"][p])
        return np.asarray(self._a("pca/basis", p)[:k], dtype=np.float32)

    def coeffs(self, p: int) -> np.ndarray:
        """(M, rank_p) coefficients of patch p (float32)."""
        k = int(self.group["pca/rank"][p])
        return np.asarray(self._a("pca/coeffs", p)[:, :k], dtype=np.float32)

    def reconstruct(self, p: int, m: int | np.ndarray) -> np.ndarray:
        """Texture (S,S,3) of patch p under sample m (or (len(m),S,S,3) for an index array), 8-bit units."""
        g = self.group
        k = int(g["pca/rank"][p])
        kd = np.asarray(self._a("phong/kd", p), np.float32)
        ks = np.asarray(self._a("phong/ks", p), np.float32)
        pe = float(g["phong/p"][p])
        diffuse = int(reflectance.stored_indices(g["phong/diffuse"][p], self.attrs.get("diffuse_models"),
                                                  "diffuse")) if "phong/diffuse" in g else 0
        lobe = int(reflectance.stored_indices(g["phong/lobe"][p], self.attrs.get("lobes"),
                                              "specular")) if "phong/lobe" in g else 0
        mean = np.asarray(self._a("pca/mean", p), dtype=np.float64)
        basis = np.asarray(self._a("pca/basis", p)[:k], dtype=np.float64)
        dirs = np.asarray(self._a("samples/dirs", p)[m], np.float32)
        coeffs = np.asarray(self._a("pca/coeffs", p)[m, :k], np.float32)
        terms = None
        if self.attrs.get("phong_normals") == "texel":
            # each texel's own normal and directions to the sample's camera and lamp (docs/stores.md)
            pos = np.asarray(self._a("patches/texel_position", p), np.float64)  # (S, S, 3)
            nrm = np.asarray(self._a("patches/texel_normal", p), np.float64)
            cam = np.atleast_2d(np.asarray(g["samples/camera_position"][m], np.float64))
            lamp = np.atleast_2d(np.asarray(g["samples/lamp_position"][m], np.float64))
            terms = texel_phong_factors(pos[None], nrm[None], cam[:, None, None], lamp[:, None, None])
            if lobe:
                t_ref = np.asarray(self._a("patches/frame", p)[0], np.float64)
                v = normalize(cam[:, None, None] - pos[None])
                l = normalize(lamp[:, None, None] - pos[None])  # noqa: E741
                terms = (*terms, *half_vector_terms(l, v, nrm[None], t_ref))
        return _reconstruct(kd, ks, pe, dirs, basis, coeffs, mean, terms, diffuse, lobe)

    def blocks_done(self) -> np.ndarray:
        return self._a("blocks/done") if self.has("blocks/done") else np.zeros(0, bool)

    def block_layout(self, start: int, stop: int,
                     names=("texel_position", "texel_normal", "texel_face", "frame", "centre")) -> dict:
        """The ``patches/<name>`` rows [start, stop) of a block of patches (:attr:`patch_layout`: all rows)."""
        return {n: self._a(f"patches/{n}", slice(start, stop)) for n in names}

    def neighbours(self) -> list[np.ndarray]:
        """The patches adjacent to each patch (``patches/neighbours`` without its -1 padding)."""
        return [x[x >= 0] for x in self._a("patches/neighbours")]

    def pca_arrays(self) -> dict[str, np.ndarray]:
        """Whole ``pca/rank`` (P,), ``pca/coeffs`` (P, M, K) and ``pca/basis`` (P, K, S, S, 3), padded to
        max_rank (:meth:`basis`, :meth:`coeffs`: one patch's, cut to its rank)."""
        return {n: self._a(f"pca/{n}") for n in ("rank", "coeffs", "basis")}

    def phong_arrays(self, *names: str) -> dict[str, np.ndarray]:
        """``phong/<name>`` as stored (kd, ks, p, diffuse, lobe by default; :attr:`phong` maps diffuse and lobe
        to model indices)."""
        return {n: self._a(f"phong/{n}") for n in names or ("kd", "ks", "p", "diffuse", "lobe")}

    def texel_observations(self) -> np.ndarray:
        """(P, S, S) valid samples that observed each texel (:meth:`init_texel_observations`)."""
        return self._a("samples/texel_observations")

    def quality_arrays(self) -> dict[str, np.ndarray]:
        """The per-patch quality figures of the block tasks: ``quality/<name>`` for :data:`QUALITY_ARRAYS`."""
        return {n: self._a(f"quality/{n}") for n in QUALITY_ARRAYS}

    def exclusions(self) -> np.ndarray:
        """(P, len(EXCLUSION_KINDS)) texel samples left out per patch and reason (``samples/excluded``)."""
        return self._a("samples/excluded")

    def silhouette_masks(self) -> np.ndarray:
        """(N, H, W) bool: the object's pixels in each captured frame (the silhouettes, refined by carve)."""
        return self._a("silhouettes/masks")

    def hull(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices (V, 3) float32 mm, faces (F, 3) int32, occupancy (R, R, R) bool) of the visual hull
        (:meth:`write_hull`; its grid: ``attrs.hull_grid``)."""
        return self._a("hull/vertices"), self._a("hull/faces"), self._a("hull/occupancy")

    def sample_positions(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(camera (M, 3), lamp (M, 3)) positions of each sample in the object frame, None in stores without
        ``samples/camera_position`` and ``samples/lamp_position``."""
        if not (self.has("samples/camera_position") and self.has("samples/lamp_position")):
            return None
        return self._a("samples/camera_position"), self._a("samples/lamp_position")

    def measured_poses(self) -> np.ndarray:
        """(N, 4) α, β, γ, λ (degrees) measured at each captured frame (``poses/measured``)."""
        return self._a("poses/measured")

    # ---- bytes: what a renderer needs against what was captured ------------------------------------------
    def _listing(self) -> dict[str, int]:
        """key → bytes of every object of the store as stored: :func:`lightdome.stores.bytes.listing`."""
        return _bytes.listing(self.group, self.url)

    def object_pixels(self) -> tuple[int, int, str]:
        """(object pixels summed over the frames, frames, source): the object's pixels in the capture's
        images, from ``silhouettes/masks`` (else ``samples/texels_seen``):
        :func:`lightdome.stores.bytes.object_pixels`."""
        return _bytes.object_pixels(self.group)

    def byte_counts(self) -> dict:
        """Honest bytes of the store (docs/stores.md, "Bytes"): what a renderer reads (``appearance``,
        ``geometry``, ``metadata``, their sum ``renderer``), ``other``, ``total``, bytes per array, and the
        raw captured pixels of the object against them: :func:`lightdome.stores.bytes.byte_counts`."""
        return _bytes.byte_counts(self._listing(), self.object_pixels())

    # ---- packing: quantised, compressed storage of what a renderer reads (lightdome.stores.packing) -----
    def pack(self, profile: str = DEFAULT_PROFILE, level: int = ZSTD_LEVEL, *, derive: bool = True,
             normal_smoothing_mm: float | None = None) -> dict:
        """Quantise and compress what a renderer reads, in place: :func:`lightdome.stores.packing.pack`."""
        from lightdome.stores import packing

        return packing.pack(self, profile, level, derive=derive, normal_smoothing_mm=normal_smoothing_mm)

    def consolidate(self) -> None:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # zarr warns that consolidated metadata is not in the v3 spec yet
            zarr.consolidate_metadata(self.group.store)
