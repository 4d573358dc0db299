"""A Python client (httpx) for the whole Tomoseg API."""

from __future__ import annotations

import base64
import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx


class ApiError(RuntimeError):
    """A problem+json answer: ``status``, ``detail`` and the full ``problem`` body."""

    def __init__(self, status: int, problem: dict[str, Any]) -> None:
        super().__init__(f"{status}: {problem.get('detail') or problem.get('title')}")
        self.status, self.problem = status, problem
        self.detail = problem.get("detail", "")


FINAL = ("succeeded", "failed", "cancelled")


class Client:
    """``Client("http://127.0.0.1:8000", api_key=None)``; every method returns decoded JSON."""

    def __init__(
        self, base_url: str, api_key: str | None = None, timeout: float = 60.0, **kwargs: Any
    ) -> None:
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = httpx.Client(
            base_url=base_url.rstrip("/"), headers=headers, timeout=timeout, **kwargs
        )

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def _check(self, response: httpx.Response) -> httpx.Response:
        if response.status_code >= 400:
            try:
                problem = response.json()
            except ValueError:
                problem = {"detail": response.text}
            raise ApiError(response.status_code, problem)
        return response

    def _json(self, method: str, url: str, **kwargs: Any) -> Any:
        return self._check(self.http.request(method, url, **kwargs)).json()

    # Health -------------------------------------------------------------------------------------
    def health(self) -> dict[str, Any]:
        return self._json("GET", "/healthz")

    def ready(self) -> dict[str, Any]:
        return self._json("GET", "/readyz")

    def metrics(self) -> str:
        return self._check(self.http.get("/metrics")).text

    # Algorithms ---------------------------------------------------------------------------------
    def algorithms(self) -> list[dict[str, Any]]:
        return self._json("GET", "/v1/algorithms")["items"]

    def algorithm(self, name: str) -> dict[str, Any]:
        return self._json("GET", f"/v1/algorithms/{name}")

    # Datasets -----------------------------------------------------------------------------------
    def upload(self, path: str | Path, geometry: dict[str, Any] | None = None) -> dict[str, Any]:
        """Multipart upload (streamed from the file)."""
        path = Path(path)
        data = {"geometry": json.dumps(geometry)} if geometry else {}
        with open(path, "rb") as fh:
            return self._json("POST", "/v1/datasets", files={"file": (path.name, fh)}, data=data)

    def upload_resumable(
        self,
        path: str | Path,
        geometry: dict[str, Any] | None = None,
        chunk_size: int = 64 * 1024 * 1024,
        upload_url: str | None = None,
    ) -> dict[str, Any]:
        """tus 1.0 upload; pass ``upload_url`` of an interrupted upload to resume it."""
        path = Path(path)
        size = path.stat().st_size
        tus = {"Tus-Resumable": "1.0.0"}
        if upload_url is None:
            meta = [f"filename {base64.b64encode(path.name.encode()).decode()}"]
            if geometry:
                meta.append(f"geometry {base64.b64encode(json.dumps(geometry).encode()).decode()}")
            created = self._check(
                self.http.post(
                    "/v1/uploads",
                    headers=dict(
                        tus, **{"Upload-Length": str(size), "Upload-Metadata": ",".join(meta)}
                    ),
                )
            )
            upload_url = created.headers["Location"]
        offset = int(self._check(self.http.head(upload_url, headers=tus)).headers["Upload-Offset"])
        dataset_id = None
        with open(path, "rb") as fh:
            while offset < size:
                fh.seek(offset)
                chunk = fh.read(chunk_size)
                headers = dict(
                    tus,
                    **{
                        "Upload-Offset": str(offset),
                        "Content-Type": "application/offset+octet-stream",
                    },
                )
                response = self._check(self.http.patch(upload_url, content=chunk, headers=headers))
                offset = int(response.headers["Upload-Offset"])
                dataset_id = response.headers.get("Tomoseg-Dataset-Id", dataset_id)
        if dataset_id is None:
            dataset_id = self._json("GET", upload_url)["dataset_id"]
        return self.dataset(dataset_id)

    def register(self, path: str, geometry: dict[str, Any] | None = None) -> dict[str, Any]:
        return self._json("POST", "/v1/datasets", json={"path": path, "geometry": geometry})

    def datasets(self) -> list[dict[str, Any]]:
        return self._json("GET", "/v1/datasets")["items"]

    def dataset(self, dataset_id: str) -> dict[str, Any]:
        return self._json("GET", f"/v1/datasets/{dataset_id}")

    def delete_dataset(self, dataset_id: str) -> None:
        self._check(self.http.delete(f"/v1/datasets/{dataset_id}"))

    # Jobs ---------------------------------------------------------------------------------------
    def submit(
        self,
        dataset_id: str,
        algorithm: str,
        params: dict[str, Any] | None = None,
        *,
        geometry: dict[str, Any] | None = None,
        idempotency_key: str | None = None,
        webhook_url: str | None = None,
        queue: str | None = None,
    ) -> dict[str, Any]:
        body: dict[str, Any] = {
            "dataset_id": dataset_id,
            "algorithm": algorithm,
            "params": params or {},
        }
        if geometry is not None:
            body["geometry"] = geometry
        if webhook_url is not None:
            body["webhook_url"] = webhook_url
        if queue is not None:
            body["queue"] = queue
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        return self._json("POST", "/v1/jobs", json=body, headers=headers)

    def jobs(
        self, state: str | None = None, page_size: int = 50, page_token: str | None = None
    ) -> dict[str, Any]:
        params: dict[str, Any] = {"page_size": page_size}
        if state:
            params["state"] = state
        if page_token:
            params["page_token"] = page_token
        return self._json("GET", "/v1/jobs", params=params)

    def iter_jobs(self, state: str | None = None, page_size: int = 100) -> Iterator[dict[str, Any]]:
        token = None
        while True:
            page = self.jobs(state, page_size, token)
            yield from page["items"]
            token = page.get("next_page_token")
            if not token:
                return

    def job(self, job_id: str) -> dict[str, Any]:
        return self._json("GET", f"/v1/jobs/{job_id}")

    def cancel(self, job_id: str) -> dict[str, Any]:
        return self._json("POST", f"/v1/jobs/{job_id}/cancel")

    def delete_job(self, job_id: str) -> None:
        self._check(self.http.delete(f"/v1/jobs/{job_id}"))

    def events(self, job_id: str, last_event_id: int | None = None) -> Iterator[dict[str, Any]]:
        """Server-Sent Events as dicts ``{"id", "event", "data"}`` until the job is final."""
        headers = {"Last-Event-ID": str(last_event_id)} if last_event_id else {}
        with self.http.stream(
            "GET", f"/v1/jobs/{job_id}/events", headers=headers, timeout=None
        ) as response:
            self._check(response) if response.status_code < 400 else self._check(
                httpx.Response(response.status_code, content=response.read())
            )
            event: dict[str, Any] = {}
            for line in response.iter_lines():
                if not line:
                    if "data" in event:
                        yield event
                    event = {}
                elif line.startswith("id: "):
                    event["id"] = int(line[4:])
                elif line.startswith("event: "):
                    event["event"] = line[7:]
                elif line.startswith("data: "):
                    event["data"] = json.loads(line[6:])

    def wait(
        self,
        job_id: str,
        timeout: float = 3600.0,
        poll: float = 0.5,
        on_progress: Callable[[dict[str, Any]], None] | None = None,
        reconnect_s: float = 120.0,
    ) -> dict[str, Any]:
        """Poll until the job is final; returns the job.

        A server that cannot be reached (restarting, say) is polled again for up to
        ``reconnect_s`` seconds in a row before the transport error is raised: the job's record
        lives in the server's store, so the wait resumes where it was.
        """
        deadline = time.monotonic() + timeout
        unreachable_since: float | None = None
        while True:
            try:
                job = self.job(job_id)
            except httpx.TransportError:
                now = time.monotonic()
                unreachable_since = unreachable_since or now
                if now - unreachable_since > reconnect_s or now > deadline:
                    raise
                time.sleep(min(5.0, max(poll, 1.0)))
                continue
            unreachable_since = None
            if on_progress is not None:
                on_progress(job)
            if job["state"] in FINAL:
                return job
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job['state']} after {timeout} s")
            time.sleep(poll)

    def artifacts(self, job_id: str) -> list[dict[str, Any]]:
        return self._json("GET", f"/v1/jobs/{job_id}/artifacts")["items"]

    def download(self, job_id: str, name: str, target: str | Path) -> Path:
        target = Path(target)
        if target.is_dir():
            target = target / name
        with self.http.stream("GET", f"/v1/jobs/{job_id}/artifacts/{name}") as response:
            if response.status_code >= 400:
                response.read()
                self._check(response)
            with open(target, "wb") as out:
                for chunk in response.iter_bytes(1 << 20):
                    out.write(chunk)
        return target
