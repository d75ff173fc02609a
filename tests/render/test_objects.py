"""Delete and rename of objects through the render service, on real stores on disk: token, names, a job
writing the object (its partial store), and the caches forgetting."""

from __future__ import annotations

import shutil

import pytest
import zarr
from fastapi.testclient import TestClient

from lightdome.render.service import RenderSettings, create_app

from .test_service import BODY

TOKEN = "objects-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def objects(stores_dir, tmp_path):
    """A fresh objects folder with ``a`` and ``b`` (copies of the synthetic cylinder)."""
    for name in ("a", "b"):
        shutil.copytree(stores_dir / "cyl.zarr", tmp_path / f"{name}.zarr")
    return tmp_path


@pytest.fixture
def client(objects):
    with TestClient(create_app(RenderSettings(stores_dir=str(objects), token=TOKEN))) as c:
        yield c


def ids(client) -> list[str]:
    return [o["id"] for o in client.get("/v1/objects").json()["objects"]]


def test_delete_removes_the_store_and_the_service_forgets_it(client, objects):
    assert client.post("/v1/objects/a/renders", json=BODY, headers=AUTH).status_code == 200  # cached now
    r = client.delete("/v1/objects/a", headers=AUTH)
    assert r.status_code == 200 and r.json() == {"id": "a", "action": "deleted", "previous_id": None}
    assert sorted(p.name for p in objects.iterdir()) == ["b.zarr"]  # no trash left behind
    assert ids(client) == ["b"]
    assert client.get("/v1/objects/a").status_code == 404
    r = client.post("/v1/objects/a/renders", json=BODY, headers=AUTH)
    assert r.status_code == 404 and "unknown object 'a'" in r.json()["detail"]
    assert client.delete("/v1/objects/a", headers=AUTH).status_code == 404


def test_rename_moves_the_store_and_renders_under_the_new_name(client, objects):
    assert client.post("/v1/objects/a/renders", json=BODY, headers=AUTH).status_code == 200
    r = client.post("/v1/objects/a/rename", json={"name": "can-2"}, headers=AUTH)
    assert r.status_code == 200 and r.json() == {"id": "can-2", "action": "renamed", "previous_id": "a"}
    assert ids(client) == ["b", "can-2"]
    assert client.post("/v1/objects/a/renders", json=BODY, headers=AUTH).status_code == 404
    r = client.post("/v1/objects/can-2/renders", json=BODY, headers=AUTH)
    assert r.status_code == 200 and r.headers["x-object-id"] == "can-2"
    assert client.get("/v1/objects/can-2").json()["n_patches"] == 48


def test_rename_refuses_a_taken_name_and_invalid_names(client, objects):
    r = client.post("/v1/objects/a/rename", json={"name": "b"}, headers=AUTH)
    assert r.status_code == 409 and "'b' already exists" in r.json()["detail"]
    for bad in ("../x", "x/y", ".hidden", "a..b", "", "x" * 65):
        r = client.post("/v1/objects/a/rename", json={"name": bad}, headers=AUTH)
        assert r.status_code == 422, (bad, r.text)
        assert r.json()["detail"][0]["loc"] == ["body", "name"]
    r = client.post("/v1/objects/a/rename", json={"name": "c", "replace": True}, headers=AUTH)
    assert r.status_code == 422  # no extra fields: nothing is ever replaced
    assert client.post("/v1/objects/a/rename", json={"name": "a"}, headers=AUTH).status_code == 409
    assert client.post("/v1/objects/nope/rename", json={"name": "c"}, headers=AUTH).status_code == 404
    assert client.delete("/v1/objects/..%2Fb", headers=AUTH).status_code in (404, 422)
    assert ids(client) == ["a", "b"]  # nothing moved


