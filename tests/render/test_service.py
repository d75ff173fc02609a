"""The render service over HTTP: formats, listing, validation (404/422) and overload (503)."""

from __future__ import annotations

import io
import json
import threading

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from lightdome.render.service import RenderSettings, create_app

BODY = {"camera": {"position": [0, 60, 400], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov_deg": 25,
                   "width": 64, "height": 48},
        "lights": [{"direction": [0.3, 0.5, 1.0], "intensity": 1.0},
                   {"position": [-300, 200, 400], "intensity": 0.5}],
        "falloff": "inverse",
        "deformation": [{"op": "bend", "angle_deg": 60, "axis": [1, 0, 0]},
                        {"op": "twist", "angle_deg": 90, "axis": [0, 1, 0]}],
        "background": [0, 0, 0], "options": {"model_only": False}}


@pytest.fixture(scope="module")
def client(stores_dir):
    app = create_app(RenderSettings(stores_dir=str(stores_dir), max_concurrent=1, max_queue=1))
    with TestClient(app) as c:
        yield c


def test_health_and_listing(client):
    assert client.get("/healthz").json()["ok"] is True
    objs = client.get("/v1/objects").json()["objects"]
    assert [o["id"] for o in objs] == ["cyl"]
    assert objs[0]["n_patches"] == 48 and objs[0]["patch_size"] == 8
    detail = client.get("/v1/objects/cyl").json()
    assert detail["attrs"]["lamp"]["distance_mm"] == 500.0
    assert client.get("/v1/objects/nothing-here").status_code == 404


def test_render_png_npy_exr(client):
    import cv2

    r = client.post("/v1/objects/cyl/renders", json=BODY)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    png = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert png.shape == (48, 64, 3) and png.max() > 20

    r = client.post("/v1/objects/cyl/renders?format=npy", json=BODY)
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-npy"
    arr = np.load(io.BytesIO(r.content))
    assert arr.shape == (48, 64, 3) and arr.dtype == np.float32
    # the PNG is the float image rounded to 8 bits (BGR on disk)
    assert np.abs(png[..., ::-1].astype(float) - np.clip(arr * 255, 0, 255)).max() <= 0.51

    r = client.post("/v1/objects/cyl/renders", json=BODY, headers={"Accept": "image/x-exr"})
    assert r.status_code == 200 and r.headers["content-type"] == "image/x-exr"
    assert np.array_equal(_read_exr(r.content), arr)


def _read_exr(data: bytes) -> np.ndarray:
    """Minimal reader of uncompressed scanline float EXR files (independent of the writer)."""
    import struct

    assert data[:4] == b"\x76\x2f\x31\x01"
    pos, attrs = 8, {}
    while data[pos] != 0:
        name_end = data.index(b"\0", pos)
        type_end = data.index(b"\0", name_end + 1)
        size = struct.unpack_from("<i", data, type_end + 1)[0]
        attrs[data[pos:name_end].decode()] = data[type_end + 5:type_end + 5 + size]
        pos = type_end + 5 + size
    assert attrs["compression"] == b"\0"
    x0, y0, x1, y1 = struct.unpack("<iiii", attrs["dataWindow"])
    W, H = x1 - x0 + 1, y1 - y0 + 1
    names = [n.decode() for n in attrs["channels"].split(b"\0")[::1] if n in (b"R", b"G", b"B")]
    offsets = struct.unpack_from(f"<{H}Q", data, pos + 1)
    out = np.zeros((H, W, 3), np.float32)
    for y, off in enumerate(offsets):
        line = np.frombuffer(data, "<f4", count=W * len(names), offset=off + 8).reshape(len(names), W)
        for k, n in enumerate(names):
            out[y, :, "RGB".index(n)] = line[k]
    return out


