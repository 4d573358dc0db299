"""Streaming request bodies to disk: multipart (field ``file``) or raw, hashed, size-limited as it streams."""

from __future__ import annotations

import asyncio
import hashlib
import logging
import queue
import re
import threading
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from fastapi import Request
from fastapi.concurrency import run_in_threadpool
from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import ClientDisconnect

from service.errors import Problem

log = logging.getLogger(__name__)

Buffer = bytes | memoryview
MAX_FORM_FIELD = 1024 * 1024
COALESCE_BYTES = 1024 * 1024
MAX_PIECES = 4096
SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")


def safe_filename(name: str, default: str = "data.h5") -> str:
    """A plain file name: no folders, no leading dots, only portable characters."""
    base = SAFE_NAME.sub("_", Path(name.replace("\\", "/")).name).lstrip(".")
    return base[:200] or default


def stored_name(name: str, content: Path) -> str:
    """``safe_filename(name)`` with the suffix the readers go by made to match the content:
    a .npy array sent as ``scan.h5`` is stored as ``scan.npy``, an HDF5 file sent as ``x.npy`` as
    ``x.h5`` (content that is neither keeps its name: validation answers 415)."""
    from service.inspection import InvalidDataset, sniff_format

    safe = safe_filename(name)
    try:
        fmt = sniff_format(content)
    except (InvalidDataset, OSError):
        return safe
    is_npy = safe.lower().endswith(".npy")
    if fmt == "npy" and not is_npy:
        return f"{Path(safe).stem if '.' in safe else safe}.npy"
    if fmt == "hdf5" and is_npy:
        return f"{safe[:-4] or 'data'}.h5"
    return safe


@dataclass
class Received:
    filename: str = ""
    size: int = 0
    sha256: str = ""
    fields: dict[str, str] = field(default_factory=dict)


class _Writer:
    """Writes and hashes blocks on a thread (both release the GIL), so parsing the next chunk of the
    request overlaps with the disk; the bounded queue keeps memory flat when the disk is slower.

    The socket's chunks (bytes, or views into them for multipart) are joined into blocks of
    ``COALESCE_BYTES``: the thread then drops and retakes the GIL twice per block (hash, write),
    not per chunk, which matters because retaking it can wait a whole switch interval while the
    event loop parses.
    """

    def __init__(self, target: Path, depth: int = 16) -> None:
        self.digest = hashlib.sha256()
        self.out: BinaryIO = open(target, "wb")  # noqa: SIM115 - closed by close()
        self.queue: queue.Queue[bytes | None] = queue.Queue(maxsize=depth)
        self.error: BaseException | None = None
        self._pending: list[Buffer] = []
        self._pending_size = 0
        self.thread = threading.Thread(target=self._run, daemon=True, name="upload-writer")
        self.thread.start()

    def _run(self) -> None:
        while (block := self.queue.get()) is not None:
            if self.error is None:
                try:
                    self.digest.update(block)
                    self.out.write(block)
                except BaseException as exc:  # reported by close()
                    self.error = exc

    def _take(self) -> bytes:
        block = b"".join(self._pending)
        self._pending, self._pending_size = [], 0
        return block

    def _full(self) -> bool:
        return self._pending_size >= COALESCE_BYTES or len(self._pending) >= MAX_PIECES

    async def put(self, chunk: Buffer) -> None:
        # Coalesce the socket's small chunks into ~1 MiB blocks: fewer queue hand-offs and writes.
        self._pending.append(chunk)
        self._pending_size += len(chunk)
        if not self._full():
            return
        block = self._take()
        try:
            self.queue.put_nowait(block)
        except queue.Full:
            await run_in_threadpool(self.queue.put, block)

    def put_sync(self, chunk: Buffer) -> None:
        self._pending.append(chunk)
        self._pending_size += len(chunk)
        if self._full():
            self.queue.put(self._take())

    def close(self) -> str:
        if self._pending:
            self.queue.put(self._take())
        self.queue.put(None)
        self.thread.join()
        self.out.close()
        if self.error is not None:
            raise self.error
        return self.digest.hexdigest()


