"""The one builder of Open3D ray-casting scenes (``o3d.t.geometry.RaycastingScene``) of triangle meshes.

Every ray cast of lightdome goes through it: the pipeline's texels, visibility and silhouettes
(``lightdome.pipeline.geometry.raycast_scene``), a packed store's derived texel faces, the render
service's shadow rays and the simulator's images. It lives with the stores, the lowest layer that may
import Open3D and that every user of it may import (``lightdome.core`` stays free of it).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np


def mesh_scene(meshes: Iterable[tuple[np.ndarray, np.ndarray]]):
    """(scene, ids): a ray-casting scene of the ``(vertices, faces)`` meshes, added in order (vertices as
    float32, faces as uint32), and the geometry id of each in ``cast_rays``' ``geometry_ids`` (None for a
    mesh without faces, which is left out)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    ids: list[int | None] = []
    for v, f in meshes:
        if not len(f):
            ids.append(None)
            continue
        ids.append(scene.add_triangles(o3d.core.Tensor(np.asarray(v, np.float32)),
                                       o3d.core.Tensor(np.asarray(f, np.uint32))))
    return scene, ids


def raycast_scene(vertices: np.ndarray, faces: np.ndarray, *more: tuple[np.ndarray, np.ndarray]):
    """A ray-casting scene of a triangle mesh (and of further ``(vertices, faces)`` occluders)."""
    return mesh_scene(((vertices, faces), *more))[0]
