"""Build VSCDNet from a model folder (``model.json`` + ``weights.pt``) or from settings.

``model.json`` names the encoder (``segmenter``: the frozen ONNX encoder file in the folder, the
bundled default; ``small`` with its sizes, trained with the model; ``sam_vit_b`` with the path of
the official checkpoint) and the head settings; ``weights.pt`` holds every trained tensor (frozen
encoders are read from their own files, not copied)."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from annotator.errors import InputError
from vscd_model.modeling.sam_encoder import SamViTEncoder
from vscd_model.modeling.segmenter_encoder import SegmenterEncoder
from vscd_model.modeling.small_encoder import SmallConvEncoder
from vscd_model.modeling.vscdnet import HeadConf, Switches, VSCDNet

BUNDLED_DIR = Path(__file__).parent / "bundled"
SHIPPED = {"bundled": BUNDLED_DIR,  # the default: trained on generated pairs only
           "bundled-real": Path(__file__).parent / "bundled_real"}  # continued on real images (non-commercial)
WEIGHTS, CARD = "weights.pt", "model.json"


def _segmenter_encoder(spec: dict, root: Path | None) -> torch.nn.Module:
    path = Path(spec["onnx"])
    path = path if path.is_absolute() or root is None else root / path
    if not path.is_file():
        raise InputError(f"{path}: the model's encoder file is missing; copy the whole model folder")
    return SegmenterEncoder(path, spec["input_size"], spec["scale"])


encoder_registry = {  # model.json's encoder name -> builder(spec, model folder), as SAM's sam_model_registry
    "segmenter": _segmenter_encoder,
    "small": lambda spec, root: SmallConvEncoder(spec["embed_dim"], tuple(spec["widths"]), spec["input_size"]),
    "sam_vit_b": lambda spec, root: SamViTEncoder.from_checkpoint(spec["checkpoint"], spec.get("input_size", 1024)),
}


def build_encoder(spec: dict, root: Path | None = None) -> torch.nn.Module:
    """The encoder a model.json describes; relative files are looked up in the model folder ``root``."""
    if spec["name"] not in encoder_registry:
        raise InputError(f"unknown encoder {spec['name']!r}; choose one of {sorted(encoder_registry)}")
    return encoder_registry[spec["name"]](spec, root)


def build_model(model_conf: dict, switches: Switches = Switches(), root: Path | None = None) -> VSCDNet:
    return VSCDNet(build_encoder(model_conf["encoder"], root), HeadConf.from_dict(model_conf.get("heads", {})),
                   switches)


def trainable_state(model: VSCDNet) -> dict:
    frozen = model.encoder.frozen
    return {k: v for k, v in model.state_dict().items() if not (frozen and k.startswith("encoder."))}


def mask_settings(info: dict) -> tuple[float, float]:
    """The threshold and minimum region size a model.json was calibrated with (0.5, 0 if none)."""
    return info.get("threshold", 0.5), info.get("min_area", 0.0)


def model_dir(spec: str | Path) -> Path:
    """The folder of a shipped model's name (``SHIPPED``) or of a path."""
    return SHIPPED.get(str(spec), Path(spec))


def require_model_folder(spec: str | Path) -> Path:
    """The model folder ``spec`` names, refused at once when it lacks model.json or weights.pt."""
    root = model_dir(spec)
    if not (root / CARD).is_file() or not (root / WEIGHTS).is_file():
        raise InputError(f"{root}: not a VSCDNet model folder (needs {CARD} and {WEIGHTS}); pass 'bundled', "
                         "'bundled-real' or a folder written by 'annotate train model'")
    return root


def load_model(spec: str | Path = "bundled", switches: Switches = Switches()) -> tuple[VSCDNet, dict]:
    """The model in eval mode and its model.json."""
    root = require_model_folder(spec)
    card, weights = root / CARD, root / WEIGHTS
    try:
        info = json.loads(card.read_text())
        model = build_model(info["model"], switches, root)
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(f"{card}: malformed model description ({e})") from None
    try:
        state = torch.load(weights, map_location="cpu", weights_only=True)
    except Exception as e:
        raise InputError(f"{weights}: not a readable weights file ({type(e).__name__}); "
                         "retrain or re-copy it") from None
    expected = trainable_state(model)
    missing = sorted(set(expected) - set(state))
    wrong = sorted(k for k in set(expected) & set(state) if state[k].shape != expected[k].shape)
    unexpected = sorted(set(state) - set(expected))
    if missing or wrong or unexpected:
        raise InputError(f"{weights}: tensors do not fit {card} (missing {missing[:2]}, wrong shapes {wrong[:2]}, "
                         f"unexpected {unexpected[:2]}); use the model.json it was trained with")
    model.load_state_dict(state, strict=False)
    return model.eval(), info
