"""Bad input: exact status codes, problem+json bodies, and nothing left stored."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from fastapi.testclient import TestClient
from svc_helpers import (
    assert_nothing_stored,
    assert_problem,
    geometry_2d,
    submit_job,
    upload,
    wait_state,
    write_dx,
)

from workers.settings import Settings


def test_truncated_hdf5_is_422(client: TestClient, settings: Settings, tmp_path: Path) -> None:
    path = write_dx(tmp_path / "t.h5", shape=(32, 1, 64))
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    assert_problem(upload(client, path), 422, "truncated")
    assert_nothing_stored(client, settings)


def test_non_hdf5_file_is_415(client: TestClient, settings: Settings, tmp_path: Path) -> None:
    path = tmp_path / "notes.h5"
    path.write_text("this is not a scan\n" * 10)
    assert_problem(upload(client, path), 415, "not an HDF5")
    assert_nothing_stored(client, settings)


def test_wrong_content_type_is_415(client: TestClient, settings: Settings) -> None:
    response = client.post("/v1/datasets", content=b"hello", headers={"content-type": "text/plain"})
    assert_problem(response, 415, "text/plain")
    assert_nothing_stored(client, settings)


def test_geometry_disagreeing_with_data_is_422(
    client: TestClient, settings: Settings, tmp_path: Path
) -> None:
    path = write_dx(tmp_path / "g.h5", shape=(8, 1, 16))
    body = assert_problem(
        upload(client, path, geometry=geometry_2d(angles=9, det=16)), 422, "disagrees"
    )
    assert "(9, 16)" in body["detail"] and "(8, 1, 16)" in body["detail"]
    assert_nothing_stored(client, settings)


def test_invalid_geometry_json_names_the_field(
    client: TestClient, settings: Settings, tmp_path: Path
) -> None:
    path = write_dx(tmp_path / "g.h5")
    bad = dict(geometry_2d(), detector={"count": -3})
    assert_problem(upload(client, path, geometry=bad), 422, "geometry.detector")
    assert_nothing_stored(client, settings)


def test_nan_data_is_422(client: TestClient, settings: Settings, tmp_path: Path) -> None:
    path = tmp_path / "nan.h5"
    data = np.ones((8, 1, 16), np.float32)
    data[3, 0, 5] = np.nan
    with h5py.File(path, "w") as fh:
        fh["exchange/data"] = data
    assert_problem(upload(client, path), 422, "NaN")
    assert_nothing_stored(client, settings)


def test_absurd_dimensions_are_422(client: TestClient, settings: Settings, tmp_path: Path) -> None:
    path = tmp_path / "huge.h5"
    with h5py.File(path, "w") as fh:  # declared, never written: a tiny file claiming 10^15 voxels
        fh.create_dataset(
            "exchange/data", shape=(100_000, 100_000, 100_000), dtype="f4", chunks=(1, 64, 64)
        )
    assert path.stat().st_size < 1_000_000
    assert_problem(upload(client, path), 422, "exceeds the limits")
    assert_nothing_stored(client, settings)


def test_oversize_upload_is_413(client: TestClient, settings: Settings, tmp_path: Path) -> None:
    path = tmp_path / "big.npy"
    np.save(path, np.zeros(settings.max_upload_bytes // 4 + 1000, np.float32))
    assert_problem(upload(client, path, "application/octet-stream"), 413, "limit")
    assert_nothing_stored(client, settings)


def test_oversize_raw_stream_without_length_is_413(client: TestClient, settings: Settings) -> None:
    def chunks():  # chunked transfer: no Content-Length, so the limit must hold while streaming
        for _ in range(settings.max_upload_bytes // 65536 + 2):
            yield b"\0" * 65536

    response = client.post(
        "/v1/datasets", content=chunks(), headers={"content-type": "application/octet-stream"}
    )
    assert_problem(response, 413)
    assert_nothing_stored(client, settings)


def test_unknown_algorithm_is_422(client: TestClient, dataset: dict[str, Any]) -> None:
    response = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "algorithm": "nope"})
    body = assert_problem(response, 422, "unknown algorithm")
    assert body["errors"][0]["field"] == "algorithm"
    assert client.get("/v1/jobs").json()["items"] == []


def test_unknown_parameter_is_422_naming_it(client: TestClient, dataset: dict[str, Any]) -> None:
    response = client.post(
        "/v1/jobs",
        json={"dataset_id": dataset["id"], "algorithm": "sleep", "params": {"bogus_knob": 1}},
    )
    body = assert_problem(response, 422)
    assert body["errors"][0]["field"] == "params.bogus_knob"
    assert client.get("/v1/jobs").json()["items"] == []


def test_out_of_range_parameter_is_422(client: TestClient, dataset: dict[str, Any]) -> None:
    response = client.post(
        "/v1/jobs",
        json={"dataset_id": dataset["id"], "algorithm": "sleep", "params": {"iterations": 0}},
    )
    body = assert_problem(response, 422)
    assert body["errors"][0]["field"] == "params.iterations"
    assert client.get("/v1/jobs").json()["items"] == []


def test_job_echoes_parameters_under_their_public_names(
    client: TestClient, dataset: dict[str, Any]
) -> None:
    submitted = submit_job(client, dataset["id"], "tv", {"lambda": 0.05, "iterations": 2})
    job = wait_state(client, submitted["id"], ("succeeded", "failed"), timeout=120.0)
    assert job["state"] == "succeeded", job.get("error")  # the worker re-validates by alias
    assert job["params"]["lambda"] == 0.05 and "lam" not in job["params"]
    assert job["params"]["iterations"] == 2


def test_iteration_limit_of_the_deployment(tmp_path: Path, settings: Settings) -> None:
    from service.main import create_app

    limited = settings.model_copy(update={"max_iterations": 5})
    with TestClient(create_app(limited)) as client:
        path = write_dx(tmp_path / "a.h5")
        ds = upload(client, path).json()
        response = client.post(
            "/v1/jobs",
            json={"dataset_id": ds["id"], "algorithm": "sleep", "params": {"iterations": 6}},
        )
        assert_problem(response, 422, "params.iterations")


def test_unknown_dataset_is_422(client: TestClient) -> None:
    response = client.post("/v1/jobs", json={"dataset_id": "ds_missing", "algorithm": "sleep"})
    body = assert_problem(response, 422)
    assert body["errors"][0]["field"] == "dataset_id"


def test_registration_path_traversal_is_403(
    client: TestClient, settings: Settings, tmp_path: Path
) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    secret = write_dx(tmp_path / "outside.h5")
    response = client.post("/v1/datasets", json={"path": f"{shared}/../outside.h5"})
    assert_problem(response, 403, "outside the allowed roots")
    assert secret.exists()
    assert_nothing_stored(client, settings)


def test_registration_symlink_escape_is_403(
    client: TestClient, settings: Settings, tmp_path: Path
) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    write_dx(tmp_path / "outside.h5")
    os.symlink(tmp_path / "outside.h5", shared / "link.h5")
    assert_problem(client.post("/v1/datasets", json={"path": str(shared / "link.h5")}), 403)
    assert_nothing_stored(client, settings)


def test_registration_inside_root_works_and_delete_keeps_file(
    client: TestClient, tmp_path: Path
) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    path = write_dx(shared / "scan.h5")
    response = client.post("/v1/datasets", json={"path": str(path)})
    assert response.status_code == 201, response.text
    ds = response.json()
    assert ds["registered"] and ds["shape"] == [8, 16]
    import hashlib

    assert ds["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert client.delete(f"/v1/datasets/{ds['id']}").status_code == 204
    assert path.exists()


@pytest.mark.parametrize("resource", ["/v1/jobs", "/v1/datasets"])
@pytest.mark.parametrize("token", ["garbage", "eyJ4IjogMX0", "!!!"])
def test_bad_page_token_is_400(client: TestClient, resource: str, token: str) -> None:
    body = assert_problem(client.get(resource, params={"page_token": token}), 400)
    assert body["errors"][0]["field"] == "page_token"


def test_datasets_listing_pages_through_every_dataset_once(
    client: TestClient, tmp_path: Path
) -> None:
    made = {upload(client, write_dx(tmp_path / f"scan{i}.h5")).json()["id"] for i in range(5)}
    seen: list[str] = []
    token: str | None = None
    while True:
        params: dict[str, Any] = {"page_size": 2}
        if token:
            params["page_token"] = token
        page = client.get("/v1/datasets", params=params).json()
        assert len(page["items"]) <= 2
        seen += [d["id"] for d in page["items"]]
        token = page["next_page_token"]
        if token is None:
            break
    assert len(seen) == len(set(seen)) and made <= set(seen)
    assert_problem(client.get("/v1/datasets", params={"page_size": 0}), 422, "page_size")


def test_bad_state_filter_is_422(client: TestClient) -> None:
    assert_problem(client.get("/v1/jobs", params={"state": "sleeping"}), 422, "state")
    both = {"state": ["succeeded", "sleeping"]}
    assert_problem(client.get("/v1/jobs", params=both), 422, "state")


def test_state_filter_takes_several_states(client: TestClient, dataset: dict[str, Any]) -> None:
    done = submit_job(client, dataset["id"], "sleep", {"iterations": 1})
    wait_state(client, done["id"], ("succeeded",))
    failed = submit_job(client, dataset["id"], "fail", {})
    wait_state(client, failed["id"], ("failed",))

    def ids(states: list[str]) -> set[str]:
        items = client.get("/v1/jobs", params={"state": states}).json()["items"]
        return {job["id"] for job in items}

    assert ids(["succeeded"]) == {done["id"]}
    assert ids(["succeeded", "failed"]) == {done["id"], failed["id"]}
    page = client.get("/v1/jobs", params={"state": ["failed", "succeeded"], "page_size": 1})
    token = page.json()["next_page_token"]
    rest = client.get(
        "/v1/jobs", params={"state": ["succeeded", "failed"], "page_size": 1, "page_token": token}
    )
    assert rest.status_code == 200  # the same filter, in any order, continues the listing
    assert_problem(client.get("/v1/jobs", params={"state": "failed", "page_token": token}), 400)


def test_unknown_job_is_404_problem(client: TestClient) -> None:
    assert_problem(client.get("/v1/jobs/job_nothere"), 404)
    assert_problem(client.get("/v1/nothing"), 404)


def test_multipart_and_raw_uploads_record_the_file_sha256(
    client: TestClient, tmp_path: Path
) -> None:
    import hashlib

    path = write_dx(tmp_path / "big.h5", shape=(40, 1, 8192))  # ~1.3 MB: several coalesced blocks
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    multipart = upload(client, path)
    assert multipart.status_code == 201 and multipart.json()["sha256"] == digest
    raw = client.post(
        "/v1/datasets",
        content=path.read_bytes(),
        headers={"content-type": "application/x-hdf5", "x-filename": "../../evil name.h5"},
    )
    assert raw.status_code == 201, raw.text
    assert raw.json()["sha256"] == digest and raw.json()["size"] == path.stat().st_size
    assert raw.json()["filename"] == "evil_name.h5"  # no folders, portable characters only


def test_malformed_multipart_is_400(client: TestClient, settings: Settings) -> None:
    boundary = "a222103b9b30b1f9e8be6882ecedb1d2"
    body = f"--{boundary}\r\n[]--{boundary}--\r\n".encode()
    response = client.post(
        "/v1/datasets",
        content=body,
        headers={"content-type": f"multipart/form-data; boundary={boundary}"},
    )
    assert_problem(response, 400, "malformed multipart")
    assert_nothing_stored(client, settings)


def test_multipart_cut_off_before_its_closing_boundary_is_400(
    client: TestClient, settings: Settings, tmp_path: Path
) -> None:
    boundary = "b1c2d3e4f5"
    data = write_dx(tmp_path / "cut.h5").read_bytes()
    head = (
        f'--{boundary}\r\ncontent-disposition: form-data; name="file"; filename="cut.h5"\r\n'
        "content-type: application/x-hdf5\r\n\r\n"
    ).encode()
    whole = head + data + f"\r\n--{boundary}--\r\n".encode()
    headers = {"content-type": f"multipart/form-data; boundary={boundary}"}
    # The same bytes with the tail lost: a dataset must not be stored from them.
    response = client.post("/v1/datasets", content=head + data[: len(data) // 2], headers=headers)
    assert_problem(response, 400, "closing boundary")
    assert_nothing_stored(client, settings)
    assert client.post("/v1/datasets", content=whole, headers=headers).status_code == 201


@pytest.mark.parametrize(
    ("second_field", "data", "needle", "field"),
    [
        # two files: which one was meant is unknowable
        ("file", {}, "given more than once", "file"),
        # an unknown field is refused before it is read (extra parts grew memory)
        (None, {"extra0": "x" * 1000}, "unknown form field 'extra0'", "extra0"),
    ],
)
def test_bad_multipart_forms_are_422_and_nothing_stored(
    client: TestClient,
    settings: Settings,
    tmp_path: Path,
    second_field: str | None,
    data: dict[str, str],
    needle: str,
    field: str,
) -> None:
    first, second = write_dx(tmp_path / "a.h5"), write_dx(tmp_path / "b.h5", seed=1)
    with open(first, "rb") as fa, open(second, "rb") as fb:
        files = [("file", ("a.h5", fa))]
        if second_field:
            files.append((second_field, ("b.h5", fb)))
        response = client.post("/v1/datasets", files=files, data=data)
    body = assert_problem(response, 422, needle)
    assert body["errors"][0]["field"] == field
    assert_nothing_stored(client, settings)


def test_registration_outside_the_roots_is_403_whether_or_not_it_exists(
    client: TestClient, tmp_path: Path
) -> None:
    (tmp_path / "shared").mkdir()
    existing = write_dx(tmp_path / "outside.h5")
    for path in (existing, tmp_path / "no_such_file.h5"):
        assert_problem(client.post("/v1/datasets", json={"path": str(path)}), 403, "outside")
    missing_inside = tmp_path / "shared" / "no_such_file.h5"
    assert_problem(client.post("/v1/datasets", json={"path": str(missing_inside)}), 404)


@pytest.mark.parametrize(
    "layout", ["subentry_definition", "nx_class_nxtomo", "definition_attribute", "nan_ignored"]
)
def test_nxtomo_entries_the_reader_accepts_upload(
    client: TestClient, tmp_path: Path, layout: str
) -> None:
    """Every NXtomo layout that load_dataset reads is accepted by the upload check too."""
    path = tmp_path / f"{layout}.h5"
    frames = np.concatenate(
        [np.zeros((1, 1, 16)), np.full((1, 1, 16), 1000.0), np.full((8, 1, 16), 500.0)]
    ).astype(np.float32)
    with h5py.File(path, "w") as fh:
        entry = fh.create_group("entry")
        entry.attrs["NX_class"] = "NXentry"
        tomo = entry.create_group("tomo")
        keys = [2, 1] + [0] * 8
        angles = [0.0, 0.0, *(np.arange(8) * 22.5)]
        if layout == "subentry_definition":
            tomo.attrs["NX_class"] = "NXsubentry"
            tomo["definition"] = "NXtomo"
        elif layout == "definition_attribute":
            tomo.attrs["definition"] = "NXtomo"
        else:
            tomo.attrs["NX_class"] = "NXtomo"
        if layout == "nan_ignored":  # invalid (3) and alignment (-1) frames are never read
            frames = np.concatenate([frames, np.full((2, 1, 16), np.nan, np.float32)])
            keys, angles = [*keys, 3, -1], [*angles, np.nan, 0.0]
        tomo["data/data"] = frames
        tomo["sample/rotation_angle"] = np.asarray(angles)
        tomo["instrument/detector/image_key"] = np.array(keys)
    response = upload(client, path)
    assert response.status_code == 201, response.text
    assert response.json()["shape"] == [8, 16]


def test_data_the_algorithm_cannot_use_is_422_at_submission(
    client: TestClient, dataset: dict[str, Any]
) -> None:
    response = client.post(
        "/v1/jobs", json={"dataset_id": dataset["id"], "algorithm": "shape3d", "params": {}}
    )
    body = assert_problem(response, 422, "accepts parallel3d, cone3d geometries, not parallel2d")
    assert body["errors"][0]["field"] == "dataset_id"
    assert client.get("/v1/jobs").json()["items"] == []


def test_geometry_override_the_algorithm_cannot_use_names_geometry(
    client: TestClient, tmp_path: Path
) -> None:
    path = write_dx(tmp_path / "vol.h5", shape=(8, 4, 16))
    geometry = geometry_2d() | {"type": "parallel3d", "detector": {"rows": 4, "cols": 16}}
    ds = upload(client, path, geometry=geometry)
    assert ds.status_code == 201, ds.text
    dalm = {"dataset_id": ds.json()["id"], "algorithm": "dalm", "params": {}}
    assert_problem(client.post("/v1/jobs", json=dalm), 422, "accepts parallel2d, fan2d")
    catalogue = {a["name"]: a for a in client.get("/v1/algorithms").json()["items"]}
    assert catalogue["dalm"]["geometry_types"] == ["parallel2d", "fan2d"]
    assert catalogue["fbp"]["geometry_types"] == ["parallel2d", "fan2d", "parallel3d", "cone3d"]


def test_malformed_json_bodies_are_400(client: TestClient) -> None:
    for url in ("/v1/jobs", "/v1/datasets"):
        response = client.post(url, content=b"{", headers={"content-type": "application/json"})
        assert_problem(response, 400, "not valid JSON")


def test_registration_without_path_names_path(client: TestClient) -> None:
    body = assert_problem(client.post("/v1/datasets", json={}), 422)
    assert body["errors"][0]["field"] == "path"


def test_overlong_idempotency_key_is_400(client: TestClient, dataset: dict[str, Any]) -> None:
    response = client.post(
        "/v1/jobs",
        json={"dataset_id": dataset["id"], "algorithm": "sleep", "params": {}},
        headers={"Idempotency-Key": "k" * 201},
    )
    body = assert_problem(response, 400)
    assert body["errors"][0]["field"] == "idempotency-key"


def test_whole_geometry_error_names_geometry(client: TestClient, tmp_path: Path) -> None:
    fan = geometry_2d() | {"type": "fan2d"}  # no source/detector distances
    body = assert_problem(upload(client, write_dx(tmp_path / "f.h5"), geometry=fan), 422)
    assert {e["field"] for e in body["errors"]} <= {"geometry"} | {
        f"geometry.{k}" for k in ("source_origin", "origin_detector", "distances")
    }, body["errors"]
    assert all(not e["field"].endswith(".body") for e in body["errors"])


@pytest.mark.parametrize(
    ("params", "field", "needle"),
    [
        ({"iterations": True}, "params.iterations", "not true"),
        ({"iterations": "5"}, "params.iterations", "not the string '5'"),
        ({"lambda": "0.5"}, "params.lambda", "not the string"),
        ({"iterations": 5, "tol": float("nan")}, "params.tol", "finite"),
    ],
)
def test_parameters_are_not_coerced_from_bools_or_strings(
    client: TestClient, dataset: dict[str, Any], params: dict[str, Any], field: str, needle: str
) -> None:
    response = client.post(
        "/v1/jobs",
        content=json.dumps({"dataset_id": dataset["id"], "algorithm": "tv", "params": params}),
        headers={"content-type": "application/json"},
    )
    body = assert_problem(response, 422, needle)
    assert body["errors"][0]["field"] == field


def test_client_gone_mid_upload_is_an_ordinary_400(tmp_path: Path) -> None:
    """Not an unhandled error with a traceback in the log; the partial file is not kept."""
    import asyncio

    from starlette.requests import ClientDisconnect

    from service.errors import Problem
    from service.uploads import receive_raw

    class GoneClient:
        headers: dict[str, str] = {}

        async def stream(self) -> Any:
            yield b"\x89HDF\r\n\x1a\n"
            raise ClientDisconnect()

    with pytest.raises(Problem) as caught:
        asyncio.run(receive_raw(GoneClient(), tmp_path / "part", 1000))  # type: ignore[arg-type]
    assert caught.value.status == 400 and "disconnected" in caught.value.detail


def test_stored_name_follows_the_content(client: TestClient, tmp_path: Path) -> None:
    """A .npy sent as x.h5 (or HDF5 sent as x.npy) is stored under the suffix its readers need."""
    npy = tmp_path / "sino.npy"
    np.save(npy, np.random.default_rng(2).random((8, 16), dtype=np.float32))
    renamed = tmp_path / "sino.h5"
    renamed.write_bytes(npy.read_bytes())
    response = upload(client, renamed, geometry=geometry_2d())
    assert response.status_code == 201, response.text
    assert response.json()["filename"] == "sino.npy" and response.json()["shape"] == [8, 16]
    hdf5_as_npy = tmp_path / "scan.npy"
    hdf5_as_npy.write_bytes(write_dx(tmp_path / "scan.h5").read_bytes())
    response = upload(client, hdf5_as_npy)
    assert response.status_code == 201, response.text
    assert response.json()["filename"] == "scan.h5"


@pytest.mark.parametrize(
    "url",
    [
        "http://169.254.169.254/latest/meta-data",
        "http://[fe80::1]/hook",
        "http://0.0.0.0/x",
        "http://[::ffff:169.254.169.254]/",  # IPv4-mapped IPv6 spelling of the same host
    ],
)
def test_webhook_to_link_local_or_unspecified_addresses_is_422(
    client: TestClient, dataset: dict[str, Any], url: str
) -> None:
    body = {"dataset_id": dataset["id"], "algorithm": "sleep", "params": {}, "webhook_url": url}
    problem = assert_problem(client.post("/v1/jobs", json=body), 422, "link-local")
    assert problem["errors"][0]["field"] == "webhook_url"


def test_webhook_targets_on_loopback_and_private_networks_stay_allowed() -> None:
    from workers.webhooks import forbidden_target

    for url in ("http://127.0.0.1:9000/hook", "http://10.1.2.3/hook", "https://[::1]/hook"):
        assert forbidden_target(url) is None, url


@pytest.mark.parametrize(
    ("algorithm", "params", "field"),
    [
        ("dalm", {"tv_weights": [True, 0.1]}, "params.tv_weights"),
        ("dalm", {"tv_weights": ["0.1"]}, "params.tv_weights"),
        ("sirt", {"nonneg": "yes"}, "params.nonneg"),
        ("sirt", {"nonneg": 1}, "params.nonneg"),
    ],
)
def test_list_items_and_booleans_are_not_coerced_either(
    client: TestClient, dataset: dict[str, Any], algorithm: str, params: dict, field: str
) -> None:
    body = {"dataset_id": dataset["id"], "algorithm": algorithm, "params": params}
    problem = assert_problem(client.post("/v1/jobs", json=body), 422)
    assert problem["errors"][0]["field"] == field


def test_npy_upload_without_geometry_says_where_the_geometry_goes(
    client: TestClient, settings: Settings, tmp_path: Path
) -> None:
    npy = tmp_path / "sino.npy"
    np.save(npy, np.zeros((8, 16), dtype=np.float32))
    assert_problem(upload(client, npy), 422, "the multipart field 'geometry'")
    assert_nothing_stored(client, settings)


def _stub_referring_to(path: Path, target: Path, kind: str) -> Path:
    """A small Data Exchange file whose /exchange/data lives in ``target`` (link or VDS)."""
    with h5py.File(target, "r") as src:
        shape, dtype = src["exchange/data"].shape, src["exchange/data"].dtype
        theta = src["exchange/theta"][()]
    with h5py.File(path, "w") as fh:
        fh["exchange/theta"] = theta
        if kind == "link":
            fh["exchange/data"] = h5py.ExternalLink(str(target), "/exchange/data")
        else:
            layout = h5py.VirtualLayout(shape=shape, dtype=dtype)
            layout[...] = h5py.VirtualSource(str(target), "exchange/data", shape=shape)
            fh.create_virtual_dataset("exchange/data", layout)
    return path


@pytest.mark.parametrize("kind", ["link", "vds"])
def test_hdf5_references_to_other_files_cannot_read_outside_what_a_client_may(
    client: TestClient, settings: Settings, tmp_path: Path, kind: str
) -> None:
    """A 4 KB upload with an external link (or a virtual dataset) to a server file would make
    the worker reconstruct that file: refused; a registration may refer only inside the roots."""
    secret = write_dx(tmp_path / "secret.h5")
    stub = _stub_referring_to(tmp_path / "stub.h5", secret, kind)
    body = assert_problem(upload(client, stub), 422, "another file")
    assert "secret.h5" in body["detail"] and str(tmp_path) not in body["detail"]
    assert_nothing_stored(client, settings)
    shared = tmp_path / "shared"
    shared.mkdir()
    outside = _stub_referring_to(shared / "outside.h5", secret, kind)
    assert_problem(client.post("/v1/datasets", json={"path": str(outside)}), 403, "allowed roots")
    inside_target = write_dx(shared / "frames.h5")
    inside = _stub_referring_to(shared / "inside.h5", inside_target, kind)
    response = client.post("/v1/datasets", json={"path": str(inside)})
    assert response.status_code == 201, response.text
    # its target repointed after registration (the stub itself untouched): the worker checks
    # the references again at job time
    os.replace(inside_target, shared / "kept.h5")
    os.symlink(secret, inside_target)
    job = submit_job(client, response.json()["id"], "fbp")
    final = wait_state(client, job["id"], ("succeeded", "failed"))
    assert final["state"] == "failed" and "outside the allowed roots" in final["error"]["message"]


def test_upload_answers_with_warnings_for_likely_mistakes(
    client: TestClient, tmp_path: Path
) -> None:
    """Valid but probably wrong input (theta in radians without units) is stored and named."""
    path = write_dx(tmp_path / "rad.h5", shape=(12, 1, 16), theta=False)
    with h5py.File(path, "a") as fh:
        fh["exchange/theta"] = np.linspace(0, np.pi, 12, endpoint=False)
    response = upload(client, path)
    assert response.status_code == 201, response.text
    (note,) = response.json()["warnings"]
    assert "units attribute to 'rad'" in note
    dataset_id = response.json()["id"]
    assert client.get(f"/v1/datasets/{dataset_id}").json()["warnings"] == [note]
    # jobs run on the geometry stored at upload, which hides the cause: the note is carried over
    job = wait_state(client, submit_job(client, dataset_id, "fbp")["id"], ("succeeded", "failed"))
    assert job["state"] == "succeeded" and job["summary"]["warnings"] == [note]
    # a job that brings its own geometry has settled the angles: nothing to carry over
    body = {"dataset_id": dataset_id, "algorithm": "fbp", "geometry": geometry_2d(12, 16)}
    own = wait_state(client, client.post("/v1/jobs", json=body).json()["id"], ("succeeded",))
    assert own["summary"]["warnings"] == []
    clean = upload(client, write_dx(tmp_path / "deg.h5", shape=(12, 1, 16)))
    assert clean.status_code == 201 and clean.json()["warnings"] == []


def test_impossible_geometry_is_refused_at_upload_and_at_submission(
    client: TestClient, tmp_path: Path
) -> None:
    path = write_dx(tmp_path / "g.h5")
    off = geometry_2d() | {"center_offset": 70}
    with open(path, "rb") as fh:
        response = client.post(
            "/v1/datasets", files={"file": ("g.h5", fh)}, data={"geometry": json.dumps(off)}
        )
    assert_problem(response, 422, "outside the 16-pixel detector")
    dataset_id = upload(client, path).json()["id"]
    job = client.post(
        "/v1/jobs",
        json={"dataset_id": dataset_id, "algorithm": "fbp", "params": {}, "geometry": off},
    )
    assert_problem(job, 422, "outside the 16-pixel detector")


def test_json_bodies_are_bounded_before_anything_reads_them(
    client: TestClient, settings: Settings
) -> None:
    """A job or registration body over max_json_bytes is 413, declared or chunked."""
    big = b'{"dataset_id": "' + b"x" * (settings.max_json_bytes + 10) + b'"}'
    declared = client.post("/v1/jobs", content=big, headers={"content-type": "application/json"})
    assert_problem(declared, 413, "larger than")

    def chunks() -> Any:
        for start in range(0, len(big), 1 << 16):
            yield big[start : start + (1 << 16)]

    chunked = client.post(
        "/v1/datasets", content=chunks(), headers={"content-type": "application/json"}
    )
    assert_problem(chunked, 413, "larger than")
    # an upload's content type does not exempt a JSON route: it is bounded the same way
    disguised = client.post(
        "/v1/jobs", content=chunks(), headers={"content-type": "multipart/form-data; boundary=x"}
    )
    assert_problem(disguised, 413, "larger than")
    small = client.post("/v1/jobs", json={"dataset_id": "ds_missing", "algorithm": "fbp"})
    assert small.status_code == 404 or small.status_code == 422, small.text


def test_listings_default_to_the_deployments_page_limit_when_smaller(
    settings: Settings, tmp_path: Path
) -> None:
    from service.main import create_app

    small = settings.model_copy(update={"max_page_size": 3})
    with TestClient(create_app(small)) as client:
        for k in range(4):
            assert upload(client, write_dx(tmp_path / f"{k}.h5", seed=k)).status_code == 201
        page = client.get("/v1/datasets")
        assert page.status_code == 200 and len(page.json()["items"]) == 3
        assert page.json()["next_page_token"]
        assert client.get("/v1/jobs").status_code == 200
        assert_problem(client.get("/v1/jobs", params={"page_size": 4}), 422, "at most 3")
        parameters = client.get("/openapi.json").json()["paths"]["/v1/jobs"]["get"]["parameters"]
        (page_size,) = [p["schema"] for p in parameters if p["name"] == "page_size"]
        assert {"type": "integer", "minimum": 1, "maximum": 3} in page_size["anyOf"]


def test_a_deployment_may_allow_pages_above_1000(settings: Settings, tmp_path: Path) -> None:
    from service.main import create_app

    with TestClient(create_app(settings.model_copy(update={"max_page_size": 5000}))) as client:
        assert client.get("/v1/jobs", params={"page_size": 2000}).status_code == 200


def test_iteration_limit_covers_a_presets_iterations(settings: Settings, tmp_path: Path) -> None:
    from algorithms.inr.fit import PRESETS
    from service.main import create_app
    from workers.params.siren import PRESET_ITERATIONS

    assert PRESET_ITERATIONS == {name: p.iterations for name, p in PRESETS.items()}
    limited = settings.model_copy(update={"max_iterations": 100})
    with TestClient(create_app(limited)) as client:
        dataset_id = upload(client, write_dx(tmp_path / "s.h5")).json()["id"]

        def submit(params: dict[str, Any]) -> Any:
            body = {"dataset_id": dataset_id, "algorithm": "siren", "params": params}
            return client.post("/v1/jobs", json=body)

        assert_problem(submit({}), 422, "the default runs 1500 iterations")
        assert_problem(submit({"preset": "paper"}), 422, "the default runs 4500 iterations")
        accepted = submit({"iterations": 20})
        assert accepted.status_code == 202, accepted.text
        client.post(f"/v1/jobs/{accepted.json()['id']}/cancel")


def test_sart_subsets_beyond_the_angle_count_are_refused_at_submission(
    client: TestClient, tmp_path: Path
) -> None:
    dataset_id = upload(client, write_dx(tmp_path / "a.h5", shape=(8, 1, 16))).json()["id"]
    body = {"dataset_id": dataset_id, "algorithm": "sart", "params": {"subsets": 9}}
    refused = assert_problem(client.post("/v1/jobs", json=body), 422, "exceeds the dataset's 8")
    assert refused["errors"][0]["field"] == "params.subsets"
    body["params"] = {"subsets": 8, "iterations": 1}
    assert client.post("/v1/jobs", json=body).status_code == 202


def test_job_body_that_is_not_json_is_415(client: TestClient, dataset: dict[str, Any]) -> None:
    body = json.dumps({"dataset_id": dataset["id"], "algorithm": "fbp"})
    response = client.post("/v1/jobs", content=body, headers={"content-type": "text/plain"})
    assert_problem(response, 415, "application/json")
    untyped = client.post("/v1/jobs", content=body, headers={"content-type": ""})
    assert_problem(untyped, 415, "application/json")
    ok = client.post("/v1/jobs", content=body, headers={"content-type": "application/json"})
    assert ok.status_code == 202, ok.text


def test_openapi_operation_ids_are_unique(client: TestClient) -> None:
    schema = client.get("/openapi.json").json()
    ids = [op["operationId"] for path in schema["paths"].values() for op in path.values()]
    assert len(ids) == len(set(ids))
    assert "head" in schema["paths"]["/v1/jobs/{job_id}/artifacts/{name}"]


def test_delete_on_failing_storage_is_503_and_keeps_the_record(
    client: TestClient, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import shutil

    import workers.storage

    dataset_id = upload(client, write_dx(tmp_path / "d.h5")).json()["id"]
    real_rmtree = shutil.rmtree

    def read_only(path: Any, *args: Any, **kwargs: Any) -> None:
        if not kwargs.get("ignore_errors"):
            raise PermissionError(13, "Read-only file system")
        real_rmtree(path, *args, **kwargs)

    monkeypatch.setattr(workers.storage.shutil, "rmtree", read_only)
    assert_problem(client.delete(f"/v1/datasets/{dataset_id}"), 503, "Read-only file system")
    assert client.get(f"/v1/datasets/{dataset_id}").status_code == 200  # kept: a retry can finish
    monkeypatch.setattr(workers.storage.shutil, "rmtree", real_rmtree)
    assert client.delete(f"/v1/datasets/{dataset_id}").status_code == 204
    assert client.get(f"/v1/datasets/{dataset_id}").status_code == 404


def test_a_stalled_upload_body_is_given_up_with_408() -> None:
    import asyncio
    from types import SimpleNamespace

    from starlette.requests import Request

    from service.errors import Problem
    from service.uploads import body_chunks

    sent: list[dict[str, Any]] = [{"type": "http.request", "body": b"abc", "more_body": True}]

    async def receive() -> dict[str, Any]:
        if sent:
            return sent.pop()
        await asyncio.sleep(3600)  # the client stalls
        raise AssertionError("unreachable")

    app = SimpleNamespace(
        state=SimpleNamespace(settings=SimpleNamespace(upload_idle_timeout_s=0.2))
    )
    request = Request({"type": "http", "method": "POST", "headers": [], "app": app}, receive)

    async def read() -> list[bytes]:
        return [chunk async for chunk in body_chunks(request)]

    with pytest.raises(Problem) as info:
        asyncio.run(read())
    assert info.value.status == 408 and "sent nothing for 0.2 s" in info.value.detail


def test_a_json_body_that_stalls_is_408() -> None:
    import asyncio

    from service.body_limit import BodyLimit

    async def app(scope: Any, receive: Any, send: Any) -> None:
        raise AssertionError("the app must not be reached")

    sent: list[dict[str, Any]] = []
    pending = [{"type": "http.request", "body": b'{"a"', "more_body": True}]

    async def receive() -> dict[str, Any]:
        if pending:
            return pending.pop()
        await asyncio.sleep(3600)
        raise AssertionError("unreachable")

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    scope = {"type": "http", "method": "POST", "path": "/v1/jobs", "headers": []}
    asyncio.run(BodyLimit(app, limit=1024, idle_timeout_s=0.2)(scope, receive, send))
    assert sent[0]["status"] == 408 and b"sent nothing for 0.2 s" in sent[1]["body"]


def test_a_trickling_upload_body_is_given_up_with_408() -> None:
    """One byte now and then (slow loris) is never silent, so the average rate bounds it."""
    import asyncio
    from types import SimpleNamespace

    from starlette.requests import Request

    from service.errors import Problem
    from service.uploads import body_chunks

    async def receive() -> dict[str, Any]:
        await asyncio.sleep(0.02)
        return {"type": "http.request", "body": b"x", "more_body": True}

    limits = SimpleNamespace(upload_idle_timeout_s=0.2, upload_min_rate_bytes_s=1000.0)
    app = SimpleNamespace(state=SimpleNamespace(settings=limits))
    request = Request({"type": "http", "method": "POST", "headers": [], "app": app}, receive)

    async def read() -> int:
        return len([chunk async for chunk in body_chunks(request)])

    with pytest.raises(Problem) as info:
        asyncio.run(read())
    assert info.value.status == 408 and "bytes/s" in info.value.detail


def test_spectral_default_iterations_are_planned_from_the_view_count() -> None:
    """Table 1's count the run will fill in, so the service can bound it at submission."""
    from algorithms.spectral.joint import default_iterations
    from workers.params.spectral import SpectralParams

    params = SpectralParams.model_validate({"calibration": "job_x", "regularizer": "tnv"})
    assert params.iterations_to_run(7) == default_iterations("tnv", 7) == 750
    assert params.iterations_to_run(None) is None  # unknown view count: nothing to bound
    explicit = SpectralParams.model_validate({"calibration": "job_x", "iterations": 30})
    assert explicit.iterations_to_run(7) == 30


