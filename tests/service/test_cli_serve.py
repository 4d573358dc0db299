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
