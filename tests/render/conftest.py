"""Fixtures of the render tests: a small synthetic BTF store and one shared pyrender rasteriser."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


@pytest.fixture(scope="session")
def stores_dir(tmp_path_factory):
    """A stores directory holding ``cyl.zarr`` (see tests/render/synth.py)."""
    from .synth import write_store

    d = tmp_path_factory.mktemp("render-stores")
    write_store(d / "cyl.zarr")
    return d


@pytest.fixture(scope="session")
def cyl(stores_dir):
    from lightdome.render.btfdata import load_btf

    return load_btf(stores_dir / "cyl.zarr")


@pytest.fixture(scope="session")
def cyl_texel(tmp_path_factory):
    """The same cylinder, with ``phong_normals = "texel"`` (Phong per texel normal)."""
    from lightdome.render.btfdata import load_btf

    from .synth import write_store

    path = tmp_path_factory.mktemp("render-texel") / "cylt.zarr"
    write_store(path, phong_normals="texel")
    return load_btf(path)


@pytest.fixture(scope="session")
def cyl_texel_coupled(tmp_path_factory):
    """``cyl_texel`` with every other patch on the coupled diffuse model and patches on every lobe."""
    from lightdome.render.btfdata import load_btf

    from .synth import write_store

    path = tmp_path_factory.mktemp("render-texel-coupled") / "cyltc.zarr"
    write_store(path, phong_normals="texel", diffuse="alternate", lobes="all")
    return load_btf(path)


@pytest.fixture(scope="session")
def cyl_coupled(tmp_path_factory):
    """The cylinder of ``cyl`` (patch Phong), every other patch with the coupled diffuse model."""
    from lightdome.render.btfdata import load_btf

    from .synth import write_store

    path = tmp_path_factory.mktemp("render-coupled") / "cylc.zarr"
    write_store(path, diffuse="alternate")
    return load_btf(path)


@pytest.fixture(scope="session")
def rasterizer():
    from lightdome.render.raster import shared_rasterizer

    return shared_rasterizer()


@pytest.fixture(scope="session")
def cyl_lobes(tmp_path_factory):
    """The cylinder of ``cyl`` (patch Phong, Lambert), its patches on each of the five specular lobes."""
    from lightdome.render.btfdata import load_btf

    from .synth import write_store

    path = tmp_path_factory.mktemp("render-lobes") / "cyll.zarr"
    write_store(path, lobes="all")
    return load_btf(path)
