"""Auth and scopes, bind refusal, webhooks, resumable uploads (tus), retention, slab scale-out."""

from __future__ import annotations

import base64
import json
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from fastapi.testclient import TestClient
from svc_helpers import submit_job, submit_sleep, wait_state, write_dx

from service.auth import hash_key
from workers.settings import ApiKeySpec, Settings

TUS = {"Tus-Resumable": "1.0.0"}


def _keyed(settings: Settings) -> Settings:
    keys = [
        ApiKeySpec(name="reader", sha256=hash_key("k-read"), scopes=["read"]),
        ApiKeySpec(name="beamline", sha256=hash_key("k-submit"), scopes=["read", "submit"]),
        ApiKeySpec(name="ops", sha256=hash_key("k-admin"), scopes=["admin"]),
    ]
    return settings.model_copy(update={"api_keys": keys})


def test_auth_scopes_401_403(settings: Settings, tmp_path: Path) -> None:
    from service.main import create_app

    with TestClient(create_app(_keyed(settings))) as client:
        missing = client.get("/v1/jobs")
        assert (
            missing.status_code == 401
            and missing.headers["content-type"] == "application/problem+json"
        )
        assert missing.headers["www-authenticate"] == "Bearer"
        assert client.get("/v1/jobs", headers={"Authorization": "Bearer wrong"}).status_code == 401
        read = {"Authorization": "Bearer k-read"}
        assert client.get("/v1/jobs", headers=read).status_code == 200
        path = write_dx(tmp_path / "a.h5")
        with open(path, "rb") as fh:
            denied = client.post("/v1/datasets", files={"file": ("a.h5", fh)}, headers=read)
        assert denied.status_code == 403 and "submit" in denied.json()["detail"]
        submit = {"Authorization": "Bearer k-submit"}
        with open(path, "rb") as fh:
            ds = client.post("/v1/datasets", files={"file": ("a.h5", fh)}, headers=submit).json()
        # Records belong to their key: another non-admin key does not see them, admin does.
        assert client.get(f"/v1/datasets/{ds['id']}", headers=read).status_code == 404
        assert (
            client.get(
                f"/v1/datasets/{ds['id']}", headers={"Authorization": "Bearer k-admin"}
            ).status_code
            == 200
        )
        assert client.get("/healthz").status_code == 200  # probes stay open


def test_uploads_stay_their_owners_whoever_finishes_them(
    settings: Settings, tmp_path: Path
) -> None:
    """An admin finishing a user's tus upload made the dataset the admin's (the user then got
    404); a key named "*" was taken for an admin on tus uploads."""
    from service.main import create_app

    starred = ApiKeySpec(name="*", sha256=hash_key("k-star"), scopes=["read", "submit"])
    keyed = _keyed(settings)
    keyed = keyed.model_copy(update={"api_keys": [*keyed.api_keys, starred]})
    raw = write_dx(tmp_path / "a.h5").read_bytes()
    user, admin = {"Authorization": "Bearer k-submit"}, {"Authorization": "Bearer k-admin"}
    with TestClient(create_app(keyed)) as client:
        created = client.post(
            "/v1/uploads", headers=dict(TUS, **user, **{"Upload-Length": str(len(raw))})
        )
        url = created.headers["location"]
        star = {"Authorization": "Bearer k-star", **TUS}
        assert client.head(url, headers=star).status_code == 404  # not an admin
        patch = dict(TUS, **{"Content-Type": "application/offset+octet-stream"})
        first = client.patch(
            url, content=raw[:100], headers=dict(patch, **user, **{"Upload-Offset": "0"})
        )
        assert first.status_code == 204
        done = client.patch(
            url, content=raw[100:], headers=dict(patch, **admin, **{"Upload-Offset": "100"})
        )
        dataset_id = done.headers["tomoseg-dataset-id"]
        assert client.get(f"/v1/datasets/{dataset_id}", headers=user).status_code == 200


