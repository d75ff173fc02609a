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
        cos_nl = np.sum(n * l, -1)
        nl = np.maximum(cos_nl, 0.0)[..., None]
        rv = np.maximum(2 * cos_nl * np.sum(n * v, -1) - np.sum(l * v, -1), 0.0)[..., None]
    else:
        th_l, ph_l, th_v, ph_v = np.deg2rad(g["samples/dirs"][p, m].astype(float))
        l = np.array([np.sin(th_l) * np.cos(ph_l), np.sin(th_l) * np.sin(ph_l), np.cos(th_l)])
        v = np.array([np.sin(th_v) * np.cos(ph_v), np.sin(th_v) * np.sin(ph_v), np.cos(th_v)])
        r = np.array([-l[0], -l[1], l[2]])
        nl, rv = max(l[2], 0.0), max(float(r @ v), 0.0)
    I = (g["phong/kd"][p].astype(float) * nl + g["phong/ks"][p].astype(float) * rv ** float(g["phong/p"][p])
         + g["pca/mean"][p].astype(float)
         + np.tensordot(g["pca/coeffs"][p, m, :k].astype(float), g["pca/basis"][p, :k].astype(float), 1))
    print(json.dumps({"m": m, "texture": I.tolist(), "mode": mode,
                      "lightdome_imported": "lightdome" in sys.modules}))
''')


def test_plain_zarr_reader_reconstructs_like_lightdome(inline_store, tmp_path):
    script = tmp_path / "reader.py"
    script.write_text(SCRIPT)
    p = 5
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
