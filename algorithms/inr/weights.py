"""Saving and loading a fitted function: safetensors weights plus its JSON config (never pickle)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from algorithms.geometry import VolumeGrid
from algorithms.inr.fit import ImplicitVolume
from algorithms.inr.network import Siren, SirenConfig
from algorithms.operators.base import resolve_device

FORMAT = "tomoseg-siren/1"


def save_function(function: ImplicitVolume, path: str | Path) -> dict[str, Any]:
    """Write the weights (float32) to ``path`` with the config in the file's metadata; return the config.

    The same config is what ``siren_config.json`` holds, so either file alone rebuilds the function.
    """
    config = {"format": FORMAT} | function.config()
    tensors = {
        name: t.detach().to("cpu", torch.float32).contiguous()
        for name, t in function.model.state_dict().items()
    }
    save_file(tensors, str(path), metadata={"config": json.dumps(config)})
    return config


def read_config(path: str | Path) -> dict[str, Any]:
    """The config stored in a weights file."""
    with safe_open(str(path), framework="pt") as handle:
        metadata = handle.metadata() or {}
    if "config" not in metadata:
        raise ValueError(f"{path} holds no tomoseg SIREN config in its metadata")
    config = json.loads(metadata["config"])
    if config.get("format") != FORMAT:
        raise ValueError(f"{path}: unknown format {config.get('format')!r}, expected {FORMAT!r}")
    return config


def load_function(
    path: str | Path, device: str | torch.device = "cpu", config: dict[str, Any] | None = None
) -> ImplicitVolume:
    """Rebuild the ``ImplicitVolume`` saved by ``save_function`` (config from the file unless given)."""
    config = config or read_config(path)
    dev = resolve_device(device)
    model = Siren(SirenConfig.from_dict(config["network"]))
    with safe_open(str(path), framework="pt") as handle:
        state = {name: handle.get_tensor(name) for name in handle.keys()}  # noqa: SIM118
    model.load_state_dict(state, strict=True)
    model.to(dev).eval()
    grid = VolumeGrid(
        shape=tuple(config["grid"]["shape"]), voxel_size=tuple(config["grid"]["voxel_size"])
    )
    return ImplicitVolume(model, config["length_scale"], config["value_scale"], grid)