def test_registration_never_reaches_into_the_data_folder(settings: Settings) -> None:
    """A root that contains the data folder would let anyone register another owner's upload."""
    from service.main import create_app

    roots = settings.model_copy(update={"allowed_roots": [settings.data_dir.parent]})
    with TestClient(create_app(roots)) as client:
        (settings.data_dir / "datasets" / "ds_x").mkdir(parents=True)
        stored = write_dx(settings.data_dir / "datasets" / "ds_x" / "secret.h5")
        response = client.post("/v1/datasets", json={"path": str(stored)})
        assert response.status_code == 403 and "data folder" in response.json()["detail"]


def test_public_bind_without_keys_refuses_to_start(settings: Settings) -> None:
    from service.main import create_app

    with pytest.raises(ValueError, match="refusing to bind"):
        create_app(settings.model_copy(update={"host": "0.0.0.0"}))
    create_app(_keyed(settings).model_copy(update={"host": "0.0.0.0"}))  # with keys it starts


def test_active_job_limit_per_key_is_429(settings: Settings, tmp_path: Path) -> None:
    from service.main import create_app

    with TestClient(
        create_app(settings.model_copy(update={"max_active_jobs_per_key": 1}))
    ) as client:
        with open(write_dx(tmp_path / "a.h5"), "rb") as fh:
            ds = client.post("/v1/datasets", files={"file": ("a.h5", fh)}).json()
        body = {
            "dataset_id": ds["id"],
            "algorithm": "sleep",
            "params": {"iterations": 2, "seconds_per_iteration": 0.3},
        }
        first = client.post("/v1/jobs", json=body).json()
        second = client.post("/v1/jobs", json=body)
        assert (
            second.status_code == 429
            and second.headers["content-type"] == "application/problem+json"
        )
        wait_state(client, first["id"], ("succeeded",))


class _Receiver(BaseHTTPRequestHandler):
    received: list[tuple[dict[str, str], bytes]] = []
    failures_left = 1

    def do_POST(self) -> None:  # noqa: N802 - http.server's naming
        body = self.rfile.read(int(self.headers["content-length"]))
        if _Receiver.failures_left > 0:  # the first delivery fails: the sender must retry
            _Receiver.failures_left -= 1
            self.send_response(503)
        else:
            _Receiver.received.append(({k.lower(): v for k, v in self.headers.items()}, body))
            self.send_response(204)
        self.end_headers()

    def log_message(self, *_: Any) -> None:
        pass


def test_webhook_signed_and_retried(settings: Settings, tmp_path: Path) -> None:
    from service.main import create_app
    from workers.webhooks import verify

    secret = "whsec_" + base64.b64encode(b"0123456789abcdef0123456789abcdef").decode()
    server = HTTPServer(("127.0.0.1", 0), _Receiver)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_port}/hook"
    configured = settings.model_copy(update={"webhook_secret": secret, "webhook_backoff_s": 0.1})
    try:
        with TestClient(create_app(configured)) as client:
            with open(write_dx(tmp_path / "a.h5"), "rb") as fh:
                ds = client.post("/v1/datasets", files={"file": ("a.h5", fh)}).json()
            params = {"iterations": 1, "seconds_per_iteration": 0}
            job = submit_job(client, ds["id"], "sleep", params, webhook_url=url)
            wait_state(client, job["id"], ("succeeded",))
            import time

            deadline = time.monotonic() + 10
            while not _Receiver.received and time.monotonic() < deadline:
                time.sleep(0.05)
    finally:
        server.shutdown()
    headers, body = _Receiver.received[0]
    assert verify(secret, headers, body)
    assert not verify(secret, headers, body + b" ")
    assert (
        json.loads(body)["data"]["id"] == job["id"] and json.loads(body)["type"] == "job.succeeded"
    )


