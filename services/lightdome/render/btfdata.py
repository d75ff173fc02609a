"""A BTF store loaded into memory with everything a render needs that does not depend on the request.

Stores are small (a can of 1,764 patches of 14×14 texels and 72 samples is a few tens of MB), so the
render service reads every array once, keeps it as numpy and precomputes the request-independent parts:
patch grid fits, the face → patch map, the patch centres' faces, the embedded
sample directions and (lazily) the Delaunay triangulations. :class:`StoreCache` keeps one loaded store
per object id.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lightdome.core import interp, shading
from lightdome.core.deform import reference_bbox
from lightdome.stores.btf import BTFStore, NotABTFStore
from lightdome.stores.damage import DamagedStore
from lightdome.stores.raycast import raycast_scene

__all__ = ["BTFData", "Coverage", "StoreCache", "NotABTFStore", "DamagedStore", "REQUIRED_ARRAYS", "captured_directions", "coverage", "load_btf"]


@dataclass
class BTFData:
    name: str
    url: str
    attrs: dict
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    face_patch: np.ndarray  # (F,) int64
    texel_face: np.ndarray  # (P, S, S) int64
    texel_bary: np.ndarray  # (P, S, S, 3)
    texel_ok: np.ndarray  # (P, S, S) bool: texel lies on the surface
    texel_normal: np.ndarray  # (P, S, S, 3) stored texel normals (rest mesh)
    frame: np.ndarray  # (P, 3, 3) rows t, b, n
    centre: np.ndarray  # (P, 3)
    centre_face: np.ndarray  # (P,) face under the texel nearest the centre
    centre_bary: np.ndarray  # (P, 3)
    kd: np.ndarray  # (P, S, S, 3) float32
    ks: np.ndarray
    p_exp: np.ndarray  # (P,)
    diffuse: np.ndarray  # (P,) int64: each patch's diffuse model (core.reflectance.DIFFUSE_MODELS)
    lobe: np.ndarray  # (P,) int64: each patch's specular lobe (core.reflectance.LOBES)
    mean: np.ndarray  # (P, S, S, 3) float32
    basis: np.ndarray  # (P, K, S, S, 3) float32
    rank: np.ndarray  # (P,)
    coeffs: np.ndarray  # (P, M, K) float32
    valid: np.ndarray  # (P, M)
    dirs: np.ndarray  # (P, M, 4)
    # request-independent derived data
    embedded: np.ndarray = field(init=False)  # (P, M, 4)
    grid_o: np.ndarray = field(init=False)
    grid_du: np.ndarray = field(init=False)
    grid_dv: np.ndarray = field(init=False)
    grid_G: np.ndarray = field(init=False)  # (P, 2, 3)
    bbox: tuple[np.ndarray, np.ndarray] = field(init=False)
    texel_phong: bool = field(init=False)  # attrs.phong_normals == "texel": Phong per texel normal
    texel_pitch_mm: float = field(init=False)  # median texel spacing on the surface
    texel_record: np.ndarray = field(init=False)  # (P, S², 12 + 3K) float32: kd, ks, n, mean, E_k per texel
    vertex_normal: np.ndarray = field(init=False)  # (V, 3) unit vertex normals of the rest mesh
    rest_texel_points: np.ndarray = field(init=False)  # (P, S, S, 3) texel positions on the rest mesh
    mean_nonzero: bool = field(init=False)  # pca/mean is zero in uncentred stores: skip adding it
    _grid_operator: object = field(init=False, default=None)  # scipy.sparse (3P, V), see grid_fits
    _delaunay: interp.DelaunayCache | None = field(init=False, default=None)
    _lock: threading.Lock = field(init=False, default_factory=threading.Lock)

    def __post_init__(self):
        # the compiled per-pixel pass (render.kernels) reads these layouts; make them so once
        self.kd, self.ks, self.mean, self.basis = (np.ascontiguousarray(a, np.float32)
                                                   for a in (self.kd, self.ks, self.mean, self.basis))
        self.texel_normal = np.ascontiguousarray(self.texel_normal, np.float64)
        self.texel_ok = np.ascontiguousarray(self.texel_ok, bool)
        self.p_exp = np.ascontiguousarray(self.p_exp, np.float64)
        self.diffuse = np.ascontiguousarray(self.diffuse, np.int64)
        self.lobe = np.ascontiguousarray(self.lobe, np.int64)
        self.faces = np.ascontiguousarray(self.faces, np.int64)
        self.vertices = np.ascontiguousarray(self.vertices, np.float64)
        self.face_patch = np.ascontiguousarray(self.face_patch, np.int64)
        self.coeffs = np.ascontiguousarray(self.coeffs, np.float32)
        self.valid = np.ascontiguousarray(self.valid, bool)
        # one contiguous row per texel with everything the per-pixel pass samples (render.kernels): kd, ks,
        # the texel normal, the mean and the eigen-textures up to the largest rank, 3 channels each
        P, S = self.kd.shape[:2]
        K = int(self.rank.max()) if self.rank.size else 0
        self.basis = np.ascontiguousarray(self.basis[:, :K])  # the rest is padding
        rec = np.empty((P, S, S, 12 + 3 * K), np.float32)
        rec[..., 0:3], rec[..., 3:6], rec[..., 6:9], rec[..., 9:12] = self.kd, self.ks, self.texel_normal, self.mean
        rec[..., 12:] = self.basis.transpose(0, 2, 3, 1, 4).reshape(P, S, S, 3 * K)
        self.texel_record = rec.reshape(P, S * S, -1)
        self.embedded = interp.embed(self.dirs)
        pos = self.rest_texel_points = self.texel_points(self.vertices)
        self.mean_nonzero = bool(np.any(self.mean))
        self.grid_o, self.grid_du, self.grid_dv = shading.fit_patch_grids(pos, self.texel_ok)
        self.grid_G = shading.grid_inverse(self.grid_du, self.grid_dv)
        self._grid_operator = self._grid_fit_operator()
        step = np.concatenate([np.linalg.norm(self.grid_du, axis=1), np.linalg.norm(self.grid_dv, axis=1)])
        step = step[step > 0]
        self.texel_pitch_mm = float(np.median(step)) if step.size else 0.0
        self.bbox = reference_bbox(self.vertices)
        self.texel_phong = self.attrs.get("phong_normals") == "texel"
        from lightdome.core.deform import vertex_normals

        self.vertex_normal = vertex_normals(self.vertices, self.faces)

    # ---- sizes ----------------------------------------------------------------------------------------
    @property
    def n_patches(self) -> int:
        return self.kd.shape[0]

    @property
    def patch_size(self) -> int:
        return self.kd.shape[1]

    @property
    def n_samples(self) -> int:
        return self.dirs.shape[1]

    @property
    def lamp_distance(self) -> float:
        return float((self.attrs.get("lamp") or {}).get("distance_mm") or 1000.0)

    # ---- interpolation of per-vertex quantities at texels / patch centres --------------------------
    def texel_points(self, per_vertex: np.ndarray) -> np.ndarray:
        """(P, S, S, 3): a per-vertex quantity interpolated at every texel (zeros off the surface)."""
        f = np.where(self.texel_ok, self.texel_face, 0)
        corners = per_vertex[self.faces[f]]  # (P, S, S, 3, 3)
        out = np.einsum("pstj,pstjk->pstk", self.texel_bary, corners)
        return np.where(self.texel_ok[..., None], out, 0.0)

    def _grid_fit_operator(self):
        """Sparse (3P, V) operator G with ``G @ vertices`` = the rows (o, du, dv) of every patch's grid fit
        (:func:`lightdome.core.shading.fit_patch_grids`) of the texel centres on the mesh with those
        vertices. The fit is linear in the texel centres and they are linear in the vertices, so a
        deformed render's grids are one sparse product (2 ms) instead of interpolating every texel and
        solving the fits again (55 ms on the can)."""
        from scipy.sparse import csr_matrix

        P, S = self.texel_ok.shape[:2]
        T = S * S
        ii, jj = np.meshgrid(np.arange(S, dtype=float), np.arange(S, dtype=float), indexing="ij")
        A = np.stack([np.ones(T), ii.ravel(), jj.ravel()], axis=1)  # (T, 3)
        W = self.texel_ok.reshape(P, T).astype(np.float64)
        AtWA = np.einsum("pt,ta,tb->pab", W, A, A)
        good = W.sum(axis=1) >= 3
        AtWA[~good] = np.eye(3)
        # the fit's coefficients for every texel: (AᵀWA + εI)⁻¹ Aᵀ W, as fit_patch_grids solves it
        C = np.linalg.solve(AtWA + 1e-9 * np.eye(3), np.broadcast_to(A.T, (P, 3, T)) * W[:, None, :])
        C[~good] = 0.0
        f = np.where(self.texel_ok, self.texel_face, 0).reshape(P, T)
        corners = self.faces[f]  # (P, T, 3) vertices of each texel's face
        bary = self.texel_bary.reshape(P, T, 3)
        rows = (np.arange(P)[:, None, None, None] * 3 + np.arange(3)[None, :, None, None])  # (P, 3, 1, 1)
        vals = C[:, :, :, None] * bary[:, None, :, :]  # (P, 3, T, 3)
        cols = np.broadcast_to(corners[:, None], vals.shape)
        rows = np.broadcast_to(rows, vals.shape)
        keep = vals != 0
        return csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(3 * P, len(self.vertices)))

    def grid_fits(self, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(o, du, dv) (P, 3) each: the patch grid fits on the mesh with these (deformed) vertices."""
        g = (self._grid_operator @ vertices).reshape(-1, 3, 3)
        return g[:, 0], g[:, 1], g[:, 2]

    def centre_points(self, per_vertex: np.ndarray) -> np.ndarray:
        corners = per_vertex[self.faces[self.centre_face]]  # (P, 3, 3)
        return np.einsum("pj,pjk->pk", self.centre_bary, corners)

    def rest_ray_scene(self):
        """Open3D ray-casting scene of the undeformed mesh (for shadows), built once."""
        with self._lock:
            if getattr(self, "_rest_scene", None) is None:
                self._rest_scene = raycast_scene(self.vertices, self.faces)
            return self._rest_scene

    def captured_directions(self) -> tuple[np.ndarray, np.ndarray]:
        """(view (M, 3), light (M, 3)): unit directions, in the object frame, from the object frame's origin
        towards the camera and the lamp of every captured sample; read once (:func:`captured_directions`)."""
        with self._lock:
            if getattr(self, "_captured", None) is None:
                self._captured = captured_directions(self)
            return self._captured

    def delaunay(self) -> interp.DelaunayCache:
        with self._lock:
            if self._delaunay is None:
                self._delaunay = interp.DelaunayCache(self.embedded, self.valid)
            return self._delaunay


