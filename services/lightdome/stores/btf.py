"""The BTF store: one zarr v3 group per object (layout in docs/stores.md, section "BTF store").

Writer and reader in one class. The pipeline creates the group once (:meth:`BTFStore.create`), its stages
add arrays, and the block tasks of the chord each write only the chunks of their own block of patches
(every per-patch array is chunked along P in blocks of ``block_size``), so concurrent workers never
touch the same chunk and re-running a task rewrites the same chunks with the same bytes.

Readers (the render service, or anybody with plain zarr-python) use :meth:`BTFStore.open` and the
properties below; :meth:`BTFStore.reconstruct` is the documented formula.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import zarr

from lightdome.core.btf import half_vector_terms, texel_phong_factors
from lightdome.core.btf import reconstruct as _reconstruct
from lightdome.core.conventions import normalize
from lightdome.stores import damage
from lightdome.stores.capture import software_versions
from lightdome.stores.damage import DamagedStore  # noqa: F401 (re-exported)

BTF_VERSION = 1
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
        """``name[sel]``; :class:`DamagedStore` naming the array (and chunk) if it cannot be read."""
        return damage.read(self.group, name, self.url or "BTF store", sel)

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
        """kd, ks (P,S,S,3), p (P,) and diffuse (P,): each patch's diffuse model, an index into
        ``lightdome.core.btf.DIFFUSE_MODELS`` (0, Lambert, for stores written before it existed)."""
        return {"kd": self._a("phong/kd"), "ks": self._a("phong/ks"), "p": self._a("phong/p"),
                "diffuse": self.diffuse_models(), "lobe": self.lobes()}

    def lobes(self) -> np.ndarray:
        """(P,) int: each patch's specular lobe, an index into ``lightdome.core.btf.LOBES`` (all Phong in
        stores without ``phong/lobe``)."""
        if self.has("phong/lobe"):
            return self._a("phong/lobe").astype(np.int64)
        return np.zeros(self.n_patches, np.int64)

    def diffuse_models(self) -> np.ndarray:
        """(P,) int: each patch's diffuse model (all Lambert in stores without ``phong/diffuse``)."""
        if self.has("phong/diffuse"):
            return self._a("phong/diffuse").astype(np.int64)
        return np.zeros(self.n_patches, np.int64)

    @cached_property
    def rank(self) -> np.ndarray:
        return self._a("pca/rank")

    def basis(self, p: int) -> np.ndarray:
        """(rank_p, S, S, 3) eigen-textures of patch p (float32)."""
        k = int(self.group["pca/rank"][p])
        return np.asarray(self.group["pca/basis"][p, :k], dtype=np.float32)

    def coeffs(self, p: int) -> np.ndarray:
        """(M, rank_p) coefficients of patch p."""
        k = int(self.group["pca/rank"][p])
        return np.asarray(self.group["pca/coeffs"][p, :, :k])

    def reconstruct(self, p: int, m: int | np.ndarray) -> np.ndarray:
        """Texture (S,S,3) of patch p under sample m (or (len(m),S,S,3) for an index array), 8-bit units."""
        g = self.group
        k = int(g["pca/rank"][p])
        kd = np.asarray(g["phong/kd"][p])
        ks = np.asarray(g["phong/ks"][p])
        pe = float(g["phong/p"][p])
        diffuse = int(g["phong/diffuse"][p]) if "phong/diffuse" in g else 0
        lobe = int(g["phong/lobe"][p]) if "phong/lobe" in g else 0
        mean = np.asarray(g["pca/mean"][p], dtype=np.float64)
        basis = np.asarray(g["pca/basis"][p, :k], dtype=np.float64)
        dirs = np.asarray(g["samples/dirs"][p, m])
        coeffs = np.asarray(g["pca/coeffs"][p, m, :k])
        terms = None
        if self.attrs.get("phong_normals") == "texel":
            # each texel's own normal and directions to the sample's camera and lamp (docs/stores.md)
            pos = np.asarray(g["patches/texel_position"][p], np.float64)  # (S, S, 3)
            nrm = np.asarray(g["patches/texel_normal"][p], np.float64)
            cam = np.atleast_2d(np.asarray(g["samples/camera_position"][m], np.float64))
            lamp = np.atleast_2d(np.asarray(g["samples/lamp_position"][m], np.float64))
            terms = texel_phong_factors(pos[None], nrm[None], cam[:, None, None], lamp[:, None, None])
            if lobe:
                t_ref = np.asarray(g["patches/frame"][p, 0], np.float64)
                v = normalize(cam[:, None, None] - pos[None])
                l = normalize(lamp[:, None, None] - pos[None])  # noqa: E741
                terms = (*terms, *half_vector_terms(l, v, nrm[None], t_ref))
        return _reconstruct(kd, ks, pe, dirs, basis, coeffs, mean, terms, diffuse, lobe)

    def blocks_done(self) -> np.ndarray:
        return self._a("blocks/done") if self.has("blocks/done") else np.zeros(0, bool)

    def nbytes_stored(self) -> int:
        """Bytes on disk of the store (local stores only; 0 when it cannot be measured)."""
        import os

        root = self.url
        if not root or "://" in root or not os.path.isdir(root):
            return 0
        total = 0
        for dirpath, _, files in os.walk(root):
            for f in files:
                total += os.path.getsize(os.path.join(dirpath, f))
        return total

    def consolidate(self) -> None:
        zarr.consolidate_metadata(self.group.store)
