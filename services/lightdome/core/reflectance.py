"""The reflectance models of the BTF store, each described once: its name and store index, what its
parameter means, its formula text, its numpy evaluation and the fit family that proposes it.

A store patch has one diffuse model (``phong/diffuse``, an index into :data:`DIFFUSE_MODELS`) and one
specular lobe (``phong/lobe``, an index into :data:`LOBES`) with one width ``phong/p`` (an exponent, or
GGX's α). Texture = kd · n·l · D + ks · S (docs/stores.md). Everything else takes the models from here:

* the fit (:mod:`lightdome.core.btf`) tries the candidates of each requested :data:`FAMILIES` entry (the
  job's ``lobes``: "aniso" is aniso_t and aniso_b, "ggx" is ggx and ggx_schlick) with the family's
  widths, bounds and scoring rules;
* the store's writer records :func:`store_attrs` (names and formula texts), its reader maps a store's
  indices through the names it recorded (:func:`stored_indices`), so old stores stay readable;
* the renderer's per-patch path calls :func:`diffuse_term` / :func:`specular`, and its compiled per-pixel
  pass (:mod:`lightdome.render.kernels`) takes its integer constants from :func:`index` /
  :func:`diffuse_index` and its numeric constants from this module (tests/render/test_reflectance.py
  holds the kernels to the numpy evaluations below, lobe by lobe).

Adding a lobe: write its numpy evaluation, add a :class:`Model` to :data:`_LOBES` (at the end: the index
is stored) and, for a new job choice, a :class:`Family`; then its per-pixel function in
``render/kernels.py`` and a branch in ``kernels.specular_lobe`` (docs/pipeline.md, "Adding a lobe").

Pure numpy (``lightdome.core`` is the importable library of the project).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .conventions import dot, normalize

# ---- constants of the models (the compiled kernels read them from here) --------------------------------
COUPLED_NORM = 1.0 / (1.0 - 0.5 ** 5) ** 2  # D = 1 facing lamp and camera, so kd keeps Lambert's meaning
ANISO_RATIO = 4.0  # an anisotropic lobe's exponent across its sharp axis / along the other
GGX_F0 = 0.04  # the dielectric coat's reflectance at normal incidence (ggx_schlick)


@dataclass(frozen=True)
class Cosines:
    """What a model reads at one point (arrays broadcasting with each other and the width): max(n·l, 0),
    max(r·v, 0) (r = l mirrored about n), n·v, and the half vector h = unit(l + v) as n·h and its
    components along the tangent axes t', b' (:func:`half_vector_terms`). A model states which it needs
    (:attr:`Model.needs`); the others may be None.

    ``memo`` keeps what the lobes compute from the cosines alone (or per scalar width), so a fit trying
    many lobes and widths on the same cosines computes it once: never change the arrays after use."""

    nl: np.ndarray | None = None
    rv: np.ndarray | None = None
    nv: np.ndarray | None = None
    nh: np.ndarray | None = None
    ht: np.ndarray | None = None
    hb: np.ndarray | None = None
    memo: dict = field(default_factory=dict, compare=False, repr=False)


@dataclass(frozen=True)
class Model:
    """One diffuse model or specular lobe.

    ``index`` is what the store holds (``phong/diffuse`` or ``phong/lobe``): never renumber. ``evaluate``
    (``(width, Cosines) -> array``): a lobe's S, or a diffuse model's shape D (the diffuse regressor is
    max(n·l, 0)·D). ``width``: the meaning of ``phong/p`` for a lobe (None for a diffuse model).
    ``family``: the job choice (``lobes`` / ``diffuse``) that makes the fit try it."""

    name: str
    kind: str  # "diffuse" or "specular"
    index: int
    family: str
    needs: tuple[str, ...]  # fields of Cosines it reads
    evaluate: Callable
    width: str | None = None
    formula: str | None = None  # diffuse: the text of attrs.diffuse_formula (None: D = 1)
    doc: str = ""


@dataclass(frozen=True)
class Family:
    """A job's choice of specular lobes (``params.lobes``) and how the fit proposes and scores them.

    ``widths``: the default candidate widths (Phong's exponents are the job's ``exponents``); ``max_value``
    the largest ks a fit may give; ``margin``: a lobe of this family replaces another family's only where
    it cuts the squared error to this fraction (None: any improvement); ``censored``: fitted without the
    clipped samples and scored with them as lower bounds; ``refit``: after the outlier clamp, "exponent"
    (fit again, choosing the width again), "coefficients" (kd, ks again, same lobe and width) or "none"
    (keep the fit); ``formula``: its text in ``attrs.lobe_formula`` (Phong's is ``attrs.phong_formula``)."""

    name: str
    lobes: tuple[str, ...]
    widths: tuple[float, ...] = ()
    max_value: float = 510.0
    margin: float | None = None
    censored: bool = False
    refit: str = "coefficients"
    formula: str | None = None

    @property
    def members(self) -> tuple[int, ...]:
        """The store indices of its lobes."""
        return tuple(index(n) for n in self.lobes)


# ---- the diffuse models ----------------------------------------------------------------------------------

def coupled_diffuse(nl, nv) -> np.ndarray:
    """Ashikhmin–Shirley's coupled-diffuse shape D = (1 − (1 − n·l/2)⁵)(1 − (1 − n·v/2)⁵), normalised to 1
    at n·l = n·v = 1 (cosines clipped to [0, 1]).

    A glossy coat (paper, lacquer, plastic) reflects more of the light specularly towards grazing angles,
    so less of it reaches the diffuse substrate and comes back out: the body darkens towards grazing
    light *and* view, which Lambert's n·l alone cannot express (it depends on n·v not at all). Fitted as
    one more candidate per patch, by least squares like the exponent, so a matte patch keeps Lambert.
    """
    a = np.clip(np.asarray(nl, np.float64), 0.0, 1.0)
    b = np.clip(np.asarray(nv, np.float64), 0.0, 1.0)
    return (1.0 - (1.0 - 0.5 * a) ** 5) * (1.0 - (1.0 - 0.5 * b) ** 5) * COUPLED_NORM


_DIFFUSE = (
    Model("lambert", "diffuse", 0, "lambert", ("nl",), lambda w, c: 1.0,
          doc="Lambert's kd·max(n·l, 0), the paper's Phong"),
    Model("coupled", "diffuse", 1, "coupled", ("nl", "nv"), lambda w, c: coupled_diffuse(c.nl, c.nv),
          formula=("D = (1 - (1 - n.l/2)^5) * (1 - (1 - n.v/2)^5) / (1 - 0.5^5)^2, n.l and n.v clipped to "
                   "[0, 1] (Ashikhmin-Shirley coupled diffuse)"),
          doc="Ashikhmin–Shirley's coupled diffuse: darker towards grazing light and view (glossy coats)"),
)


# ---- the specular lobes ----------------------------------------------------------------------------------

def phong_lobe(rv, p) -> np.ndarray:
    """Phong's round lobe max(r·v, 0)^p from ``rv`` = max(r·v, 0)."""
    return np.asarray(rv, np.float64) ** p


def anisotropic_lobe(hz, ht, hb, p, lobe: int, memo: dict | None = None) -> np.ndarray:
    """The anisotropic half-vector lobe ``lobe`` (the index of aniso_t or aniso_b) with base exponent
    ``p`` (a number or an array broadcasting with the rest), from n·h and the components of h along the
    tangent axes t', b' (docs/stores.md).

    A fibrous or brushed surface (paper fibres, a weave, brushed metal) has a highlight that is narrow
    across the fibres and long along them; Phong's lobe is round. On the can (fibre highlights with
    exponents 150 / 30) the lobe cut the leave-one-sample-out error of the fit by 8 % and, fitted with the
    capture's middle tilt left out, the 6 % darkness Phong predicts there to 1.5 %.

    The exponent is e = p·q with q depending on the directions only, so S = exp(p · q·ln(n·h)); ``memo``
    (a dict kept with the cosines) holds q·ln(n·h) for the next width.
    """
    key = ("aniso", int(lobe))
    got = None if memo is None else memo.get(key)
    if got is None:
        hz = np.asarray(hz, np.float64)
        ht2 = np.asarray(ht, np.float64) ** 2
        hb2 = np.asarray(hb, np.float64) ** 2
        rt, rb = (ANISO_RATIO, 1.0) if LOBES[int(lobe)] == "aniso_t" else (1.0, ANISO_RATIO)
        tang = ht2 + hb2
        q = np.where(tang > 1e-12, (rt * ht2 + rb * hb2) / np.maximum(tang, 1e-12), 0.5 * (rt + rb))
        got = (hz > 0, q * np.log(np.maximum(hz, 1e-300)))
        if memo is not None:
            memo[key] = got
    lit, q_log_nh = got
    return np.where(lit, np.exp(p * q_log_nh), 0.0)


def ggx_lobe(nh, nl, nv, alpha, lobe: int, memo: dict | None = None) -> np.ndarray:
    """The microfacet lobe ``lobe`` (the index of ggx or ggx_schlick) of width ``alpha`` from n·h, n·l
    and n·v (docs/stores.md): the GGX (Trowbridge–Reitz) distribution D with Smith's separable shadowing
    G = G1(n·l)·G1(n·v), as radiance under unit irradiance, D·G·F/(4 n·l n·v)·n·l, normalised to 1 at
    n·l = n·v = n·h = 1 (so ks is the mirror-direction value, as for Phong); F = 1 for "ggx" (metals: the
    colour of F0 is in ks), Schlick's F/F0 with F0 = :data:`GGX_F0` (a dielectric coat) for
    "ggx_schlick", with l·h = (n·l + n·v)/(2 n·h) (h = (l + v)/|l + v|).

    Rough plastic and rough metal highlights (Mitsuba's roughplastic / roughconductor) have GGX's long
    tails: a Phong lobe fitted to the samples is too broad at the peak and too dim beyond it.

    ``memo`` (a dict kept with the cosines): the two lobes share D·G at a scalar width and the Fresnel
    factor depends on the directions only, so each is computed once for all the candidates of a fit.
    """
    key = ("ggx", float(alpha)) if memo is not None and np.ndim(alpha) == 0 else None
    s = None if key is None else memo.get(key)
    if s is None:
        nh = np.asarray(nh, np.float64)
        nl = np.asarray(nl, np.float64)
        nv = np.asarray(nv, np.float64)
        a2 = np.asarray(alpha, np.float64) ** 2
        ok = (nh > 0) & (nl > 0) & (nv > 0)
        d = a2 / (nh * nh * (a2 - 1.0) + 1.0)
        x, y = np.maximum(nl, 1e-12), np.maximum(nv, 1e-12)
        g = (2.0 * x / (x + np.sqrt(a2 + (1.0 - a2) * x * x))) * (2.0 / (y + np.sqrt(a2 + (1.0 - a2) * y * y)))
        s = np.where(ok, d * d * g, 0.0)
        if key is not None:
            memo[key] = s
    if LOBES[int(lobe)] == "ggx_schlick":
        fresnel = None if memo is None else memo.get("fresnel")
        if fresnel is None:
            nh = np.asarray(nh, np.float64)
            lh = np.clip((np.asarray(nl, np.float64) + nv) / (2.0 * np.maximum(nh, 1e-12)), 0.0, 1.0)
            fresnel = 1.0 + (1.0 / GGX_F0 - 1.0) * (1.0 - lh) ** 5
            if memo is not None:
                memo["fresnel"] = fresnel
        s = s * fresnel
    return s


_HALF = ("nh", "ht", "hb")
_EXPONENT = "exponent p"
_ALPHA = "GGX width α (not an exponent)"
_LOBES = (
    Model("phong", "specular", 0, "phong", ("rv",), lambda p, c: phong_lobe(c.rv, p), width=_EXPONENT,
          doc="Phong's round lobe max(r·v, 0)^p, the paper's"),
    Model("aniso_t", "specular", 1, "aniso", _HALF, lambda p, c: anisotropic_lobe(c.nh, c.ht, c.hb, p, 1, c.memo),
          width=_EXPONENT + f" (p_t = {ANISO_RATIO:g} p, p_b = p)",
          doc="half-vector lobe sharp across the patch's t axis (fibres, weaves, brushed metal)"),
    Model("aniso_b", "specular", 2, "aniso", _HALF, lambda p, c: anisotropic_lobe(c.nh, c.ht, c.hb, p, 2, c.memo),
          width=_EXPONENT + f" (p_t = p, p_b = {ANISO_RATIO:g} p)",
          doc="half-vector lobe sharp across the patch's b axis"),
    Model("ggx", "specular", 3, "ggx", ("nh", "nl", "nv"), lambda a, c: ggx_lobe(c.nh, c.nl, c.nv, a, 3, c.memo),
          width=_ALPHA, doc="microfacet GGX lobe with Smith shadowing, F = 1 (rough metals)"),
    Model("ggx_schlick", "specular", 4, "ggx", ("nh", "nl", "nv"),
          lambda a, c: ggx_lobe(c.nh, c.nl, c.nv, a, 4, c.memo), width=_ALPHA,
          doc=f"GGX with Schlick's Fresnel for a dielectric coat, F0 = {GGX_F0:g} (rough plastics)"),
)

FAMILIES = (
    Family("phong", ("phong",), refit="exponent"),
    Family("aniso", ("aniso_t", "aniso_b"), widths=(4.0, 8.0, 16.0, 32.0, 64.0, 128.0),
           formula=("S = max(n.h, 0)^e, h = unit(l + v), e = (p_t*h_t^2 + p_b*h_b^2)/(h_t^2 + h_b^2) "
                    "((p_t + p_b)/2 where h_t = h_b = 0), h_t, h_b the components of h along t' = unit(t - "
                    "(t.n) n) (t = row 0 of patches/frame) and b' = n x t'; "
                    f"aniso_t: p_t = {ANISO_RATIO:g} p, p_b = p; aniso_b: p_t = p, p_b = {ANISO_RATIO:g} p "
                    "(p = phong/p)")),
    # a GGX lobe replaces the patch's Phong or anisotropic lobe only where it cuts the squared error by
    # 10 %: on the ray-cast can (Ashikhmin-Shirley lobes) the marginal choices (median 4 % less error)
    # extrapolated worse to lamps beyond the captured range (-1.5 dB on three-lamp requests); its ks goes
    # up to 2040 (a sharp metal highlight's peak lies far above the clip); clipped samples are lower bounds
    Family("ggx", ("ggx", "ggx_schlick"), widths=(0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.25, 0.3, 0.45, 0.7),
           max_value=2040.0, margin=0.9, censored=True, refit="none",
           formula=("S = (a^2/((n.h)^2 (a^2 - 1) + 1))^2 * G1(n.l) * G1(n.v) / n.v * F, a = phong/p, "
                    "G1(x) = 2x/(x + sqrt(a^2 + (1 - a^2) x^2)), F = 1 (ggx) or "
                    f"1 + (1/{GGX_F0:g} - 1)(1 - l.h)^5 (ggx_schlick), l.h = (n.l + n.v)/(2 n.h); S = 0 "
                    "unless n.l, n.v, n.h > 0 (S = 1 at n.l = n.v = n.h = 1)")),
)

# ---- the registry ----------------------------------------------------------------------------------------
DIFFUSE_MODELS = tuple(m.name for m in _DIFFUSE)  # phong/diffuse indexes this
LOBES = tuple(m.name for m in _LOBES)  # phong/lobe indexes this
FAMILY_NAMES = tuple(f.name for f in FAMILIES)  # the job's choices of lobes
_BY_NAME = {m.name: m for m in _LOBES}
_FAMILY = {f.name: f for f in FAMILIES}


def _check() -> None:
    for models in (_DIFFUSE, _LOBES):
        if [m.index for m in models] != list(range(len(models))):
            raise AssertionError("model indices must be 0, 1, ... in order (they are stored)")
    if sorted(n for f in FAMILIES for n in f.lobes) != sorted(LOBES) or any(
            _BY_NAME[n].family != f.name for f in FAMILIES for n in f.lobes):
        raise AssertionError("every lobe belongs to exactly one family, the one it names")
    if FAMILIES[0].name != "phong" or FAMILIES[0].refit != "exponent":
        raise AssertionError("Phong's family comes first: the fit chooses its exponent, then tries the others")
    censored = [f.censored for f in FAMILIES]
    if censored != sorted(censored):
        raise AssertionError("censored families come last (they are scored against censored errors)")


_check()


def index(name: str) -> int:
    """The store index (``phong/lobe``) of the specular lobe ``name``."""
    return _BY_NAME[name].index


def diffuse_index(name: str) -> int:
    """The store index (``phong/diffuse``) of the diffuse model ``name``."""
    return DIFFUSE_MODELS.index(name)


def lobe(i: int | str) -> Model:
    """The specular lobe with store index (or name) ``i``."""
    return _BY_NAME[i] if isinstance(i, str) else _LOBES[int(i)]


def diffuse_model(i: int | str) -> Model:
    """The diffuse model with store index (or name) ``i``."""
    return _DIFFUSE[DIFFUSE_MODELS.index(i) if isinstance(i, str) else int(i)]


def family(name: str) -> Family:
    """The fit family (a job's ``lobes`` entry) ``name``."""
    return _FAMILY[name]


def family_of(i: int) -> Family:
    """The family of the lobe with store index ``i``."""
    return _FAMILY[_LOBES[int(i)].family]


def store_attrs() -> dict:
    """The model attributes a BTF store records (docs/stores.md): the names its indices refer to and
    the formula texts of the diffuse models and lobes beyond Lambert and Phong."""
    return {"diffuse_models": list(DIFFUSE_MODELS),
            "diffuse_formula": "; ".join(m.formula for m in _DIFFUSE if m.formula),
            "lobes": list(LOBES),
            "lobe_formula": "; ".join(f"{'/'.join(f.lobes)}: {f.formula}" for f in FAMILIES if f.formula)}


def stored_indices(values, stored_names, kind: str) -> np.ndarray:
    """A store's ``phong/lobe`` (``kind`` "specular") or ``phong/diffuse`` ("diffuse") values as indices
    of this registry, through the names the store recorded (``attrs.lobes`` / ``attrs.diffuse_models``;
    None: stores written before them, whose indices are today's). Raises ValueError on a name this
    version does not know."""
    values = np.asarray(values, np.int64)
    names = LOBES if kind == "specular" else DIFFUSE_MODELS
    if stored_names is None or tuple(stored_names) == names[:len(stored_names)]:
        return values
    unknown = sorted(set(stored_names) - set(names))
    if unknown:
        raise ValueError(f"the store uses {kind} models this version does not know: {unknown}")
    return np.array([names.index(n) for n in stored_names], np.int64)[values]


# ---- evaluation ------------------------------------------------------------------------------------------

def _require(m: Model, c: Cosines) -> None:
    missing = [n for n in m.needs if getattr(c, n) is None]
    if missing:
        raise ValueError(f"the {m.kind} model {m.name!r} needs {', '.join(missing)}"
                         + (" (the half-vector terms n·h, h_t, h_b)" if "nh" in missing else ""))


def specular(i: int, width, c: Cosines) -> np.ndarray:
    """S of the lobe with store index ``i`` at width ``width`` (exponent or α) and cosines ``c``."""
    m = _LOBES[int(i)]
    _require(m, c)
    return m.evaluate(width, c)


def diffuse_term(i: int, nl, nv=None) -> np.ndarray:
    """The diffuse regressor of model ``i``: ``nl`` (max(n·l, 0)) times the model's shape D (``nl``
    itself for Lambert)."""
    m = _DIFFUSE[int(i)]
    if m.formula is None:  # D = 1
        return nl
    if nv is None:
        raise ValueError(f"the {m.name} diffuse model needs n·v: pass terms=(nl, rv, nv)")
    return nl * m.evaluate(None, Cosines(nl=nl, nv=nv))


# ---- the directions a model reads ------------------------------------------------------------------------

def unit_from_local(theta_deg, phi_deg) -> np.ndarray:
    """Unit vector(s) (..., 3) in the patch frame for local (θ, φ) in degrees (n = +z)."""
    th, ph = np.deg2rad(theta_deg), np.deg2rad(phi_deg)
    return np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=-1)