class _SizeGuard:
    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.total = 0

    def add(self, n: int) -> None:
        self.total += n
        if self.total > self.limit:
            raise Problem(413, f"upload exceeds the limit of {self.limit} bytes")


def check_declared_length(request: Request, limit: int) -> None:
    """Refuse at once when Content-Length already says too much."""
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > limit + MAX_FORM_FIELD:
        raise Problem(413, f"upload of {declared} bytes exceeds the limit of {limit} bytes")


UPLOAD_IDLE_TIMEOUT_S = 300.0  # a body that sends nothing for this long is given up (408)
UPLOAD_MIN_RATE_BYTES_S = 1024.0  # ... or that averages less than this once that time passed


async def body_chunks(request: Request) -> AsyncIterator[bytes]:
    """``request.stream()`` with bounds on silence and on trickling (the app's settings
    ``upload_idle_timeout_s`` and ``upload_min_rate_bytes_s``): a stalled client, or a slow-loris
    one sending a byte now and then, would otherwise hold its connection and thread for ever.

    The rate is the average since the body began, judged once the idle timeout has passed, so
    a slow start or a short pause on a real link is not punished."""
    app = getattr(request, "scope", {}).get("app")  # duck-typed requests in tests have none
    settings = getattr(getattr(app, "state", None), "settings", None)
    idle_timeout_s = float(getattr(settings, "upload_idle_timeout_s", UPLOAD_IDLE_TIMEOUT_S))
    min_rate = float(getattr(settings, "upload_min_rate_bytes_s", UPLOAD_MIN_RATE_BYTES_S))
    chunks = request.stream().__aiter__()
    began, received = time.monotonic(), 0
    while True:
        elapsed = time.monotonic() - began
        if elapsed > idle_timeout_s and received < min_rate * elapsed:
            raise Problem(
                408,
                f"the upload averaged {received / elapsed:.0f} bytes/s over {elapsed:.0f} s, "
                f"under the {min_rate:g} bytes/s the server requires; it was given up (a tus "
                "upload can be resumed)",
                headers={"Connection": "close"},
            )
        try:
            chunk = await asyncio.wait_for(chunks.__anext__(), timeout=idle_timeout_s)
        except StopAsyncIteration:
            return
        except TimeoutError:
            raise Problem(
                408,
                f"the upload sent nothing for {idle_timeout_s:g} s; it was given up (a tus "
                "upload can be resumed)",
                headers={"Connection": "close"},
            ) from None
        received += len(chunk)
        yield chunk


def _disconnected() -> Problem:
    """The client went away mid-body: an ordinary end of a request (no traceback in the log);
    the caller removes what was stored."""
    log.info("client disconnected during an upload")
    return Problem(400, "the client disconnected before the upload was complete")


async def receive_raw(request: Request, target: Path, limit: int) -> Received:
    """The request body is the file."""
    guard, writer = _SizeGuard(limit), _Writer(target)
    try:
        async for chunk in body_chunks(request):
            guard.add(len(chunk))
            await writer.put(chunk)
    except ClientDisconnect:
        raise _disconnected() from None
    finally:
        digest = writer.close()
    return Received(filename=target.name, size=guard.total, sha256=digest)


