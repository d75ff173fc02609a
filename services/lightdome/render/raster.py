"""Rasterisation with pyrender on EGL: a visibility buffer (which face covers each pixel).

pyrender draws the deformed mesh unlit (``RenderFlags.FLAT``) with every face's vertices coloured by the
face's index (24 bits in RGB). The texture lookup and the BTF reconstruction then happen in numpy on
that buffer (deferred texturing), so the service can return linear float images (.npy, EXR) with values
above 1 and stay exact: an 8-bit colour pipeline cannot carry HDR radiance or the linearity the paper's
lamp sum needs.

Two details make the buffer exact: multisampling is switched off for this renderer (pyrender draws into a
4× multisample framebuffer and averages it, which would blend the indices of neighbouring faces), and
the OpenGL context lives in one dedicated thread (an EGL context is bound to the thread that made it),
so every call is marshalled to that thread.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from lightdome.core.camera import PinholeCamera

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def _no_msaa_renderer_class():
    import pyrender
    import pyrender.renderer as prr

    class NoMSAARenderer(prr.Renderer):
        """pyrender's Renderer with single-sample framebuffers (exact face indices), reading back the
        colour buffer alone: no blit to a second framebuffer and no depth read-back and linearisation,
        which the visibility buffer does not need (together a third of the rasterisation's time)."""

        def _read_main_framebuffer(self, scene, flags):
            width, height = self._main_fb_dims
            prr.glBindFramebuffer(prr.GL_READ_FRAMEBUFFER, self._main_fb_ms)
            buf = prr.glReadPixels(0, 0, width, height, prr.GL_RGBA, prr.GL_UNSIGNED_BYTE)
            # bottom row first (OpenGL's convention); visible_faces flips it
            return np.frombuffer(buf, dtype=np.uint8).reshape(height, width, 4), None

        def _configure_main_framebuffer(self):
            real = prr.glRenderbufferStorageMultisample

            def single_sample(target, samples, fmt, w, h):
                return real(target, 0, fmt, w, h)

            prr.glRenderbufferStorageMultisample = single_sample
            try:
                super()._configure_main_framebuffer()
            finally:
                prr.glRenderbufferStorageMultisample = real

    return pyrender, NoMSAARenderer


def gl_camera_pose(cam: PinholeCamera) -> np.ndarray:
    """4×4 camera-to-world pose in OpenGL convention (x right, y up, looking down -z)."""
    R = cam.R_wc  # rows: x right, y down, z forward (OpenCV)
    pose = np.eye(4)
    pose[:3, 0] = R[0]
    pose[:3, 1] = -R[1]
    pose[:3, 2] = -R[2]
    pose[:3, 3] = cam.position
    return pose


def encode_ids(n: int) -> np.ndarray:
    """(n, 4) float RGBA colours encoding 1 … n (0 is the background)."""
    k = np.arange(1, n + 1, dtype=np.int64)
    rgb = np.stack([(k >> 16) & 255, (k >> 8) & 255, k & 255], axis=1).astype(np.float32) / 255.0
    return np.hstack([rgb, np.ones((n, 1), np.float32)])


def decode_ids(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3 or 4) uint8 → (H, W) int64 face index, -1 for background (rows as stored)."""
    c = rgb.astype(np.int64)
    return ((c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]) - 1


_SHARED: Rasterizer | None = None
_SHARED_LOCK = threading.Lock()


def shared_rasterizer() -> Rasterizer:
    """The process's rasteriser. One EGL display serves the whole process and tearing one renderer down
    terminates it for all, so every app, command and test in a process shares this one."""
    global _SHARED
    with _SHARED_LOCK:
        if _SHARED is None:
            _SHARED = Rasterizer()
        return _SHARED


class Rasterizer:
    """Owns one pyrender OffscreenRenderer in its own thread; :meth:`visible_faces` is thread-safe.

    Use :func:`shared_rasterizer` rather than making several in one process.
    """

    def __init__(self):
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lightdome-gl")
        self._renderer = None
        self._pyrender = None
        self._size = None
        self._meshes: OrderedDict = OrderedDict()
        self.max_cached_meshes = 8

    # everything below _gl_* runs in the GL thread
    def _gl_setup(self, width: int, height: int):
        if self._renderer is None:
            pyrender, cls = _no_msaa_renderer_class()
            self._pyrender = pyrender
            r = pyrender.OffscreenRenderer(width, height)
            r._renderer.__class__ = cls  # single-sample framebuffers (see module docstring)
            self._renderer = r
            self._size = (width, height)
        elif self._size != (width, height):
            self._renderer.viewport_width = width
            self._renderer.viewport_height = height
            self._size = (width, height)

    def _gl_mesh(self, vertices: np.ndarray, faces: np.ndarray, key):
        """pyrender Mesh of the face-index colouring; meshes with a ``key`` are kept (uploaded once)."""
        if key is not None and key in self._meshes:
            self._meshes.move_to_end(key)
            return self._meshes[key], False
        pr = self._pyrender
        tri = np.asarray(vertices, np.float32)[faces].reshape(-1, 3)
        colours = np.repeat(encode_ids(len(faces)), 3, axis=0)
        mat = pr.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], doubleSided=True)
        prim = pr.Primitive(positions=tri, color_0=colours, material=mat, mode=pr.constants.GLTF.TRIANGLES)
        mesh = pr.Mesh([prim])
        if key is not None:
            self._meshes[key] = mesh
            while len(self._meshes) > self.max_cached_meshes:
                _, old = self._meshes.popitem(last=False)
                for p in old.primitives:
                    p.delete()
        return mesh, key is None

    def _gl_visible_faces(self, vertices: np.ndarray, faces: np.ndarray, cam: PinholeCamera,
                          znear: float, zfar: float, key) -> tuple[np.ndarray, np.ndarray]:
        from .kernels import visible_faces

        self._gl_setup(cam.width, cam.height)
        pr = self._pyrender
        mesh, one_off = self._gl_mesh(vertices, faces, key)
        scene = pr.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0, 0, 0])
        scene.add(mesh)
        # fov from fy so the projection matches PinholeCamera exactly (square pixels)
        yfov = 2.0 * np.arctan(0.5 * cam.height / cam.fy)
        gl_cam = pr.PerspectiveCamera(yfov=yfov, aspectRatio=cam.width / cam.height, znear=znear, zfar=zfar)
        scene.add(gl_cam, pose=gl_camera_pose(cam))
        rgba, _ = self._renderer.render(scene, flags=pr.RenderFlags.FLAT)
        if one_off:  # free the GPU buffers of a deformed mesh used once
            for p in mesh.primitives:
                p.delete()
        return visible_faces(rgba)

    def visible_faces(self, vertices: np.ndarray, faces: np.ndarray, cam: PinholeCamera,
                      znear: float, zfar: float, key=None) -> tuple[np.ndarray, np.ndarray]:
        """The object pixels, as flat indices ``row·W + col`` in increasing order (row 0 at the top), and
        the face seen at each.

        ``key`` names an unchanging mesh (an undeformed store) so its buffers are uploaded once.
        """
        return self._pool.submit(self._gl_visible_faces, vertices, faces, cam, znear, zfar, key).result()

    def close(self):
        def _shutdown():
            if self._renderer is not None:
                self._renderer.delete()
                self._renderer = None
        self._pool.submit(_shutdown).result()
        self._pool.shutdown(wait=True)