@pytest.mark.parametrize("change, status, words", [
    (lambda b: b["camera"].update(width=4096, height=4096), 422, "exceeds"),
    (lambda b: b["deformation"].append({"op": "melt", "angle_deg": 3}), 422, "melt"),
    (lambda b: b["deformation"].append({"op": "vertices", "positions": [[0, 0, 0]] * 7}), 422, "7 positions"),
    (lambda b: b["lights"].clear(), 422, "lights"),
    (lambda b: b["lights"][0].update(position=[0, 0, 1]), 422, "exactly one"),
    (lambda b: b["camera"].update(look_at=b["camera"]["position"]), 422, "coincide"),
    # fuzzed: coordinates near 1e300 overflowed the model's checks and failed in the camera model (500)
    (lambda b: b["camera"].update(position=[1e300, 0, 0]), 422, "less than or equal to 1000000"),
    (lambda b: b["camera"].update(look_at=[0, 0, -1e300]), 422, "greater than or equal to -1000000"),
    (lambda b: b["lights"][0].update(direction=[1e-300, 0, 0]), 422, "zero vector"),
])
def test_bad_requests_say_what_is_wrong(client, change, status, words):
    body = json.loads(json.dumps(BODY))
    change(body)
    r = client.post("/v1/objects/cyl/renders", json=body)
    assert r.status_code == status
    assert words in json.dumps(r.json())


