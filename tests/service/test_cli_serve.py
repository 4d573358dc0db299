"""The command line: ``serve`` defaults, ``submit`` argument checks, key hashing."""

from __future__ import annotations

import pytest

from service.cli import build_parser
from service.cli_serve import _parse_param, _settings, cmd_submit


def test_serve_defaults_loopback_8000_embedded(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    monkeypatch.chdir(tmp_path)  # no .env here
    for key in ("TOMOSEG_HOST", "TOMOSEG_PORT", "TOMOSEG_DATA_DIR", "TOMOSEG_BROKER_URL"):
        monkeypatch.delenv(key, raising=False)
    args = build_parser().parse_args(["serve"])
    settings = _settings(args)
    assert (settings.host, settings.port, settings.broker_url) == ("127.0.0.1", 8000, None)
    assert str(settings.data_dir) == "data"
    monkeypatch.setenv("TOMOSEG_DATA_DIR", str(tmp_path / "elsewhere"))
    assert _settings(build_parser().parse_args(["serve"])).data_dir == tmp_path / "elsewhere"
    override = _settings(build_parser().parse_args(["serve", "--data-dir", "d2", "--port", "9001"]))
    assert (str(override.data_dir), override.port) == ("d2", 9001)


def test_serve_refuses_public_bind_without_keys(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("TOMOSEG_API_KEYS", raising=False)
    args = build_parser().parse_args(["serve", "--host", "0.0.0.0", "--data-dir", str(tmp_path)])
    assert args.func(args) == 2


def test_a_bad_setting_is_one_line_naming_its_variable(
    monkeypatch: pytest.MonkeyPatch, tmp_path, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.chdir(tmp_path)
    for value in ('[{"name": "x"}]', "notjson"):  # no sha256 and scopes; not JSON at all
        monkeypatch.setenv("TOMOSEG_API_KEYS", value)
        args = build_parser().parse_args(["serve", "--data-dir", str(tmp_path)])
        assert args.func(args) == 2
        err = capsys.readouterr().err
        assert "TOMOSEG_API_KEYS" in err and len(err.strip().splitlines()) == 1, err


def test_param_values_parse_as_json_else_string() -> None:
    assert _parse_param("iterations=20") == ("iterations", 20)
    assert _parse_param("filter=shepp-logan") == ("filter", "shepp-logan")
    assert _parse_param("materials=[1, 2]") == ("materials", [1, 2])
    with pytest.raises(ValueError):
        _parse_param("novalue")


def test_submit_needs_a_file_or_dataset() -> None:
    args = build_parser().parse_args(["submit", "--algorithm", "fbp"])
    assert cmd_submit(args) == 2


def test_api_keys_are_stored_hashed() -> None:
    from service.auth import hash_key, new_key
    from workers.settings import ApiKeySpec

    key, digest = new_key()
    assert digest == hash_key(key) and key not in digest and len(digest) == 64
    with pytest.raises(ValueError):
        ApiKeySpec(name="x", sha256=key)  # a plain key is not accepted as a hash


def _submit_args(tmp_path, *extra: str):  # noqa: ANN202
    return build_parser().parse_args(["submit", *extra, "--algorithm", "fbp"])


def test_submit_bad_input_is_one_line_exit_2(tmp_path, capsys: pytest.CaptureFixture) -> None:
    existing = tmp_path / "scan.h5"
    existing.write_bytes(b"x")
    cases = [
        ([str(tmp_path / "missing.h5")], "does not exist"),
        ([str(existing), "--server", "not-a-url"], "must be an http"),
        ([str(existing), "-o", str(existing)], "is not a folder"),
        ([str(existing), "--server", "http://"], "with a host"),
        ([str(existing), "-o", str(tmp_path / "out")], "it needs --wait"),
    ]
    for argv, needle in cases:
        assert cmd_submit(_submit_args(tmp_path, *argv)) == 2
        err = capsys.readouterr().err
        assert needle in err and len(err.strip().splitlines()) == 1


def test_submit_to_a_server_that_is_down_is_one_line_exit_1(
    tmp_path, capsys: pytest.CaptureFixture
) -> None:
    import socket

    with socket.socket() as sock:  # a port with nobody listening
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    scan = tmp_path / "scan.h5"
    scan.write_bytes(b"x")
    code = cmd_submit(_submit_args(tmp_path, str(scan), "--server", f"http://127.0.0.1:{port}"))
    err = capsys.readouterr().err
    assert code == 1 and "cannot reach" in err and "Traceback" not in err


def test_wait_rides_out_a_server_restart() -> None:
    """Connection errors while polling are retried; the job's record outlives the restart."""
    import httpx

    from service.client import Client

    answers = iter(["down", "down", "running", "down", "succeeded"])

    def handler(request: httpx.Request) -> httpx.Response:
        state = next(answers)
        if state == "down":
            raise httpx.ConnectError("connection refused", request=request)
        return httpx.Response(200, json={"id": "job_1", "state": state, "progress": {}})

    with Client("http://api", transport=httpx.MockTransport(handler)) as client:
        assert client.wait("job_1", poll=0.0, reconnect_s=30)["state"] == "succeeded"

    def refuse(request: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("connection refused", request=request)

    with Client("http://api", transport=httpx.MockTransport(refuse)) as client:
        with pytest.raises(httpx.ConnectError):  # gone for longer than reconnect_s
            client.wait("job_1", poll=0.0, reconnect_s=0.0)


def test_serve_port_out_of_range_is_2_and_a_taken_port_is_1_before_any_banner(
    monkeypatch: pytest.MonkeyPatch, tmp_path, capsys: pytest.CaptureFixture
) -> None:
    import socket

    monkeypatch.chdir(tmp_path)
    for port in ("99999", "0"):
        args = build_parser().parse_args(["serve", "--port", port, "--data-dir", str(tmp_path)])
        assert args.func(args) == 2
        assert "bad setting --port" in capsys.readouterr().err  # the option, as it was given
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        args = build_parser().parse_args(
            ["serve", "--port", str(port), "--data-dir", str(tmp_path)]
        )
        assert args.func(args) == 1
    out, err = capsys.readouterr()
    assert "tomoseg serve on" not in out and f"cannot listen on 127.0.0.1:{port}" in err