def test_a_tus_patch_while_another_writes_the_upload_is_423(
    client: TestClient, settings: Settings, tmp_path: Path
) -> None:
    """A retry racing its original must not interleave bytes: the second writer is refused
    and the upload stays resumable."""
    from service.routers.uploads import _exclusive
    from workers.storage import Storage

    raw = write_dx(tmp_path / "scan.h5").read_bytes()
    created = client.post("/v1/uploads", headers=dict(TUS, **{"Upload-Length": str(len(raw))}))
    url = created.headers["location"]
    upload_id = url.rstrip("/").rsplit("/", 1)[-1]
    patch = dict(TUS, **{"Content-Type": "application/offset+octet-stream", "Upload-Offset": "0"})
    with _exclusive(Storage(settings.data_dir), upload_id):  # the original, still writing
        racing = client.patch(url, content=raw, headers=patch)
        assert racing.status_code == 423 and "retry" in racing.json()["detail"]
        assert client.delete(url, headers=TUS).status_code == 423
    assert client.head(url, headers=TUS).headers["upload-offset"] == "0"
    done = client.patch(url, content=raw, headers=patch)
    assert done.status_code == 204 and done.headers["tomoseg-dataset-id"]


def test_tus_upload_interrupted_and_resumed(client: TestClient, tmp_path: Path) -> None:
    path = write_dx(tmp_path / "scan.h5", shape=(16, 1, 64))
    raw = path.read_bytes()
    options = client.options("/v1/uploads")
    assert (
        options.headers["tus-version"] == "1.0.0" and "creation" in options.headers["tus-extension"]
    )
    meta = "filename " + base64.b64encode(b"scan.h5").decode()
    created = client.post(
        "/v1/uploads",
        headers=dict(TUS, **{"Upload-Length": str(len(raw)), "Upload-Metadata": meta}),
    )
    assert created.status_code == 201
    url = created.headers["location"]
    half = len(raw) // 2
    patch = dict(TUS, **{"Content-Type": "application/offset+octet-stream"})
    first = client.patch(url, content=raw[:half], headers=dict(patch, **{"Upload-Offset": "0"}))
    assert first.status_code == 204 and first.headers["upload-offset"] == str(half)
    # The client "lost" the connection: it asks where to resume, a wrong offset is refused.
    assert client.head(url, headers=TUS).headers["upload-offset"] == str(half)
    assert (
        client.patch(
            url, content=raw[half:], headers=dict(patch, **{"Upload-Offset": "0"})
        ).status_code
        == 409
    )
    assert (
        client.patch(
            url, content=raw[half:], headers=dict(TUS, **{"Upload-Offset": str(half)})
        ).status_code
        == 415
    )
    last = client.patch(
        url, content=raw[half:], headers=dict(patch, **{"Upload-Offset": str(half)})
    )
    assert last.status_code == 204, last.text
    ds = client.get(f"/v1/datasets/{last.headers['tomoseg-dataset-id']}").json()
    import hashlib

    assert ds["sha256"] == hashlib.sha256(raw).hexdigest() and ds["shape"] == [16, 64]
    again = client.patch(url, content=b"x", headers=dict(patch, **{"Upload-Offset": str(len(raw))}))
    assert again.status_code == 409 and "already complete" in again.json()["detail"]
    assert client.post("/v1/uploads", headers={"Upload-Length": "10"}).status_code == 412


def test_tus_bad_final_file_is_422_and_not_stored(client: TestClient, settings: Settings) -> None:
    raw = b"definitely not hdf5" * 10
    url = client.post("/v1/uploads", headers=dict(TUS, **{"Upload-Length": str(len(raw))})).headers[
        "location"
    ]
    last = client.patch(
        url,
        content=raw,
        headers=dict(
            TUS, **{"Upload-Offset": "0", "Content-Type": "application/offset+octet-stream"}
        ),
    )
    assert last.status_code == 415
    assert last.headers["tus-resumable"] == "1.0.0"  # on error answers too (tus 1.0)
    assert client.get("/v1/datasets").json()["items"] == []
    assert list((settings.data_dir / "datasets").iterdir()) == []
    empty = client.post("/v1/uploads", headers=dict(TUS, **{"Upload-Length": "0"}))
    assert empty.status_code == 422 and "empty" in empty.json()["detail"]  # as multipart and raw
    bad_meta = client.post(
        "/v1/uploads",
        headers=dict(TUS, **{"Upload-Length": "10", "Upload-Metadata": "filename !!notbase64!!"}),
    )
    assert bad_meta.status_code == 400 and "not base64" in bad_meta.json()["detail"]
    assert bad_meta.headers["tus-resumable"] == "1.0.0"