def test_both_need_the_token(client):
    assert client.delete("/v1/objects/a").status_code == 401
    assert client.post("/v1/objects/a/rename", json={"name": "c"}).status_code == 401
    assert client.delete("/v1/objects/a", headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert ids(client) == ["a", "b"]


def _partial(objects, name: str, job: str, status: str | None):
    """A job's partial store beside the object, as the pipeline writes it (stages.partial_path)."""
    path = objects / f"{name}.zarr.partial-{job}"
    if status is None:  # created but no zarr.json yet: the job is starting
        path.mkdir()
        return path
    shutil.copytree(objects / "a.zarr", path)
    zarr.open_group(str(path), mode="r+").attrs["status"] = status
    return path


@pytest.mark.parametrize("status", ["running", "success", None])
def test_both_refuse_while_a_job_writes_the_object(client, objects, status):
    _partial(objects, "a", "job123", status)
    for r in (client.delete("/v1/objects/a", headers=AUTH),
              client.post("/v1/objects/a/rename", json={"name": "c"}, headers=AUTH)):
        assert r.status_code == 409 and "job job123 is writing" in r.json()["detail"], r.text
    # nor may a rename take the name a job is about to install
    r = client.post("/v1/objects/b/rename", json={"name": "a2"}, headers=AUTH)
    assert r.status_code == 200
    _partial(objects, "new", "job9", "running")
    r = client.post("/v1/objects/a2/rename", json={"name": "new"}, headers=AUTH)
    assert r.status_code == 409 and "job job9" in r.json()["detail"]
    assert (objects / "a.zarr" / "zarr.json").is_file()


def test_a_failed_or_cancelled_job_no_longer_blocks(client, objects):
    _partial(objects, "a", "j1", "failed")
    _partial(objects, "a", "j2", "cancelled")
    assert client.delete("/v1/objects/a", headers=AUTH).status_code == 200
    assert ids(client) == ["b"]
    assert (objects / "a.zarr.partial-j1").is_dir()  # the job's own partial store stays for a retry


def test_a_store_left_running_by_an_interrupted_writer_can_be_deleted_not_renamed(client, objects):
    """No job writes an object in place, so ``status: running`` there is a leftover, never a writer."""
    zarr.open_group(str(objects / "a.zarr"), mode="r+").attrs["status"] = "running"
    r = client.post("/v1/objects/a/rename", json={"name": "c"}, headers=AUTH)
    assert r.status_code == 409 and "interrupted writer" in r.json()["detail"]
    assert (objects / "a.zarr" / "zarr.json").is_file()
    assert client.delete("/v1/objects/a", headers=AUTH).status_code == 200
    assert ids(client) == ["b"]


def test_a_damaged_store_can_be_deleted(client, objects):
    (objects / "a.zarr" / "zarr.json").write_text("{not json")
    assert {o["id"]: o["status"] for o in client.get("/v1/objects").json()["objects"]}["a"] == "damaged"
    assert client.delete("/v1/objects/a", headers=AUTH).status_code == 200
    assert ids(client) == ["b"]


def test_a_capture_store_is_never_deleted(client, objects):
    g = zarr.open_group(str(objects / "cap.zarr"), mode="w", zarr_format=3)
    g.attrs["lightdome_capture_version"] = 1
    r = client.delete("/v1/objects/cap", headers=AUTH)
    assert r.status_code == 409 and "capture store" in r.json()["detail"]
    assert (objects / "cap.zarr" / "zarr.json").is_file()


def test_export_streams_the_store_as_a_zip_that_opens_as_the_same_store(client, objects, tmp_path):
    import io
    import zipfile

    import numpy as np

    r = client.get("/v1/objects/a/export")  # reading: no token
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    assert r.headers["content-disposition"] == 'attachment; filename="a.zarr.zip"'
    with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
        assert zf.testzip() is None
        names = zf.namelist()
        assert "a.zarr/zarr.json" in names and all(n.startswith("a.zarr/") for n in names)
        zf.extractall(tmp_path / "unpacked")
    on_disk = sorted(p.relative_to(objects).as_posix() for p in (objects / "a.zarr").rglob("*") if p.is_file())
    assert sorted(names) == on_disk
    a = zarr.open_group(str(objects / "a.zarr"), mode="r")
    b = zarr.open_group(str(tmp_path / "unpacked" / "a.zarr"), mode="r")
    np.testing.assert_array_equal(a["pca/basis"][...], b["pca/basis"][...])
    assert client.get("/v1/objects/a/export").content == r.content  # same store, same bytes


def test_export_is_bounded_and_refused_while_a_job_writes(objects):
    small = RenderSettings(stores_dir=str(objects), token=TOKEN, max_export_bytes=10_000)
    with TestClient(create_app(small)) as c:
        r = c.get("/v1/objects/a/export")
        assert r.status_code == 413 and "larger than this service exports" in r.json()["detail"]
        assert c.get("/v1/objects/nope/export").status_code == 404
        assert c.get("/v1/objects/..%2Fa/export").status_code in (404, 422)
    _partial(objects, "b", "job5", "running")
    with TestClient(create_app(RenderSettings(stores_dir=str(objects)))) as c:
        r = c.get("/v1/objects/b/export")
        assert r.status_code == 409 and "job job5 is writing" in r.json()["detail"]


def test_delete_waits_for_an_export_being_streamed(objects):
    """While a download of the store is still being sent, delete and rename answer 409; after it, they work."""
    with TestClient(create_app(RenderSettings(stores_dir=str(objects), token=TOKEN))) as c:
        with c.stream("GET", "/v1/objects/a/export") as r:
            assert r.status_code == 200
            chunks = r.iter_bytes()
            first = next(chunks)
            assert first.startswith(b"PK")
            d = c.delete("/v1/objects/a", headers=AUTH)
            assert d.status_code == 409 and "being exported" in d.json()["detail"]
            rest = b"".join(chunks)
        assert len(first + rest) > 10_000
        assert c.delete("/v1/objects/a", headers=AUTH).status_code == 200