async def receive_multipart(
    request: Request, target: Path, limit: int, fields: tuple[str, ...] = ("geometry",)
) -> Received:
    """Parse multipart/form-data as it arrives; field ``file`` goes straight to ``target``, the
    named small ``fields`` are kept, and any other field is refused (422) before it is read, so
    extra parts cannot grow memory past the upload limit."""
    _, options = parse_options_header(request.headers.get("content-type", ""))
    boundary = options.get(b"boundary")
    if not boundary:
        raise Problem(400, "multipart/form-data without a boundary")
    guard, writer = _SizeGuard(limit), _Writer(target)
    got = Received()
    state: dict[str, Any] = {"name": None, "filename": None, "header": b"", "value": b"", "buf": []}
    headers: dict[bytes, bytes] = {}
    seen_file = False
    names_seen: set[str] = set()
    pending: list[Buffer] = []

    def on_part_begin() -> None:
        headers.clear()
        state.update(name=None, filename=None, buf=[])

    def on_header_field(data: bytes, start: int, end: int) -> None:
        state["header"] += data[start:end]

    def on_header_value(data: bytes, start: int, end: int) -> None:
        state["value"] += data[start:end]

    def on_header_end() -> None:
        headers[state["header"].lower()] = state["value"]
        state["header"], state["value"] = b"", b""

    def on_headers_finished() -> None:
        _, disp = parse_options_header(headers.get(b"content-disposition", b""))
        state["name"] = disp.get(b"name", b"").decode("utf-8", "replace")
        if (
            state["name"] and state["name"] in names_seen
        ):  # e.g. two files: which one was meant is unknowable
            raise Problem(
                422,
                f"form field {state['name']!r} given more than once",
                errors=[{"field": state["name"], "message": "given more than once"}],
            )
        if state["name"] != "file" and state["name"] not in fields:
            expected = ", ".join(repr(n) for n in ("file", *fields))
            raise Problem(
                422,
                f"unknown form field {state['name']!r}: an upload takes {expected}",
                errors=[{"field": state["name"] or "(unnamed)", "message": "unknown field"}],
            )
        names_seen.add(state["name"])
        filename = disp.get(b"filename")
        state["filename"] = filename.decode("utf-8", "replace") if filename is not None else None

    def on_part_data(data: bytes, start: int, end: int) -> None:
        nonlocal seen_file
        if state["name"] == "file":
            seen_file = True
            guard.add(end - start)
            # A view, not a copy, of an immutable chunk: it keeps the chunk alive until joined.
            if not isinstance(data, bytes):
                pending.append(bytes(data[start:end]))
            elif start == 0 and end == len(data):
                pending.append(data)
            else:
                pending.append(memoryview(data)[start:end])
        else:
            state["buf"].append(data[start:end])
            if sum(len(b) for b in state["buf"]) > MAX_FORM_FIELD:
                raise Problem(
                    413, f"form field {state['name']!r} is larger than {MAX_FORM_FIELD} bytes"
                )

    def on_end() -> None:
        state["closed"] = True

    def on_part_end() -> None:
        if state["name"] == "file":
            got.filename = state["filename"] or "data.h5"
        elif state["name"]:
            got.fields[state["name"]] = b"".join(state["buf"]).decode("utf-8", "replace")

    parser = MultipartParser(
        boundary,
        {
            "on_part_begin": on_part_begin,
            "on_header_field": on_header_field,
            "on_header_value": on_header_value,
            "on_header_end": on_header_end,
            "on_headers_finished": on_headers_finished,
            "on_part_data": on_part_data,
            "on_part_end": on_part_end,
            "on_end": on_end,
        },
    )
    try:
        async for chunk in body_chunks(request):
            parser.write(chunk)
            for piece in pending:
                await writer.put(piece)
            pending.clear()
        parser.finalize()
        if not state.get("closed"):
            # python-multipart's finalize does not check this: a body cut off mid-upload (a
            # proxy or client dropping the tail) would otherwise be stored as if complete.
            raise Problem(
                400,
                "malformed multipart body: it ends before its closing boundary "
                f"(--{boundary.decode('latin-1')}--); the upload was probably cut off",
            )
        for piece in pending:
            writer.put_sync(piece)
    except MultipartParseError as exc:
        raise Problem(400, f"malformed multipart body: {exc}") from exc
    except ClientDisconnect:
        raise _disconnected() from None
    finally:
        digest = writer.close()
    if not seen_file and not got.filename:
        raise Problem(
            422,
            "multipart upload without a 'file' field",
            errors=[{"field": "file", "message": "required"}],
        )
    got.size, got.sha256 = guard.total, digest
    return got