def captured_directions(data: BTFData) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions (view (M, 3), light (M, 3)) in the object frame from its origin towards the camera and
    the lamp of each of the store's M samples: ``samples/camera_position`` and ``samples/lamp_position``
    (the pipeline writes them from each frame's measured pose). Stores without them: the mean over patches
    of each sample's ``samples/dirs`` turned out of the patch frame into the object frame."""
    from lightdome.core.conventions import direction_from_local, normalize

    try:
        positions = BTFStore.open(data.url).sample_positions()
        if positions is not None:
            cam, lamp = (np.asarray(a, np.float64).reshape(-1, 3) for a in positions)
            return normalize(cam), normalize(lamp)
    except (FileNotFoundError, KeyError, ValueError, NotABTFStore):
        pass
    frame = data.frame[:, None]  # (P, 1, 3, 3) rows t, b, n
    light = direction_from_local(frame, data.dirs[..., 0], data.dirs[..., 1]).mean(axis=0)
    view = direction_from_local(frame, data.dirs[..., 2], data.dirs[..., 3]).mean(axis=0)
    return normalize(view), normalize(light)


@dataclass
class Coverage:
    """How far a request's directions lie from the captured ones (degrees, object frame): ``view`` from the
    camera direction to the nearest captured view direction, ``light[i]`` from lamp i's direction to the
    nearest captured lamp direction, ``pair[i]`` to the nearest captured (lamp, view) pair (the larger of
    the two angles, minimised over the samples)."""

    view: float
    light: list[float]
    pair: list[float]
    threshold: float

    @property
    def outside(self) -> bool:
        return max([self.view, *self.light, *self.pair]) > self.threshold

    def header(self) -> str:
        """``view=…; light=…,…; pair=…,…; threshold=…; outside=true|false`` (the X-Lightdome-Coverage header)."""
        f = ",".join
        return (f"view={self.view:.1f}; light={f(f'{x:.1f}' for x in self.light)}; "
                f"pair={f(f'{x:.1f}' for x in self.pair)}; threshold={self.threshold:g}; "
                f"outside={'true' if self.outside else 'false'}")


def coverage(view_dirs: np.ndarray, light_dirs: np.ndarray, request, threshold_deg: float) -> Coverage:
    """:class:`Coverage` of a :class:`~lightdome.models.render_request.RenderRequest` against captured unit
    directions (:func:`captured_directions`). The request's view direction is ``camera.position −
    camera.look_at`` (towards the camera; as ``lightdome evaluate`` measures its view gap); a point lamp's from
    the origin to its position; a distant lamp's its ``direction``. Directions are in the undeformed object
    frame: a deformation is not accounted for."""
    from lightdome.core.conventions import normalize

    def angles(d: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        return np.degrees(np.arccos(np.clip(dirs @ d, -1.0, 1.0)))

    v = normalize(np.subtract(request.camera.position, request.camera.look_at, dtype=np.float64))
    to_view = angles(v, view_dirs)
    light, pair = [], []
    for li in request.lights:
        d = normalize(np.asarray(li.position if li.position is not None else li.direction, np.float64))
        to_light = angles(d, light_dirs)
        light.append(float(to_light.min()))
        pair.append(float(np.maximum(to_light, to_view).min()))
    return Coverage(view=float(to_view.min()), light=light, pair=pair, threshold=float(threshold_deg))


def _face_patch_from_texels(texel_face: np.ndarray, texel_ok: np.ndarray, n_faces: int,
                            centres: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Patch of each face: the patch owning most of its texels; faces without texels: nearest centre."""
    P = texel_face.shape[0]
    pid = np.broadcast_to(np.arange(P)[:, None, None], texel_face.shape)
    f = texel_face[texel_ok]
    p = pid[texel_ok]
    order = np.lexsort((p, f))
    f, p = f[order], p[order]
    out = np.full(n_faces, -1, np.int64)
    if f.size:
        key = f.astype(np.int64) * (P + 1) + p
        uniq, cnt = np.unique(key, return_counts=True)
        uf, up = uniq // (P + 1), uniq % (P + 1)
        # for every face keep the patch with the largest count
        best = np.lexsort((-cnt, uf))
        first = np.ones(best.size, bool)
        first[1:] = uf[best][1:] != uf[best][:-1]
        out[uf[best][first]] = up[best][first]
    missing = np.flatnonzero(out < 0)
    if missing.size:
        from scipy.spatial import cKDTree

        fc = vertices[faces[missing]].mean(axis=1)
        _, idx = cKDTree(centres).query(fc)
        out[missing] = idx
    return out


def fill_unseen_texels(texel_ok: np.ndarray, arrays: list[np.ndarray]) -> np.ndarray:
    """Give texels that no image saw (kd = ks = 0 everywhere) the data of the nearest seen texel of their
    patch, in place in every per-texel array of ``arrays`` ((P, S, S, …) or (P, K, S, S, …) for the
    basis). Returns the (P, S, S) mask of texels that were filled."""
    from scipy.ndimage import distance_transform_edt

    kd, ks = arrays[0], arrays[1]
    unseen = texel_ok & np.all(kd == 0, axis=-1) & np.all(ks == 0, axis=-1)
    for p in np.flatnonzero(unseen.any(axis=(1, 2))):
        seen = texel_ok[p] & ~unseen[p]
        if not seen.any():
            continue
        _, (ii, jj) = distance_transform_edt(~seen, return_indices=True)
        hole = unseen[p]
        for a in arrays:
            if a.ndim >= 5:  # basis (P, K, S, S, C)
                a[p][:, hole] = a[p][:, ii[hole], jj[hole]]
            else:
                a[p][hole] = a[p][ii[hole], jj[hole]]
    return unseen


def load_btf(url: str | Path, name: str | None = None) -> BTFData:
    """Read a BTF store (docs/stores.md) into memory; raises :class:`NotABTFStore`. Packed stores
    (``BTFStore.pack``: float16, quantised with ``_scale``/``_offset``, derived arrays) read the same: every
    array comes through :class:`BTFStore`, which dequantises and derives, and is upcast here (float32
    appearance, float64 geometry)."""
    store = BTFStore.open(str(url))
    a = store.attrs
    V, F = store.mesh
    vertices = np.asarray(V, np.float64)
    faces = np.asarray(F, np.int64)
    layout = store.patch_layout if store.has("patches/texel_inside") else {
        n: store._a(f"patches/{n}") for n in ("texel_face", "texel_bary", "texel_position",
                                              "texel_normal", "frame")}
    texel_face = np.asarray(layout["texel_face"], np.int64)
    texel_bary = np.asarray(layout["texel_bary"], np.float64)
    texel_ok = texel_face >= 0  # texels outside the patch proper (texel_inside False) still carry data
    frame = np.asarray(layout["frame"], np.float64)
    P, S = texel_face.shape[:2]
    if layout.get("centre") is not None and np.any(layout["centre"]):
        centre = np.asarray(layout["centre"], np.float64)
    else:
        pos = np.asarray(layout["texel_position"], np.float64)
        centre = np.where(texel_ok[..., None], pos, 0).sum((1, 2)) / np.maximum(texel_ok.sum((1, 2)), 1)[:, None]
    # the good texel nearest each patch centre carries the centre's face and barycentrics
    pos = np.asarray(layout["texel_position"], np.float64).reshape(P, S * S, 3)
    d2 = np.sum((pos - centre[:, None]) ** 2, axis=-1)
    d2 = np.where(texel_ok.reshape(P, -1), d2, np.inf)
    near = np.argmin(d2, axis=1)
    tf = texel_face.reshape(P, -1)[np.arange(P), near]
    tb = texel_bary.reshape(P, -1, 3)[np.arange(P), near]
    tf = np.where(tf >= 0, tf, 0)
    if store.has("mesh/face_patch"):
        face_patch = np.asarray(store._a("mesh/face_patch"), np.int64)
    else:
        face_patch = _face_patch_from_texels(texel_face, texel_ok, len(faces), centre, vertices, faces)
    face_patch = np.where(face_patch >= 0, face_patch, 0)
    ph = store.phong
    kd = np.array(ph["kd"], np.float32)
    ks = np.array(ph["ks"], np.float32)
    mean = np.array(store._a("pca/mean"), np.float32)
    basis = np.array(store._a("pca/basis"), np.float32)
    fill_unseen_texels(texel_ok, [kd, ks, mean, basis])
    return BTFData(
        name=name or Path(str(url)).name.removesuffix(".zarr"), url=str(url), attrs=a,
        vertices=vertices, faces=faces, face_patch=face_patch, texel_face=texel_face, texel_bary=texel_bary,
        texel_ok=texel_ok, texel_normal=np.asarray(layout["texel_normal"], np.float64), frame=frame, centre=centre, centre_face=tf, centre_bary=tb,
        kd=kd, ks=ks, p_exp=np.asarray(ph["p"], np.float64), diffuse=ph["diffuse"], lobe=ph["lobe"], mean=mean, basis=basis,
        rank=np.asarray(store._a("pca/rank"), np.int64), coeffs=np.asarray(store._a("pca/coeffs"), np.float32),
        valid=np.asarray(store.valid, bool), dirs=np.asarray(store.dirs, np.float64))


# what a renderer reads from a finished store (docs/stores.md); a store without one of them is damaged
REQUIRED_ARRAYS = ("mesh/vertices", "mesh/faces", "patches/texel_face", "patches/texel_bary",
                   "patches/texel_position", "patches/texel_normal", "patches/frame", "phong/kd", "phong/ks",
                   "phong/p", "pca/mean", "pca/basis", "pca/rank", "pca/coeffs", "samples/valid", "samples/dirs")


class StoreCache:
    """Object id → loaded :class:`BTFData`, opened once per process (thread-safe).

    A store that cannot be read (garbage ``zarr.json``, a required array missing, a chunk that does not
    decode) raises :class:`DamagedStore` naming the store and the array; the damage found is remembered
    for that version of the store's ``zarr.json`` (:meth:`damage`), so the listing reports it."""

    def __init__(self, stores_dir: str | Path):
        self.root = Path(stores_dir)
        self._data: dict[str, tuple[float, BTFData]] = {}
        self._attrs: dict[str, tuple[tuple[int, int], dict]] = {}
        self._damage: dict[str, tuple[tuple[int, int], str]] = {}
        self._lock = threading.Lock()

    def path(self, object_id: str) -> Path:
        return self.root / f"{object_id}.zarr"

    def list_ids(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name.removesuffix(".zarr") for p in self.root.glob("*.zarr")
                      if (p / "zarr.json").exists())

    def _key(self, object_id: str) -> tuple[int, int]:
        st = (self.path(object_id) / "zarr.json").stat()  # FileNotFoundError: unknown object
        return (st.st_mtime_ns, st.st_size)

    def _remember(self, object_id: str, key: tuple[int, int], exc: DamagedStore) -> None:
        with self._lock:
            self._damage[object_id] = (key, str(exc))

    def forget(self, object_id: str) -> None:
        """Drop everything cached of ``object_id`` (its store was deleted or renamed)."""
        with self._lock:
            for d in (self._data, self._attrs, self._damage):
                d.pop(object_id, None)

    def damage(self, object_id: str) -> str | None:
        """Why the store is damaged (as found so far for its current ``zarr.json``), or None."""
        try:
            key = self._key(object_id)
        except FileNotFoundError:
            return None
        with self._lock:
            hit = self._damage.get(object_id)
        return hit[1] if hit is not None and hit[0] == key else None

    def attrs(self, object_id: str) -> dict:
        """The store's attributes, re-read only when its ``zarr.json`` changes (every render checks the
        status; opening the store each time cost a few milliseconds). Raises FileNotFoundError,
        NotABTFStore or DamagedStore (garbage zarr.json; a finished store without a required array)."""
        path = self.path(object_id)
        key = self._key(object_id)
        with self._lock:
            hit = self._attrs.get(object_id)
            if hit is not None and hit[0] == key:
                return hit[1]
        try:
            store = BTFStore.open(str(path))
            attrs = store.attrs
            if attrs.get("status") in (None, "success"):
                missing = [n for n in REQUIRED_ARRAYS if not store.has(n)]
                if missing:
                    raise DamagedStore(f"{path.name}: array {missing[0]!r} is missing"
                                       + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""),
                                       store=path.name, array=missing[0])
        except DamagedStore as exc:
            self._remember(object_id, key, exc)
            raise
        with self._lock:
            self._attrs[object_id] = (key, attrs)
        return attrs

    def get(self, object_id: str) -> BTFData:
        """Loaded store; raises FileNotFoundError (unknown id), NotABTFStore or DamagedStore."""
        path = self.path(object_id)
        if not (path / "zarr.json").exists():
            raise FileNotFoundError(object_id)
        key = self._key(object_id)
        mtime = (path / "zarr.json").stat().st_mtime
        with self._lock:
            hit = self._data.get(object_id)
            if hit is not None and hit[0] == mtime:
                return hit[1]
        try:
            data = load_btf(path, object_id)  # outside the lock: loading takes a while
        except NotABTFStore:
            raise
        except DamagedStore as exc:
            exc = DamagedStore(f"{path.name}: {str(exc).removeprefix(str(path)).lstrip(': ')}",
                               store=path.name, array=exc.array, chunk=exc.chunk)
            self._remember(object_id, key, exc)
            raise exc from None
        except Exception as exc:  # anything else a broken store can raise: still say which store
            exc = DamagedStore(f"{path.name}: cannot be loaded ({type(exc).__name__}: {exc})", store=path.name)
            self._remember(object_id, key, exc)
            raise exc from None
        with self._lock:
            self._data[object_id] = (mtime, data)
        return data