def test_retention_prunes_expired_artifacts(
    client: TestClient, dataset: dict[str, Any], settings: Settings
) -> None:
    from datetime import timedelta

    from workers.storage import Storage
    from workers.store import JobRow, Store, utcnow
    from workers.supervisor import prune_expired

    job = submit_sleep(client, dataset["id"])
    done = wait_state(client, job["id"], ("succeeded",))
    assert done["expires"] is not None and done["artifacts"]
    store = Store(settings.store_url)
    assert prune_expired(store, Storage(settings.data_dir)) == 0
    with store.session() as s:
        row = s.get(JobRow, job["id"])
        assert row is not None
        row.expires = utcnow() - timedelta(seconds=1)
    assert prune_expired(store, Storage(settings.data_dir)) == 1
    after = client.get(f"/v1/jobs/{job['id']}").json()
    assert (
        after["state"] == "succeeded"
        and after["artifacts"] == []
        and "artifacts_pruned" in after["summary"]
    )


def test_slab_split_and_assembly(settings: Settings, tmp_path: Path) -> None:
    from service.main import create_app
    from workers.slabs import split_rows

    assert split_rows(10, 4) == [(0, 3), (3, 7), (7, 10)]
    with pytest.raises(ValueError):
        split_rows(0, 4)
    with TestClient(
        create_app(settings.model_copy(update={"slab_rows": 3, "local_workers": 2}))
    ) as client:
        with open(write_dx(tmp_path / "vol.h5", shape=(6, 8, 12)), "rb") as fh:
            ds = client.post("/v1/datasets", files={"file": ("vol.h5", fh)}).json()
        assert ds["geometry"]["type"] == "parallel3d"
        job = client.post(
            "/v1/jobs",
            json={
                "dataset_id": ds["id"],
                "algorithm": "sleep",
                "params": {"iterations": 1, "seconds_per_iteration": 0},
            },
        ).json()
        assert job["slabs"] == 3
        done = wait_state(client, job["id"], ("succeeded", "failed"), timeout=60)
        assert done["state"] == "succeeded", done
        assert done["progress"]["iterations"] == 3 and done["progress"]["iteration"] == 3
        names = sorted(a["name"] for a in done["artifacts"])
        assert names == ["slab00000_run.json", "slab00003_run.json", "slab00005_run.json"]
        rows = [client.get(f"/v1/jobs/{job['id']}/artifacts/{n}").json()["rows"] for n in names]
        assert rows == [[0, 3], [3, 5], [5, 8]]
        assert len(client.get("/v1/jobs").json()["items"]) == 1  # slab children are not listed


def test_slab_assembly_stacks_volumes(settings: Settings) -> None:
    from workers.slabs import assemble
    from workers.storage import Storage
    from workers.store import JobRow

    storage = Storage(settings.data_dir)
    children = []
    for i, (lo, hi) in enumerate([(0, 2), (2, 5)]):
        folder = storage.job_dir("job_p") / ".slabs" / f"slab_{i}"
        folder.mkdir(parents=True)
        with h5py.File(folder / "volume.h5", "w") as fh:
            dset = fh.create_dataset("volume", data=np.full((hi - lo, 4, 4), float(i), np.float32))
            dset.attrs["algorithm"] = "fbp"
        children.append(JobRow(id=f"slab_{i}", rows_lo=lo, rows_hi=hi))
    summary = assemble(storage, "job_p", children[::-1])
    assert summary["shape"] == [5, 4, 4]
    with h5py.File(storage.job_dir("job_p") / "volume.h5") as fh:
        vol = fh["volume"][()]
        assert fh["volume"].attrs["algorithm"] == "fbp"
    assert vol[:2].max() == 0 and vol[2:].min() == 1
    assert not (storage.job_dir("job_p") / ".slabs").exists()


