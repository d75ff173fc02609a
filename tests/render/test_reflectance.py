"""One description of each reflectance model (lightdome.core.reflectance): the registry, the compiled
kernels' constants, the names and formulas a store records and the docs agree, and every registered
model evaluates to the same value in numpy and in the numba kernel."""

from __future__ import annotations

import numpy as np
import pytest

from lightdome.core import reflectance
from lightdome.core.conventions import normalize
from lightdome.core.reflectance import DIFFUSE_MODELS, LOBES, Cosines
from lightdome.render import kernels
from tests.conftest import REPO

# the attribute values stores were written with before the registry: they must stay what is written
OLD_DIFFUSE_FORMULA = ("D = (1 - (1 - n.l/2)^5) * (1 - (1 - n.v/2)^5) / (1 - 0.5^5)^2, n.l and n.v clipped to "
                       "[0, 1] (Ashikhmin-Shirley coupled diffuse)")
OLD_LOBE_FORMULA = (
    "aniso_t/aniso_b: S = max(n.h, 0)^e, h = unit(l + v), e = (p_t*h_t^2 + p_b*h_b^2)/(h_t^2 + h_b^2) "
    "((p_t + p_b)/2 where h_t = h_b = 0), h_t, h_b the components of h along t' = unit(t - (t.n) n) "
    "(t = row 0 of patches/frame) and b' = n x t'; aniso_t: p_t = 4 p, p_b = p; aniso_b: p_t = p, "
    "p_b = 4 p (p = phong/p); ggx/ggx_schlick: S = (a^2/((n.h)^2 (a^2 - 1) + 1))^2 * G1(n.l) * G1(n.v) "
    "/ n.v * F, a = phong/p, G1(x) = 2x/(x + sqrt(a^2 + (1 - a^2) x^2)), F = 1 (ggx) or "
    "1 + (1/0.04 - 1)(1 - l.h)^5 (ggx_schlick), l.h = (n.l + n.v)/(2 n.h); S = 0 unless n.l, n.v, "
    "n.h > 0 (S = 1 at n.l = n.v = n.h = 1)")


def test_the_store_records_the_registry_with_the_values_written_before():
    attrs = reflectance.store_attrs()
    assert attrs == {"diffuse_models": ["lambert", "coupled"], "diffuse_formula": OLD_DIFFUSE_FORMULA,
                     "lobes": ["phong", "aniso_t", "aniso_b", "ggx", "ggx_schlick"],
                     "lobe_formula": OLD_LOBE_FORMULA}
    # store indices are positions in the recorded names; every lobe is in one family, the one it names
    assert [reflectance.index(n) for n in LOBES] == list(range(len(LOBES)))
    assert [reflectance.diffuse_index(n) for n in DIFFUSE_MODELS] == list(range(len(DIFFUSE_MODELS)))
    for f in reflectance.FAMILIES:
        assert all(reflectance.family_of(i) is f for i in f.members)
    assert reflectance.family("aniso").lobes == ("aniso_t", "aniso_b")
    assert reflectance.family("ggx").lobes == ("ggx", "ggx_schlick")


def test_a_store_index_is_read_through_the_names_the_store_recorded():
    v = np.array([0, 1, 2, 1])
    np.testing.assert_array_equal(reflectance.stored_indices(v, None, "specular"), v)  # before attrs.lobes
    np.testing.assert_array_equal(reflectance.stored_indices(v, list(LOBES), "specular"), v)
    np.testing.assert_array_equal(reflectance.stored_indices(v, ["phong", "aniso_t", "aniso_b"], "specular"),
                                  v)  # an older, shorter list
    np.testing.assert_array_equal(reflectance.stored_indices(v, ["ggx", "phong", "aniso_b"], "specular"),
                                  [LOBES.index(n) for n in ("ggx", "phong", "aniso_b", "phong")])
    np.testing.assert_array_equal(reflectance.stored_indices([1, 0], ["coupled", "lambert"], "diffuse"), [0, 1])
    with pytest.raises(ValueError, match="does not know"):
        reflectance.stored_indices(v, ["phong", "velvet"], "specular")