def phong_terms(dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(max(n·l, 0), max(r·v, 0)) for local directions ``dirs`` (..., 4) in degrees."""
    dirs = np.asarray(dirs, dtype=np.float64)
    lv = unit_from_local(dirs[..., 0], dirs[..., 1])
    vv = unit_from_local(dirs[..., 2], dirs[..., 3])
    nl = lv[..., 2]
    # r = 2 (n·l) n - l  with n = z:  (-lx, -ly, lz)
    rv = -lv[..., 0] * vv[..., 0] - lv[..., 1] * vv[..., 1] + lv[..., 2] * vv[..., 2]
    return np.maximum(nl, 0.0), np.maximum(rv, 0.0)


def phong_factors_from_cosines(nl, nv, lv) -> tuple[np.ndarray, np.ndarray]:
    """(max(n·l, 0), max(r·v, 0)) from the cosines n·l, n·v and l·v (r = l mirrored about n, so
    r·v = 2(n·l)(n·v) − l·v): the one Phong formula of the pipeline's fit, the store reader and the
    renderer."""
    nl = np.asarray(nl, np.float64)
    return np.maximum(nl, 0.0), np.maximum(2.0 * nl * nv - lv, 0.0)


def texel_phong_factors(position: np.ndarray, normal: np.ndarray, camera: np.ndarray,
                        lamp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(max(n·l, 0), max(r·v, 0), n·v) at texels with ``position`` and unit ``normal`` (..., 3) for a camera
    and a point lamp at ``camera``, ``lamp`` (..., 3) in the same (object) frame; r = l mirrored about n.
    The Phong terms of stores with ``attrs.phong_normals == "texel"`` (n·v for the coupled diffuse)."""
    v = normalize(np.asarray(camera, np.float64) - position)
    l = normalize(np.asarray(lamp, np.float64) - position)  # noqa: E741
    nv = dot(normal, v)
    return (*phong_factors_from_cosines(dot(normal, l), nv, dot(l, v)), nv)


def view_cosines(dirs: np.ndarray) -> np.ndarray:
    """n·v = cos θv for local directions ``dirs`` (..., 4) in degrees."""
    return np.cos(np.deg2rad(np.asarray(dirs, np.float64)[..., 2]))


def tangent_axes(n, t) -> tuple[np.ndarray, np.ndarray]:
    """(t', b') for unit normals ``n`` and a tangent reference ``t`` (…, 3) (the patch frame's t):
    t' = unit(t − (t·n) n), b' = n × t'."""
    n = np.asarray(n, np.float64)
    t = np.asarray(t, np.float64)
    tp = normalize(t - dot(t, n)[..., None] * n)
    return tp, np.cross(n, tp)


def half_vector_terms(l, v, n, t, axes: tuple[np.ndarray, np.ndarray] | None = None,  # noqa: E741
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n·h, h·t', h·b') for unit light and view vectors ``l``, ``v``, unit normals ``n`` and a tangent
    reference ``t`` (…, 3) (the patch frame's t): t' = unit(t − (t·n) n), b' = n × t'. ``axes``:
    :func:`tangent_axes` (n, t), when many directions meet the same normals."""
    h = normalize(np.asarray(l, np.float64) + np.asarray(v, np.float64))
    tp, bp = tangent_axes(n, t) if axes is None else axes
    return dot(np.asarray(n, np.float64), h), dot(tp, h), dot(bp, h)


def local_half_vector(dirs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n·h, h_t, h_b) for local directions ``dirs`` (..., 4) in degrees (the patch frame: t = x, b = y)."""
    dirs = np.asarray(dirs, np.float64)
    h = normalize(unit_from_local(dirs[..., 0], dirs[..., 1]) + unit_from_local(dirs[..., 2], dirs[..., 3]))
    return h[..., 2], h[..., 0], h[..., 1]