def test_nan_unknown_object_bad_id_and_format(client):
    text = json.dumps(BODY).replace('"fov_deg": 25', '"fov_deg": NaN')
    r = client.post("/v1/objects/cyl/renders", content=text, headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and "finite" in r.text
    text = json.dumps(BODY).replace("[0.3, 0.5, 1.0]", "[NaN, 0.5, 1.0]")
    r = client.post("/v1/objects/cyl/renders", content=text, headers={"Content-Type": "application/json"})
    assert r.status_code == 422
    assert client.post("/v1/objects/nope/renders", json=BODY).status_code == 404
    r = client.post("/v1/objects/bad..id/renders", json=BODY)
    assert r.status_code == 422 and "object id" in r.text
    r = client.post("/v1/objects/cyl/renders?format=gif", json=BODY)
    assert r.status_code == 422 and "gif" in r.text


def test_full_service_answers_503_with_retry_after(client):
    admission = client.app.state.admission
    taken = 0
    while admission.try_enter():  # fill every running and waiting slot
        taken += 1
    try:
        assert taken == 2
        r = client.post("/v1/objects/cyl/renders", json=BODY)
        assert r.status_code == 503 and int(r.headers["Retry-After"]) >= 1
    finally:
        for _ in range(taken):
            admission.leave()
    assert client.post("/v1/objects/cyl/renders", json=BODY).status_code == 200


def test_concurrent_clients_get_images_or_503_never_errors(stores_dir):
    """A live uvicorn server with 1 render slot and no queue under 6 simultaneous clients."""
    import socket

    import uvicorn

    from tests.conftest import wait_for

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    app = create_app(RenderSettings(stores_dir=str(stores_dir), max_concurrent=1, max_queue=0))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    base = f"http://127.0.0.1:{port}"
    try:
        wait_for(lambda: httpx.get(base + "/healthz").status_code == 200, 30, what="render service")
        body = json.loads(json.dumps(BODY))
        body["camera"].update(width=256, height=256)
        barrier = threading.Barrier(6)
        results = []

        def one():
            barrier.wait()
            r = httpx.post(base + "/v1/objects/cyl/renders", json=body, timeout=60)
            results.append((r.status_code, r.headers.get("Retry-After")))

        threads = [threading.Thread(target=one) for _ in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        codes = [c for c, _ in results]
        assert len(codes) == 6 and set(codes) <= {200, 503}
        assert codes.count(200) >= 1
        assert all(ra is not None for c, ra in results if c == 503)
    finally:
        server.should_exit = True
        th.join(10)


def test_store_still_being_written_is_409(stores_dir, tmp_path):
    import shutil

    import zarr

    shutil.copytree(stores_dir / "cyl.zarr", tmp_path / "busy.zarr")
    zarr.open_group(str(tmp_path / "busy.zarr"), mode="r+").attrs["status"] = "running"
    with TestClient(create_app(RenderSettings(stores_dir=str(tmp_path)))) as c:
        assert c.get("/v1/objects").json()["objects"][0]["status"] == "running"
        r = c.post("/v1/objects/busy/renders", json=BODY)
        assert r.status_code == 409 and "running" in r.text


def test_alpha_png_carries_the_object_mask(client):
    import cv2

    plain = client.post("/v1/objects/cyl/renders", json=BODY)
    r = client.post("/v1/objects/cyl/renders?alpha=true", json=BODY)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    rgba = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
    rgb = cv2.imdecode(np.frombuffer(plain.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (48, 64, 3) and rgba.shape == (48, 64, 4)  # RGB stays the default
    assert np.array_equal(rgba[..., :3], rgb)
    a = rgba[..., 3]
    assert set(np.unique(a)) == {0, 255}
    # the alpha is the engine's geometric mask: the same as the npy's fourth channel
    npy = np.load(io.BytesIO(client.post("/v1/objects/cyl/renders?format=npy&alpha=1", json=BODY).content))
    assert npy.shape == (48, 64, 4) and set(np.unique(npy[..., 3])) == {0.0, 1.0}
    assert np.array_equal(npy[..., 3] == 1.0, a == 255)
    # background pixels far from the silhouette are black, object pixels mostly lit
    assert rgb[a == 0].mean() < rgb[a == 255].mean()
    exr = client.post("/v1/objects/cyl/renders?format=exr&alpha=true", json=BODY)
    assert exr.status_code == 200 and b"A\0" in exr.content[:400]


def _coverage(header: str) -> dict:
    out = {}
    for part in header.split(";"):
        k, _, v = part.strip().partition("=")
        out[k] = v
    return out


def test_coverage_header_from_the_captured_positions(stores_dir, tmp_path):
    """A store with samples/camera_position and samples/lamp_position (as the pipeline writes): the header's
    angles are the exact distances to the nearest captured direction."""
    import shutil

    from lightdome.core.conventions import lamp_direction, object_rotation
    from lightdome.stores.btf import BTFStore

    from .synth import CAMERA_DISTANCE, LAMP_DISTANCE, capture_poses

    shutil.copytree(stores_dir / "cyl.zarr", tmp_path / "cov.zarr")
    poses = capture_poses()  # α every 30°, β = 0, λ 0° and 45°
    Rs = [object_rotation(a, b, g) for a, b, g, _ in poses]
    st = BTFStore.open(str(tmp_path / "cov.zarr"), mode="r+")
    st.write_array("samples/camera_position", np.array([R.T @ [0, 0, CAMERA_DISTANCE] for R in Rs]))
    st.write_array("samples/lamp_position",
                   np.array([R.T @ (LAMP_DISTANCE * lamp_direction(p[3])) for R, p in zip(Rs, poses, strict=True)]))
    body = json.loads(json.dumps(BODY))
    body["deformation"] = []
    az = np.deg2rad(15.0)  # halfway between the captured α = 0° and 30° on the equator
    body["camera"]["position"] = [400 * np.sin(az), 0.0, 400 * np.cos(az)]
    body["lights"] = [{"direction": [0.0, 1.0, 0.0]},  # straight above: 90° from every captured lamp
                      {"position": (LAMP_DISTANCE * lamp_direction(45.0)).tolist()}]  # a captured one (α = 0)
    with TestClient(create_app(RenderSettings(stores_dir=str(tmp_path)))) as c:
        r = c.post("/v1/objects/cov/renders", json=body)
        assert r.status_code == 200
        cov = _coverage(r.headers["x-lightdome-coverage"])
        assert float(cov["view"]) == pytest.approx(15.0, abs=0.05)
        light = [float(x) for x in cov["light"].split(",")]
        assert light[0] == pytest.approx(90.0, abs=0.05) and light[1] == pytest.approx(0.0, abs=0.05)
        pair = [float(x) for x in cov["pair"].split(",")]
        assert pair[0] == pytest.approx(90.0, abs=0.05) and pair[1] == pytest.approx(15.0, abs=0.05)
        assert cov["threshold"] == "25" and cov["outside"] == "true"
        body["lights"] = body["lights"][1:]  # the captured lamp alone: inside
        cov = _coverage(c.post("/v1/objects/cov/renders", json=body).headers["x-lightdome-coverage"])
        assert cov["outside"] == "false" and cov["light"] == "0.0"
        assert "X-Lightdome-Coverage" in r.headers["access-control-expose-headers"]


def test_coverage_header_without_captured_positions(client):
    """Older stores (no samples/*_position): the directions come from samples/dirs through the patch frames."""
    body = json.loads(json.dumps(BODY))
    body["camera"]["position"] = [0.0, 0.0, 400.0]  # the captured view of α = 0
    body["lights"] = [{"direction": [0.0, 0.0, 1.0]}]  # the lamp at the camera (λ = 0), captured too
    cov = _coverage(client.post("/v1/objects/cyl/renders", json=body).headers["x-lightdome-coverage"])
    assert float(cov["view"]) < 3.0 and float(cov["light"]) < 3.0 and cov["outside"] == "false"
    body["camera"]["position"] = [0.0, 400.0, 1.0]  # from straight above: the capture never looked there
    body["camera"]["up"] = [0.0, 0.0, -1.0]
    cov = _coverage(client.post("/v1/objects/cyl/renders", json=body).headers["x-lightdome-coverage"])
    assert float(cov["view"]) > 80.0 and cov["outside"] == "true"


def _truncate_first_chunk(store, array: str) -> str:
    """Cut the first chunk file of ``array`` in half; returns its path inside the store."""
    chunk = sorted(p for p in (store / array / "c").rglob("*") if p.is_file())[0]
    data = chunk.read_bytes()
    chunk.write_bytes(data[: len(data) // 2])
    return str(chunk.relative_to(store))


def test_damaged_stores_are_named_in_the_listing_and_never_500(stores_dir, tmp_path):
    """Issue 16: a garbage zarr.json, a missing array or a truncated chunk in one store is reported by name
    (status "damaged", reason) beside the good ones; rendering it is a 409 naming store and array."""
    import shutil

    for name in ("good", "garbage", "noarray", "truncated"):
        shutil.copytree(stores_dir / "cyl.zarr", tmp_path / f"{name}.zarr")
    (tmp_path / "garbage.zarr" / "zarr.json").write_text("{ not json")
    shutil.rmtree(tmp_path / "noarray.zarr" / "phong" / "kd")
    chunk = _truncate_first_chunk(tmp_path / "truncated.zarr", "pca/basis")
    with TestClient(create_app(RenderSettings(stores_dir=str(tmp_path))), raise_server_exceptions=False) as c:
        r = c.get("/v1/objects")
        assert r.status_code == 200, r.text
        objs = {o["id"]: o for o in r.json()["objects"]}
        assert set(objs) == {"good", "garbage", "noarray", "truncated"}
        assert objs["good"]["status"] == "success" and objs["good"]["reason"] is None
        assert objs["garbage"]["status"] == "damaged" and "zarr.json" in objs["garbage"]["reason"]
        assert objs["noarray"]["status"] == "damaged" and "'phong/kd' is missing" in objs["noarray"]["reason"]
        assert objs["truncated"]["status"] == "success"  # not known before anyone reads the chunk
        assert c.post("/v1/objects/good/renders", json=BODY).status_code == 200
        for oid, words in (("garbage", "zarr.json"), ("noarray", "phong/kd"), ("truncated", "pca/basis")):
            r = c.post(f"/v1/objects/{oid}/renders", json=BODY)
            assert r.status_code == 409, (oid, r.status_code, r.text)
            assert f"{oid}.zarr" in r.json()["detail"] and words in r.json()["detail"], r.text
        assert chunk.replace("/c/", "/c/") in c.post("/v1/objects/truncated/renders", json=BODY).json()["detail"]
        # once found, the truncated chunk is in the listing too
        objs = {o["id"]: o for o in c.get("/v1/objects").json()["objects"]}
        assert objs["truncated"]["status"] == "damaged" and "pca/basis" in objs["truncated"]["reason"]
        assert c.get("/v1/objects/garbage").status_code == 409


def test_renders_need_the_token_when_the_service_has_one(stores_dir):
    app = create_app(RenderSettings(stores_dir=str(stores_dir), token="r-token"))
    with TestClient(app) as c:
        assert c.post("/v1/objects/cyl/renders", json=BODY).status_code == 401
        assert c.get("/v1/objects").status_code == 200  # reading stays open
        r = c.post("/v1/objects/cyl/renders", json=BODY, headers={"Authorization": "Bearer r-token"})
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"


def _expected_quality(store_url: str) -> dict:
    """What ``GET /v1/objects/{id}/quality`` must answer for a store, from its arrays read with plain zarr and
    the documented rules (docs/render.md): 20 equal bins of the used patches' RMS residual from 0 to the
    next whole level (at least 1), counted here by bin index; the rank per patch; the cylindrical layout
    (azimuth about +Y, height from the top); light and view directions of the valid samples binned on the
    module's θ and φ edges."""
    import zarr

    from lightdome.render.quality import PHI_EDGES, THETA_EDGES

    g = zarr.open_group(store_url, mode="r", zarr_format=3)
    have = {k for k, _ in g.members(max_depth=None)}
    out: dict = {"status": g.attrs.get("status")}
    rank = np.asarray(g["pca/rank"][...])
    if "quality/rms_error" in have:
        v = np.asarray(g["quality/rms_error"][...], float)[np.asarray(g["quality/n_valid_samples"][...]) > 0]
        top = max(1.0, float(np.ceil(v.max())))
        counts = np.bincount(np.minimum((v / (top / 20)).astype(int), 19), minlength=20)
        out["residual_histogram"] = {"edges": np.linspace(0.0, top, 21).round(3).tolist(), "counts": counts.tolist(),
                                     "what": "RMS residual error per patch, 8-bit units"}
    out["rank_per_patch"] = rank.astype(int).tolist()
    c = np.asarray(g["patches/centre"][...])  # float32 as stored, like the service's layout
    az = (np.arctan2(c[:, 0], c[:, 2]) + np.pi) / (2 * np.pi)
    height = 1.0 - (c[:, 1] - c[:, 1].min()) / (float(np.ptp(c[:, 1])) or 1.0)
    out["patch_layout"] = {"uv": np.stack([az, height], 1).clip(0, 1).round(4).tolist(), "kind": "cylindrical"}
    d = np.asarray(g["samples/dirs"][...], float)[np.asarray(g["samples/valid"][...], bool)]

    def binned(theta, phi):
        i = np.clip(np.searchsorted(THETA_EDGES, np.clip(theta, 0, 90), side="right") - 1, 0, len(THETA_EDGES) - 2)
        j = np.clip(np.searchsorted(PHI_EDGES, (phi + 180.0) % 360.0 - 180.0, side="right") - 1, 0, len(PHI_EDGES) - 2)
        counts = np.zeros((len(THETA_EDGES) - 1, len(PHI_EDGES) - 1), int)
        np.add.at(counts, (i, j), 1)
        return {"theta_edges": THETA_EDGES, "phi_edges": PHI_EDGES, "counts": counts.tolist()}

    out["coverage"] = {"light": binned(d[:, 0], d[:, 1]), "view": binned(d[:, 2], d[:, 3])}
    return out


def test_quality_pictures_of_a_store(stores_dir, tmp_path):
    """GET /v1/objects/{id}/quality: the data the gateway's /api/quality/{id} gave for the same store; 404
    for an unknown object, 409 naming the store for a damaged one, 422 for an unsafe name."""
    import shutil

    import zarr

    shutil.copytree(stores_dir / "cyl.zarr", tmp_path / "q.zarr")
    g = zarr.open_group(str(tmp_path / "q.zarr"), mode="r+", zarr_format=3)
    P = g["pca/rank"].shape[0]
    rng = np.random.default_rng(3)
    g["quality/rms_error"][...] = np.abs(rng.normal(3, 1.5, P)).astype("float32")
    g["quality/n_valid_samples"][...] = np.where(np.arange(P) % 5 == 0, 0, 6).astype("int32")
    for name in ("plain", "damaged"):
        shutil.copytree(stores_dir / "cyl.zarr", tmp_path / f"{name}.zarr")
    shutil.rmtree(tmp_path / "plain.zarr" / "quality")  # a store without the per-patch quality arrays
    chunk = _truncate_first_chunk(tmp_path / "damaged.zarr", "samples/dirs")
    with TestClient(create_app(RenderSettings(stores_dir=str(tmp_path))), raise_server_exceptions=False) as c:
        r = c.get("/v1/objects/q/quality")
        assert r.status_code == 200, r.text
        got = r.json()
        assert got == _expected_quality(str(tmp_path / "q.zarr"))
        assert set(got) == {"status", "residual_histogram", "rank_per_patch", "patch_layout", "coverage"}
        assert sum(got["residual_histogram"]["counts"]) == P - len(range(0, P, 5))
        assert got["patch_layout"]["kind"] == "cylindrical" and len(got["rank_per_patch"]) == P
        # a store without the quality arrays: that part is left out, not null
        plain = c.get("/v1/objects/plain/quality").json()
        assert "residual_histogram" not in plain and plain == _expected_quality(str(tmp_path / "plain.zarr"))
        r = c.get("/v1/objects/nothing-here/quality")
        assert r.status_code == 404 and "unknown object 'nothing-here'" in r.json()["detail"]
        r = c.get("/v1/objects/damaged/quality")
        assert r.status_code == 409, r.text
        assert "damaged.zarr" in r.json()["detail"] and "samples/dirs" in r.json()["detail"], r.text
        assert chunk.split("/c/")[0] in r.json()["detail"]
        assert c.get("/v1/objects/a..b/quality").status_code == 422