def test_the_kernels_constants_are_the_registry():
    for name in LOBES:
        assert getattr(kernels, "LOBE_" + name.upper()) == reflectance.index(name)
    for name in DIFFUSE_MODELS:
        assert getattr(kernels, "DIFFUSE_" + name.upper()) == reflectance.diffuse_index(name)
    assert (kernels.COUPLED_NORM, kernels.ANISO_RATIO, kernels.GGX_F0) == (
        reflectance.COUPLED_NORM, reflectance.ANISO_RATIO, reflectance.GGX_F0)
    # what the (possibly cached) machine code was compiled with
    assert kernels._compiled_constants() == kernels.MODEL_CONSTANTS


def test_the_docs_list_the_stored_indices():
    text = (REPO / "docs" / "stores.md").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| `phong/lobe`"))
    assert ", ".join(f"{i} `{n}`" for i, n in enumerate(LOBES)) in row
    row = next(line for line in text.splitlines() if line.startswith("| `phong/diffuse`"))
    assert ", ".join(f"{i} `{n}`" for i, n in enumerate(DIFFUSE_MODELS)) in row


def _directions(n, rng):
    """Unit normals, tangent references and lamp/view directions: views above the surface, half the lamps
    near the mirror direction (inside the sharp lobes), the others anywhere (some below the horizon)."""
    nrm = normalize(rng.normal(size=(n, 3)))
    t = rng.normal(size=(n, 3))
    v = normalize(normalize(rng.normal(size=(n, 3))) + 1.2 * nrm)
    mirror = 2.0 * np.einsum("ij,ij->i", nrm, v)[:, None] * nrm - v
    near = normalize(mirror + rng.normal(scale=0.12, size=(n, 3)))
    l = np.where((np.arange(n) % 2 == 0)[:, None], near, normalize(rng.normal(size=(n, 3))))  # noqa: E741
    return nrm, t, l, v


@pytest.mark.parametrize("li", range(len(LOBES)), ids=LOBES)
def test_every_lobe_is_the_same_in_numpy_and_in_the_kernel(li):
    rng = np.random.default_rng(li)
    n, t, l, v = _directions(400, rng)  # noqa: E741
    fam = reflectance.family_of(li)
    widths = fam.widths or (1.0, 8.0, 64.0)
    dot = lambda a, b: np.einsum("ij,ij->i", a, b)  # noqa: E731
    nl_raw, nv, lv = dot(n, l), dot(n, v), dot(l, v)
    rv_raw = 2.0 * nl_raw * nv - lv
    nh, ht, hb = reflectance.half_vector_terms(l, v, n, t)
    for w in widths:
        want = reflectance.specular(li, w, Cosines(nl=np.maximum(nl_raw, 0.0), rv=np.maximum(rv_raw, 0.0),
                                                   nv=nv, nh=nh, ht=ht, hb=hb))
        got = np.array([kernels.specular_lobe(li, float(w), *l[k], *v[k], *n[k], *t[k], max(nl_raw[k], 0.0),
                                              nv[k], rv_raw[k]) for k in range(len(n))])
        assert (want > 1e-3).sum() > 20  # the directions reach the lobe
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("mi", range(len(DIFFUSE_MODELS)), ids=DIFFUSE_MODELS)
def test_every_diffuse_model_is_the_same_in_numpy_and_in_the_kernel(mi):
    rng = np.random.default_rng(10 + mi)
    nl, nv = rng.uniform(0, 1, 300), rng.uniform(-0.3, 1, 300)
    want = reflectance.diffuse_term(mi, nl, nv)
    got = np.array([nl[k] * kernels.diffuse_shape(mi, nl[k], nv[k]) for k in range(len(nl))])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