def test_a_job_summary_keeps_no_nan_for_the_api() -> None:
    """A NaN in a pipeline's summary would make every later GET of the job a 500."""
    from workers.tasks import _json_safe

    summary = _json_safe({"final_relative_residual": float("nan"), "x": [float("inf"), 1.5]})
    assert summary == {"final_relative_residual": None, "x": [None, 1.5]}


def test_reference_ids_resolve_to_artifacts(
    client: TestClient, dataset: dict[str, Any], settings: Settings
) -> None:
    from service.auth import Principal
    from service.errors import Problem
    from service.jobs_service import _check_references
    from workers.storage import Storage
    from workers.store import Store
    from workers.tasks import _resolver

    job = submit_sleep(client, dataset["id"])
    wait_state(client, job["id"], ("succeeded",))
    store, storage = Store(settings.store_url), Storage(settings.data_dir)
    resolve = _resolver(store, storage)
    assert resolve(f"{job['id']}/run.json") == storage.job_dir(job["id"]) / "run.json"
    with pytest.raises(ValueError, match="calibration.json"):
        resolve(job["id"])  # default artifact of a reference: calibration.json
    with pytest.raises(ValueError, match="not a succeeded job"):
        resolve("job_unknown")
    me = Principal("local", frozenset({"read", "submit"}))
    for bad, why in (
        ("job_unknown", "no job"),
        (job["id"], "no artifact 'calibration.json'"),  # a job that wrote no calibration
        (f"{job['id']}/run.json", "names a calibration.json artifact, not 'run.json'"),
        (f"{job['id']}/../../datasets", "names a calibration.json artifact"),
        ("/etc/passwd", "takes a job id"),
    ):
        with pytest.raises(Problem) as err:
            _check_references({"calibration": bad}, me, store, storage)
        assert err.value.status == 422 and why in err.value.detail
        assert err.value.extra["errors"][0]["field"] == "params.calibration"
    with pytest.raises(Problem):
        _check_references(
            {"calibration": f"{job['id']}/run.json"},
            Principal("other", frozenset({"read"})),
            store,
            storage,
        )


def test_cancel_slab_parent_with_no_running_slab_ends_cancelled(settings: Settings) -> None:
    from workers.store import JobRow, Store, new_id

    store = Store(settings.store_url)
    parent = JobRow(
        id=new_id("job"),
        algorithm="sleep",
        algorithm_version="1",
        params={},
        progress={},
        slabs_total=2,
    )
    store.add_job(parent)
    store.set_parent_running(parent.id)
    children = [
        JobRow(
            id=new_id("slab"),
            algorithm="sleep",
            algorithm_version="1",
            params={},
            progress={},
            parent_id=parent.id,
            rows_lo=lo,
            rows_hi=lo + 1,
        )
        for lo in (0, 1)
    ]
    for child in children:
        store.add_job(child)
    store.finish(children[0].id, "succeeded")
    store.request_cancel(parent.id)
    assert store.get_job(parent.id).state == "cancelled"  # type: ignore[union-attr]
    assert store.get_job(children[1].id).state == "cancelled"  # type: ignore[union-attr]


