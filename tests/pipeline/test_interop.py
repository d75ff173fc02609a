"""A reader with nothing but zarr-python and numpy reconstructs a patch from the documented formula."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np

from lightdome.stores.btf import BTFStore

SCRIPT = textwrap.dedent('''
    import json, sys
    import numpy as np
    import zarr
    assert "lightdome" not in sys.modules
    url, p = sys.argv[1], int(sys.argv[2])
    g = zarr.open_group(url, mode="r")
    mode = g.attrs["phong_normals"]
    a = g.attrs
    assert a["lightdome_btf_version"] == 1 and a["phong_normals"] in ("patch", "texel")
    valid = g["samples/valid"][p]
    m = int(np.flatnonzero(valid)[0])
    k = int(g["pca/rank"][p])
    if a["phong_normals"] == "texel":
        # each texel's normal n, and l, v towards the sample's lamp and camera (object frame)
        x = g["patches/texel_position"][p].astype(float)
        n = g["patches/texel_normal"][p].astype(float)
        unit = lambda d: d / np.linalg.norm(d, axis=-1, keepdims=True)
        l = unit(g["samples/lamp_position"][m] - x)
        v = unit(g["samples/camera_position"][m] - x)
        cos_nl, cos_nv = np.sum(n * l, -1), np.sum(n * v, -1)
        nl = np.maximum(cos_nl, 0.0)[..., None]
        rv = np.maximum(2 * cos_nl * cos_nv - np.sum(l * v, -1), 0.0)[..., None]
        pe = float(g["phong/p"][p])
        spec = rv ** pe
        if "phong/diffuse" in g and int(g["phong/diffuse"][p]) == 1:  # coupled diffuse
            ca, cb = np.clip(cos_nl, 0, 1), np.clip(cos_nv, 0, 1)
            nl = nl * ((1 - (1 - ca / 2) ** 5) * (1 - (1 - cb / 2) ** 5) / (1 - 0.5 ** 5) ** 2)[..., None]
        lobe = int(g["phong/lobe"][p]) if "phong/lobe" in g else 0
        if a["lobes"][lobe].startswith("ggx"):  # microfacet GGX lobe of width α = phong/p (docs/stores.md)
            h = unit(l + v)
            nh, a2 = np.sum(n * h, -1), pe * pe
            g1 = lambda x: 2 * x / (x + np.sqrt(a2 + (1 - a2) * x * x))  # noqa: E731
            xl, xv = np.maximum(cos_nl, 1e-12), np.maximum(cos_nv, 1e-12)
            s = (a2 / (nh * nh * (a2 - 1) + 1)) ** 2 * g1(xl) * g1(xv) / xv
            if a["lobes"][lobe] == "ggx_schlick":
                s = s * (1 + (1 / 0.04 - 1) * (1 - np.clip((cos_nl + cos_nv) / (2 * nh), 0, 1)) ** 5)
            spec = np.where((nh > 0) & (cos_nl > 0) & (cos_nv > 0), s, 0.0)[..., None]
        elif lobe:  # anisotropic half-vector lobe about the patch frame's t (docs/stores.md)
            h = unit(l + v)
            t = g["patches/frame"][p, 0].astype(float)
            tp = unit(t - np.sum(t * n, -1)[..., None] * n)
            bp = np.cross(n, tp)
            hz, ht, hb = np.sum(n * h, -1), np.sum(tp * h, -1), np.sum(bp * h, -1)
            pt, pb = (4 * pe, pe) if a["lobes"][lobe] == "aniso_t" else (pe, 4 * pe)
            e = (pt * ht ** 2 + pb * hb ** 2) / (ht ** 2 + hb ** 2)
            spec = np.where(hz > 0, np.maximum(hz, 1e-300) ** e, 0.0)[..., None]
    else:
        th_l, ph_l, th_v, ph_v = np.deg2rad(g["samples/dirs"][p, m].astype(float))
        l = np.array([np.sin(th_l) * np.cos(ph_l), np.sin(th_l) * np.sin(ph_l), np.cos(th_l)])
        v = np.array([np.sin(th_v) * np.cos(ph_v), np.sin(th_v) * np.sin(ph_v), np.cos(th_v)])
        r = np.array([-l[0], -l[1], l[2]])
        nl, rv = max(l[2], 0.0), max(float(r @ v), 0.0)
        spec = rv ** float(g["phong/p"][p])
    I = (g["phong/kd"][p].astype(float) * nl + g["phong/ks"][p].astype(float) * spec
         + g["pca/mean"][p].astype(float)
         + np.tensordot(g["pca/coeffs"][p, m, :k].astype(float), g["pca/basis"][p, :k].astype(float), 1))
    print(json.dumps({"m": m, "texture": I.tolist(), "mode": mode,
                      "lightdome_imported": "lightdome" in sys.modules}))
''')


PACKED_SCRIPT = textwrap.dedent('''
    import json, sys
    import numpy as np
    import zarr
    assert "lightdome" not in sys.modules
    url, p = sys.argv[1], int(sys.argv[2])
    g = zarr.open_group(url, mode="r")

    def value(name):  # docs/stores.md "Storage": stored integers × <name>_scale (+ <name>_offset)
        a = g[name][p].astype(float)
        if name + "_scale" in g:
            sc = g[name + "_scale"]
            a = a * sc[p if sc.shape[0] > 1 else 0]
        if name + "_offset" in g:
            off = g[name + "_offset"]
            a = a + off[p if off.shape[0] > 1 else 0]
        return a

    out = {n: value(n).tolist() for n in ("phong/kd", "phong/ks", "pca/mean")}
    # pca/coeffs with the attribute "compact": pca/coeffs_values holds the entries of the valid samples
    # below each patch's rank, patch by patch, rank by rank, sample by sample; the others are 0
    c = g["pca/coeffs"]
    assert c.attrs.get("compact")
    # samples/valid with the attribute "bits": samples/valid_bits holds np.packbits along the samples
    assert g["samples/valid"].attrs.get("bits")
    valid = np.unpackbits(g["samples/valid_bits"][...], axis=1, count=g["samples/valid"].shape[1]).astype(bool)
    rank = g["pca/rank"][...].astype(int)
    out["samples/valid"] = valid[p].tolist()
    counts = valid.sum(1) * rank
    start = int(counts[:p].sum())
    mine = g["pca/coeffs_values"][start:start + counts[p]].astype(float).reshape(rank[p], valid[p].sum())
    coeffs = np.zeros(c.shape[1:])
    coeffs[np.flatnonzero(valid[p]), :rank[p]] = mine.T
    sc = g["pca/coeffs_scale"]
    out["pca/coeffs"] = (coeffs * sc[p if sc.shape[0] > 1 else 0]).tolist()
    # the mesh, attribute "delta": stored as differences along axis 0, values = their cumulative sum;
    # the vertices then as integers × mesh/vertices_scale + mesh/vertices_offset
    for name in ("mesh/vertices", "mesh/faces"):
        a = g[name]
        assert a.attrs.get("delta")
        values = np.cumsum(a[...], axis=0, dtype=a.dtype)
        if name + "_scale" in g:
            values = values.astype(np.float32) * g[name + "_scale"][...] + g[name + "_offset"][...]
        out[name] = values[p].tolist()  # one row, as the others
    print(json.dumps(out))
''')


def test_plain_zarr_reader_decodes_a_packed_store(packed_store, tmp_path):
    """The default store is packed (int8 with per-patch scales): a plain reader decodes it as documented."""
    inline_store = packed_store
    st = BTFStore.open(inline_store)
    assert st.attrs["storage"]["profile"]
    script = tmp_path / "packed_reader.py"
    script.write_text(PACKED_SCRIPT)
    p = int(np.argmax(st.valid.sum(1) * (np.asarray(st.rank) > 0)))  # a patch with eigen-textures
    out = subprocess.run([sys.executable, "-I", str(script), inline_store, str(p)], capture_output=True,
                         text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    for name, theirs in res.items():
        np.testing.assert_allclose(np.asarray(theirs), st._a(name)[p], rtol=1e-5, atol=1e-4)
    assert {"mesh/vertices", "mesh/faces", "samples/valid"} <= set(res)


def test_plain_zarr_reader_reconstructs_like_lightdome(inline_store, tmp_path):
    """The unpacked layout (``pack: false``) needs nothing but zarr and the documented formula."""
    script = tmp_path / "reader.py"
    script.write_text(SCRIPT)
    st = BTFStore.open(inline_store)
    lobes, diffuse = st.lobes(), st.diffuse_models()
    # patches on an anisotropic lobe, on Phong, and on each diffuse model, where the store has them
    picks = {int(np.flatnonzero(lobes == k)[0]) for k in (0, 1, 2, 3, 4) if (lobes == k).any()}
    picks |= {int(np.flatnonzero(diffuse == k)[0]) for k in (0, 1) if (diffuse == k).any()}
    assert (lobes != 0).any()  # the check covers the anisotropic formula
    for p in sorted(picks):
        _check_patch(inline_store, script, tmp_path, p)


def _check_patch(inline_store, script, tmp_path, p):
    # -I: isolated mode, so neither the repository nor the editable install's path hooks leak in
    out = subprocess.run([sys.executable, "-I", str(script), inline_store, str(p)], capture_output=True,
                         text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["lightdome_imported"] is False
    assert res["mode"] == "texel"  # the pipeline's default: per-texel normals and directions
    theirs = np.asarray(res["texture"])
    ours = BTFStore.open(inline_store).reconstruct(p, res["m"])
    assert theirs.shape == ours.shape == (14, 14, 3)
    np.testing.assert_allclose(theirs, ours, atol=1e-3)
    assert ours.mean() > 5  # a real texture, not zeros
