"""The zoo sweep's catalogue: which models, built how, and which surgeries on each.

Every model comes from its library's own constructor with random weights (torchvision
``weights=None``, timm ``pretrained=False``, Hugging Face from a config): nothing downloads.
A ``Case`` is one surgery: two constructors (old, new), the inputs, the init mode. New units are
appended (classes, channels, tokens, wider layers), so the old function lives on the leading slice
of every new input and output: that is what the sweep's own comparison reads.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from onnx_surgery.converters.torchvision_shim import import_torchvision

Builder = Callable[[], torch.nn.Module]


@dataclass(frozen=True)
class Case:
    surgery: str                       # "classes +10", "in_chans 3->4", "2x clone", ...
    old: Builder
    new: Builder
    inputs: Callable[[int, bool], tuple]   # (seed, new?) -> example inputs of that model
    init: str = "preserve"
    input_names: tuple[str, ...] = ("image",)
    dynamic_axes: dict[str, dict[int, str]] | None = None
    atol: float = 1e-5
    old_key: str = ""                  # cases of one model with the same key share the old model's export


@dataclass(frozen=True)
class Model:
    zoo: str
    name: str
    cases: Callable[[bool], list[Case]]    # smoke? -> the surgeries
    note: str = ""                         # e.g. "2 of 32 layers"
    tags: frozenset[str] = field(default_factory=frozenset)


def images(size: int = 224, channels: tuple[int, int] = (3, 3)) -> Callable[[int, bool], tuple]:
    def make(seed: int, new: bool) -> tuple:
        g = torch.Generator().manual_seed(seed)
        return (torch.randn(2, channels[1] if new else channels[0], size, size, generator=g),)
    return make


def token_ids(vocab: int, seq: int = 8, extra: tuple[str, ...] = ()) -> Callable[[int, bool], tuple]:
    """Ids below the old vocabulary for both models (new tokens are new units)."""
    def make(seed: int, new: bool) -> tuple:
        ids = torch.from_numpy(np.random.default_rng(seed).integers(0, vocab, (2, seq)))
        return (ids,) * (1 + len(extra))
    return make


def seeded(build: Callable[[], torch.nn.Module], seed: int = 0) -> Builder:
    def make() -> torch.nn.Module:
        torch.manual_seed(seed)
        return trained_looking(build()).eval()
    return make


def trained_looking(module: torch.nn.Module) -> torch.nn.Module:
    """Noise on every parameter a constructor starts constant (torchvision's ViT starts its class token
    and its head at zero, norms at one): else the own comparison compares zeros with zeros and a
    parameter the surgery leaves behind goes unseen."""
    with torch.no_grad():
        for p in module.parameters():
            if p.numel() > 1 and bool((p == p.reshape(-1)[0]).all()):
                p.add_(torch.randn_like(p) * 0.05)
    return module


def widen_first_conv(module: torch.nn.Module, channels: int) -> torch.nn.Module:
    """The first Conv2d reading 3 channels, rebuilt to read ``channels`` (same name, fresh weights)."""
    for name, conv in module.named_modules():
        if isinstance(conv, torch.nn.Conv2d) and conv.in_channels == 3:
            parent = module.get_submodule(name.rpartition(".")[0]) if "." in name else module
            wide = torch.nn.Conv2d(channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                                   conv.dilation, conv.groups, conv.bias is not None, conv.padding_mode)
            setattr(parent, name.rpartition(".")[2], wide)
            return module
    raise ValueError(f"{type(module).__name__} has no Conv2d reading 3 channels")


# --------------------------------------------------------------------------- torchvision

# families with a width parameter: the next width, grown with --init clone
TV_WIDTH: dict[str, tuple[str, dict[str, Any], dict[str, Any]]] = {
    "resnet50": ("wide_resnet50_2", {}, {}),
    "mobilenet_v2": ("mobilenet_v2", {"width_mult": 1.0}, {"width_mult": 1.4}),
    "mnasnet0_5": ("mnasnet1_0", {}, {}),
    "shufflenet_v2_x0_5": ("shufflenet_v2_x1_0", {}, {}),
}
# run last: the largest models (minutes each on a loaded machine)
TV_HEAVY = ("vit_h_14", "regnet_y_128gf", "vit_l_16", "vit_l_32", "regnet_y_32gf", "regnet_x_32gf",
            "efficientnet_b7", "efficientnet_v2_l", "efficientnet_b6", "regnet_y_16gf", "regnet_x_16gf",
            "efficientnet_v2_m", "efficientnet_b5", "vgg19_bn", "vgg19", "vgg16_bn", "vgg16", "wide_resnet101_2",
            "resnext101_64x4d", "resnext101_32x8d", "swin_v2_b", "swin_b", "convnext_large", "convnext_base")
TV_SMOKE: dict[str, dict[str, Any]] = {"resnet18": {}, "mobilenet_v3_small": {"width_mult": 0.5}}


def _tv_build(name: str, **kw: Any) -> Builder:
    def make() -> torch.nn.Module:
        tv = import_torchvision()
        return tv.models.get_model(name, weights=None, **kw)
    return seeded(make)


def _tv_cases(name: str, smoke: bool) -> list[Case]:
    base: dict[str, Any] = dict(TV_SMOKE.get(name, {})) if smoke else {}
    if smoke and name == "resnet18":   # resnet18 at depth [1,1,1,1] is torchvision's ResNet class
        return _tv_resnet_smoke()
    size = 64 if smoke else 299 if name == "inception_v3" else 224
    cases = [
        Case("classes +10", _tv_build(name, **base), _tv_build(name, num_classes=1010, **base), images(size),
             old_key="base"),
        Case("channels 3->4", _tv_build(name, **base),
             seeded(lambda: widen_first_conv(_tv_build(name, **base)(), 4)), images(size, (3, 4)), old_key="base"),
    ]
    if name in TV_WIDTH:
        target, old_kw, new_kw = TV_WIDTH[name]
        cases.append(Case(f"width -> {target}{new_kw or ''}", _tv_build(name, **old_kw),
                          _tv_build(target, **new_kw), images(size), init="clone", atol=1e-4))
    if name.startswith("vit_"):
        cases.append(Case("hidden_dim, mlp_dim x2", _tv_vit(name, 1), _tv_vit(name, 2), images(size),
                          init="clone", atol=1e-4))
    return cases


def _tv_vit(name: str, factor: int) -> Builder:
    def make() -> torch.nn.Module:
        tv = import_torchvision()
        ref = tv.models.get_model(name, weights=None)
        return tv.models.VisionTransformer(image_size=ref.image_size, patch_size=ref.patch_size,
                                           num_layers=len(ref.encoder.layers), num_heads=ref.encoder.layers[0]
                                           .self_attention.num_heads * factor, hidden_dim=ref.hidden_dim * factor,
                                           mlp_dim=ref.mlp_dim * factor)
    return seeded(make)


def _tv_resnet_smoke() -> list[Case]:
    def resnet(classes: int = 1000, channels: int = 3) -> Builder:
        def make() -> torch.nn.Module:
            tv = import_torchvision()
            m = tv.models.ResNet(tv.models.resnet.BasicBlock, [1, 1, 1, 1], num_classes=classes)
            return widen_first_conv(m, channels) if channels != 3 else m
        return seeded(make)
    return [Case("classes +10", resnet(), resnet(classes=1010), images(64), old_key="base"),
            Case("channels 3->4", resnet(), resnet(channels=4), images(64, (3, 4)), old_key="base")]


def torchvision_models(smoke: bool) -> list[Model]:
    if smoke:
        names = list(TV_SMOKE)
    else:
        tv = import_torchvision()
        listed = tv.models.list_models(module=tv.models)
        names = [n for n in listed if n not in TV_HEAVY] + [n for n in TV_HEAVY if n in listed]
    note = {"resnet18": "smoke: BasicBlock depth [1,1,1,1], 64x64 input",
            "mobilenet_v3_small": "smoke: width_mult 0.5, 64x64 input"} if smoke else {}
    return [Model("torchvision", n, lambda s, n=n: _tv_cases(n, s), note.get(n, "")) for n in names]


# --------------------------------------------------------------------------- timm

TIMM = ("resnet50", "efficientnet_b0", "convnext_tiny", "vit_small_patch16_224", "deit_small_patch16_224",
        "swin_tiny_patch4_window7_224", "regnety_016", "mobilenetv3_large_100", "beit_base_patch16_224",
        "eva02_tiny_patch14_224", "maxvit_tiny_tf_224", "coatnet_0_rw_224", "resnext50_32x4d", "densenet121",
        "inception_v3", "mobilenetv2_100", "tf_efficientnetv2_s", "convnextv2_atto", "regnetx_016", "dla34",
        "cspresnet50", "ghostnet_100", "mixnet_s", "rexnet_100", "levit_128s", "poolformer_s12", "pvt_v2_b0",
        "mobilevit_s", "edgenext_small", "fastvit_t8", "deit3_small_patch16_224", "seresnet50", "caformer_s18",
        "xcit_nano_12_p16_224", "twins_pcpvt_small", "res2net50_26w_4s", "hrnet_w18_small", "repvgg_a0")
TIMM_SMOKE = ("resnet18",)


def _timm_build(name: str, smoke: bool, **kw: Any) -> Builder:
    def make() -> torch.nn.Module:
        import_torchvision()
        import timm
        extra = {"layers": [1, 1, 1, 1]} if smoke and name == "resnet18" else {}
        return timm.create_model(name, pretrained=False, **extra, **kw)
    return seeded(make)


def _timm_cases(name: str, smoke: bool) -> list[Case]:
    import_torchvision()
    import timm
    cfg = timm.models.get_pretrained_cfg(name)
    size = 64 if smoke else (cfg.input_size[-1] if cfg is not None else 224)
    return [Case("classes +10", _timm_build(name, smoke), _timm_build(name, smoke, num_classes=1010), images(size),
                 old_key="base"),
            Case("in_chans 3->4", _timm_build(name, smoke), _timm_build(name, smoke, in_chans=4),
                 images(size, (3, 4)), old_key="base")]


def timm_models(smoke: bool) -> list[Model]:
    names = TIMM_SMOKE if smoke else TIMM
    note = "smoke: depth [1,1,1,1], 64x64 input" if smoke else ""
    return [Model("timm", n, lambda s, n=n: _timm_cases(n, s), note) for n in names]