def test_duplicate_delivery_on_the_last_attempt_leaves_the_healthy_run_alone(
    settings: Settings,
) -> None:
    """A second copy of the message while the final attempt runs is 'leased', not 'exhausted'."""
    from workers.store import JobRow, Store, new_id

    store = Store(settings.store_url)
    job = JobRow(id=new_id("job"), algorithm="sleep", algorithm_version="1", params={}, progress={})
    store.add_job(job)
    for _ in range(3):  # two workers died; the third attempt is running now
        store.requeue(job.id, "worker lost", only_expired=False)
        assert store.claim(job.id, "w:1:1", lease_seconds=60, max_attempts=3) == "claimed"
    assert store.claim(job.id, "w:2:1", lease_seconds=60, max_attempts=3) == "leased"
    row = store.get_job(job.id)
    assert row is not None and row.state == "running" and row.lease_owner == "w:1:1"
    # Once that run's lease lapses too, the job has used its attempts.
    store.requeue(job.id, "worker lost", only_expired=False)
    assert store.claim(job.id, "w:2:1", lease_seconds=60, max_attempts=3) == "exhausted"


def test_server_file_parameters_stay_inside_the_allowed_roots(settings: Settings) -> None:
    """spectral's ``library`` names a server file: only under TOMOSEG_ALLOWED_ROOTS, and the
    answer outside them does not depend on whether the file exists (no probing)."""
    from service.errors import Problem
    from service.jobs_service import _check_server_paths

    root = settings.allowed_roots[0]
    root.mkdir(parents=True, exist_ok=True)
    inside = root / "library.json"
    inside.write_text('{"materials": []}')
    _check_server_paths({"library": str(inside)}, settings)
    answers = []
    for outside in ("/etc/passwd", "/nonexistent/x.json", "/root", f"{root}/../escape.json"):
        with pytest.raises(Problem) as err:
            _check_server_paths({"library": outside}, settings)
        assert err.value.status == 422
        assert err.value.extra["errors"][0]["field"] == "params.library"
        answers.append(err.value.detail.replace(outside, "PATH"))
    assert len(set(answers)) == 1 and "outside the allowed roots" in answers[0]
    closed = settings.model_copy(update={"allowed_roots": []})
    with pytest.raises(Problem, match="reading server files is disabled"):
        _check_server_paths({"library": str(inside)}, closed)


def test_abandoned_upload_folders_are_pruned(
    client: TestClient, dataset: dict[str, Any], settings: Settings
) -> None:
    """A server killed mid-upload leaves datasets/<id>/.upload.part with no record."""
    import os
    import time

    from workers.storage import Storage
    from workers.store import Store
    from workers.supervisor import prune_orphan_uploads

    storage, store = Storage(settings.data_dir), Store(settings.store_url)
    orphan = storage.dataset_dir("ds_orphan")
    orphan.mkdir(parents=True)
    (orphan / ".upload.part").write_bytes(b"\x89HDF half")
    fresh = storage.dataset_dir("ds_uploading")  # an upload still streaming: left alone
    fresh.mkdir(parents=True)
    (fresh / ".upload.part").write_bytes(b"\x89HDF")
    old = time.time() - 7200
    os.utime(orphan / ".upload.part", (old, old))
    os.utime(orphan, (old, old))
    assert prune_orphan_uploads(store, storage, older_than_s=3600) == 1
    assert not orphan.exists() and fresh.exists()
    # a stored dataset is never touched, however old
    kept = storage.dataset_dir(dataset["id"])
    for path in [kept, *kept.iterdir()]:
        os.utime(path, (old, old))
    assert prune_orphan_uploads(store, storage, older_than_s=3600) == 0 and kept.exists()


def test_stale_tus_uploads_are_pruned(settings: Settings) -> None:
    import os
    import time

    from workers.storage import Storage
    from workers.supervisor import prune_stale_tus_uploads

    storage = Storage(settings.data_dir)
    for name, age in (("up_old", 8 * 86400), ("up_new", 60)):
        data = storage.upload_path(name)
        data.write_bytes(b"partial")
        data.with_suffix(".json").write_text("{}")
        for path in (data, data.with_suffix(".json")):
            os.utime(path, (time.time() - age, time.time() - age))
    assert prune_stale_tus_uploads(storage, older_than_s=7 * 86400) == 1
    assert not storage.upload_path("up_old").exists()
    assert storage.upload_path("up_new").exists()