def test_head_on_json_resources_gives_the_headers_of_get(
    client: TestClient, dataset: dict[str, Any]
) -> None:
    for path in ("/v1/jobs", "/v1/datasets", f"/v1/datasets/{dataset['id']}", "/healthz"):
        get, head = client.get(path), client.head(path)
        assert head.status_code == get.status_code == 200, path
        assert head.content == b"" and head.headers["content-type"] == get.headers["content-type"]
    assert client.head("/v1/datasets/ds_missing").status_code == 404


def test_an_empty_idempotency_key_is_400_not_a_key_everyone_shares(
    client: TestClient, dataset: dict[str, Any]
) -> None:
    body = {"dataset_id": dataset["id"], "algorithm": "sleep", "params": {}}
    response = client.post("/v1/jobs", json=body, headers={"Idempotency-Key": ""})
    assert_problem(response, 400, "idempotency")
    long_key_bad_body = client.post("/v1/jobs", json={}, headers={"Idempotency-Key": "k" * 201})
    assert_problem(long_key_bad_body, 400)  # a malformed header is a bad request, body or not


def test_405_allow_lists_every_method_of_the_path(client: TestClient) -> None:
    response = client.put("/v1/jobs/job_x")
    assert_problem(response, 405, "")
    assert response.headers["allow"] == "DELETE, GET, HEAD"
    assert client.put("/v1/datasets").headers["allow"] == "GET, HEAD, POST"


