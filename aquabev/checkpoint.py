"""Checkpoints: ``RUN/best.pt`` (selected on validation Visible IoU) and ``RUN/last.pt`` (resume).

Every checkpoint carries ``model_args`` (the model config, the shard's grid and polar spec and
the input size: enough to rebuild the network without the shards) and the full experiment
``config``, as nanoGPT does. ``last.pt`` adds optimizer, scheduler and loop state.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch

from uscenes_tools.config import GridConfig, PolarConfig
from uscenes_tools.errors import FormatError

from . import hparams
from .config import SHARED_KEYS, ExperimentConfig, ModelConfig
from .model.interface import BevModel
from .model.registry import build_model

FORMAT = "aquabev-checkpoint"
# 3: the hyper-parameters a variant owns in its own table ([model.voxformer], aquabev.hparams);
# 2: GroupNorm in the encoder's token projection (the weights of version 1 do not fit).
VERSION = 3
READS = (2, 3)


def model_args(cfg: ExperimentConfig, grid: GridConfig, polar: PolarConfig) -> dict[str, Any]:
    return {"model": cfg.model.to_dict(), "grid": dataclasses.asdict(grid),
            "polar": dataclasses.asdict(polar), "image_size": list(cfg.data.image_size)}


def upgrade_model_table(model: dict[str, Any], version: int) -> dict[str, Any]:
    """A checkpoint's ``[model]`` table (``model_args["model"]``, ``config["model"]``) in the
    layout of this code.

    Reads version 3 (this code's: the shared keys and the variant's own table) as it is, and
    version 2, whose flat table of 34 keys held every variant's hyper-parameters: the shared keys
    stay, the variant's own move into its table (renamed where ``hparams.FLAT_NAMES`` says:
    ``prior_threshold`` -> ``prior.threshold``), the other variants' are dropped (the network
    never read them). ``read_checkpoint`` refuses every other version.
    """
    if version != 2:
        return model
    section = hparams.section_of(model.get("variant", ModelConfig.variant))
    own = {f.name: model[hparams.flat_name(section, f.name)] for f in dataclasses.fields(hparams.SECTIONS[section])
           if hparams.flat_name(section, f.name) in model}
    return {**{k: v for k, v in model.items() if k in SHARED_KEYS}, section: own}


def save_checkpoint(path: Path, model: BevModel, cfg: ExperimentConfig, **extra: Any) -> None:
    """Write atomically (temp file + rename): a killed run never leaves a truncated file."""
    payload = {"format": FORMAT, "version": VERSION,
               "model_args": model_args(cfg, model.grid_spec, model.polar_spec),
               "config": cfg.to_dict(), "model": model.state_dict(), **extra}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


def read_checkpoint(path: Path, device: str | torch.device = "cpu") -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: checkpoint not found")
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # torch raises many types for a bad file
        raise FormatError(f"{path}: not a readable torch checkpoint ({exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise FormatError(f"{path}: not an {FORMAT} file")
    if payload.get("version") not in READS:
        raise FormatError(f"{path}: checkpoint version {payload.get('version')!r}, this code reads "
                          f"{', '.join(map(str, READS))}")
    return payload


def load_model(path: Path, device: str | torch.device = "cpu") -> tuple[BevModel, ExperimentConfig, dict[str, Any]]:
    """Rebuild the network of a checkpoint and load its weights (eval mode, on ``device``)."""
    payload = read_checkpoint(path, device)
    args, version = payload["model_args"], payload["version"]
    model_cfg = ModelConfig.from_dict(upgrade_model_table(args["model"], version))
    # The encoder's weights come from the checkpoint: never fetch pretrained ones again.
    model_cfg = dataclasses.replace(model_cfg, pretrained="none")
    model = build_model(model_cfg, GridConfig(**args["grid"]), PolarConfig(**args["polar"]),
                        tuple(args["image_size"]))
    try:
        model.load_state_dict(payload["model"])
    except RuntimeError as exc:  # the weights do not fit the network this code builds
        raise FormatError(f"{path}: weights do not match the {model_cfg.variant!r} network of this "
                          f"code ({str(exc).splitlines()[0]})") from exc
    config = payload["config"]
    cfg = ExperimentConfig.from_dict({**config, "model": upgrade_model_table(config["model"], version)})
    return model.to(device).eval(), cfg, payload
