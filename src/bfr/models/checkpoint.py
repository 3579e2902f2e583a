"""Host checkpoints: ``host.safetensors`` (every parameter and persistent buffer, BatchNorm
statistics included) plus ``host.json`` (the ``HostConfig`` and provenance: seed, command, epoch,
metrics). No pickle anywhere."""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

from safetensors.torch import load as load_safetensors

from bfr.data._io import atomic_write_bytes, atomic_write_text, check_fits, read_json, state_dict_bytes
from bfr.models.base import FusionHost, HostConfig
from bfr.models.registry import HOSTS
from bfr.zoo import model_folder

log = logging.getLogger(__name__)

WEIGHTS = "host.safetensors"
CONFIG = "host.json"


def build_host(config: HostConfig) -> FusionHost:
    """The host class named by ``config.model``, freshly initialized."""
    if config.model not in HOSTS:
        raise ValueError(f"unknown host model {config.model!r}; valid: {', '.join(HOSTS)}")
    return HOSTS[config.model](config)


def save_host(host: FusionHost, directory: str | os.PathLike, **provenance: Any) -> Path:
    """Write ``host.safetensors`` and ``host.json`` (config + ``provenance``) atomically."""
    directory = Path(directory)
    atomic_write_bytes(directory / WEIGHTS, state_dict_bytes(host))
    meta = {"config": host.config.to_dict(), **provenance}
    atomic_write_text(directory / CONFIG, json.dumps(meta, indent=2, sort_keys=True) + "\n")
    log.debug("saved %s host to %s", host.config.model, directory)
    return directory


def read_host_meta(directory: str | os.PathLike) -> dict[str, Any]:
    """The parsed ``host.json`` of a checkpoint folder, or of a shipped host by name (``bfr models``; clear
    errors for missing / broken files)."""
    directory = model_folder(directory, "host")
    path = directory / CONFIG
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no host config (is {directory} a host checkpoint folder?)")
    meta = read_json(path, "host config")
    if not isinstance(meta, dict) or not isinstance(meta.get("config"), dict):
        raise ValueError(f"{path}: missing field 'config' (an object of HostConfig fields)")
    return meta


def load_host(directory: str | os.PathLike) -> FusionHost:
    """Rebuild a host from ``host.json`` and load ``host.safetensors`` strictly; returned in eval mode.
    ``directory`` is a host checkpoint folder or the name of a shipped host (``"pointfusion"``; ``bfr models``
    lists them, :func:`bfr.zoo.model_folder`). The config is checked (types, ranges) and built on the meta
    device first, against the tensor shapes in the weights' header, so a config that does not fit the
    weights allocates nothing."""
    directory = model_folder(directory, "host")
    meta = read_host_meta(directory)
    config_path, path = directory / CONFIG, directory / WEIGHTS
    try:
        config = HostConfig.from_dict(meta["config"])
    except ValueError as e:
        raise ValueError(f"{config_path}: {e}") from None
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing host weights")
    check_fits(lambda: build_host(config).state_dict(), path, config_path)
    host = build_host(config)
    try:
        state = load_safetensors(path.read_bytes())
    except Exception as e:  # safetensors raises its own error types for truncated headers / data
        raise ValueError(f"{path}: not a readable safetensors file ({e})") from None
    host.load_state_dict(state)  # strict: check_shapes matched the names and shapes
    log.info("loaded %s host (%d parameters) from %s", host.config.model,
             sum(p.numel() for p in host.parameters()), directory)
    return host.eval()