def test_an_encoded_body_is_415_not_misread(client: TestClient, tmp_path: Path) -> None:
    import gzip

    raw = write_dx(tmp_path / "g.h5").read_bytes()
    headers = {"content-type": "application/x-hdf5", "content-encoding": "gzip"}
    response = client.post("/v1/datasets", content=gzip.compress(raw), headers=headers)
    assert_problem(response, 415, "Content-Encoding 'gzip' is not supported")
    job = client.post(
        "/v1/jobs",
        content=gzip.compress(b'{"dataset_id": "x", "algorithm": "fbp"}'),
        headers={"content-type": "application/json", "content-encoding": "gzip"},
    )
    assert_problem(job, 415, "Content-Encoding")


def test_dalm_on_non_square_pixels_is_refused_at_submission(
    client: TestClient, tmp_path: Path
) -> None:
    geometry = geometry_2d() | {"volume": {"shape": [16, 32], "voxel_size": [1.0, 0.5]}}
    with open(write_dx(tmp_path / "a.h5"), "rb") as fh:
        dataset = client.post(
            "/v1/datasets", files={"file": ("a.h5", fh)}, data={"geometry": json.dumps(geometry)}
        ).json()
    body = {"dataset_id": dataset["id"], "algorithm": "dalm", "params": {}}
    refused = assert_problem(client.post("/v1/jobs", json=body), 422, "dalm needs square pixels")
    assert refused["errors"][0]["field"] == "dataset_id"
    body["algorithm"] = "tv"  # any voxel size
    assert client.post("/v1/jobs", json=body).status_code == 202
