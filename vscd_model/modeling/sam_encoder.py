"""SAM ViT-B as a frozen frame encoder (the paper's backbone), from the official checkpoint.

Patch tokens are the output of the last transformer block (64×64×768 at 1024², SAM's neck is
unused, as in the paper). The model class is the official ``segment_anything`` one; other
input sizes interpolate the absolute position embedding (SAM's relative positions already
interpolate).
"""

from __future__ import annotations

import importlib
import importlib.machinery
import importlib.util
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from annotator.errors import InputError

VIT_B = {"embed_dim": 768, "depth": 12, "num_heads": 12, "global_attn_indexes": (2, 5, 8, 11)}
PREFIX = "image_encoder."


PACKAGE = "vscd_model._segment_anything"  # our private name for the installed segment_anything folder


def segment_anything_module(name: str):
    """A module of the installed ``segment_anything`` (e.g. "modeling", "build_sam"), imported
    under a private package name whose ``__init__`` is not run: the package's top level needs
    torchvision (not installable beside this project's CPU torch pin) for code we do not use.
    The real ``segment_anything`` name stays untouched for any other importer."""
    if PACKAGE not in sys.modules:
        found = importlib.util.find_spec("segment_anything")  # locates the folder without importing it
        if found is None:
            raise InputError("SAM encoders need the segment-anything package (pip install segment-anything)")
        spec = importlib.machinery.ModuleSpec(PACKAGE, None, is_package=True)
        spec.submodule_search_locations = list(found.submodule_search_locations)
        sys.modules[PACKAGE] = importlib.util.module_from_spec(spec)
    return importlib.import_module(f"{PACKAGE}.{name}")


def build_vit_b() -> nn.Module:
    """SAM's ViT-B image encoder with the official hyper-parameters (random weights)."""
    modeling = segment_anything_module("modeling")
    return modeling.ImageEncoderViT(
        depth=VIT_B["depth"], embed_dim=VIT_B["embed_dim"], img_size=1024, mlp_ratio=4,
        norm_layer=lambda d: nn.LayerNorm(d, eps=1e-6), num_heads=VIT_B["num_heads"], patch_size=16,
        qkv_bias=True, use_rel_pos=True, global_attn_indexes=VIT_B["global_attn_indexes"], window_size=14,
        out_chans=256)


class SamViTEncoder(nn.Module):
    """(B, 3, S, S) normalised images → (B, 768, S/16, S/16) frozen ViT-B patch tokens."""

    stride = 16
    frozen = True

    def __init__(self, vit: nn.Module, input_size: int = 1024):
        super().__init__()
        self.vit, self.input_size, self.embed_dim = vit, input_size, VIT_B["embed_dim"]
        self.vit.requires_grad_(False)

    @classmethod
    def from_checkpoint(cls, path: str | Path, input_size: int = 1024) -> "SamViTEncoder":
        """Load ``sam_vit_b_01ec64.pth`` (or any state dict in its key layout)."""
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: no such SAM checkpoint; pass the path of sam_vit_b_01ec64.pth")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:
            raise InputError(f"{path}: not a readable PyTorch checkpoint ({type(e).__name__}); "
                             "pass SAM's official sam_vit_b_01ec64.pth") from None
        enc = {k[len(PREFIX):]: v for k, v in state.items() if k.startswith(PREFIX)} if isinstance(state, dict) else {}
        vit = build_vit_b()
        expected = vit.state_dict()
        missing = sorted(set(expected) - set(enc))
        wrong = sorted(k for k in set(expected) & set(enc) if enc[k].shape != expected[k].shape)
        if missing or wrong:
            what = f"missing {missing[:3]}" if missing else f"wrong shapes for {wrong[:3]}"
            more = " ..." if len(missing or wrong) > 3 else ""
            raise InputError(f"{path}: not a SAM ViT-B checkpoint ({what}{more}); "
                             "expected the key layout of sam_vit_b_01ec64.pth (image_encoder.*)")
        vit.load_state_dict({k: enc[k] for k in expected})
        return cls(vit, input_size).eval()

    def train(self, mode: bool = True) -> "SamViTEncoder":
        super().train(mode)
        self.vit.eval()  # frozen: never in training mode
        return self

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        vit = self.vit
        with torch.no_grad():
            x = vit.patch_embed(images)  # (B, h, w, C)
            pos = vit.pos_embed
            if pos.shape[1:3] != x.shape[1:3]:
                pos = F.interpolate(pos.permute(0, 3, 1, 2), size=x.shape[1:3], mode="bicubic",
                                    align_corners=False).permute(0, 2, 3, 1)
            x = x + pos
            for block in vit.blocks:
                x = block(x)
        return x.permute(0, 3, 1, 2).contiguous()
