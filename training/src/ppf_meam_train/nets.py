"""Edge networks of the down / flat / up-convolution family (Simo-Serra et al., SIGGRAPH 2016).

Every network maps a gray image ``(N, 1, H, W)`` float32 in [0, 1] to an edge probability map of
the same shape. ``H`` and ``W`` must be multiples of the network's :attr:`stride` (pad before,
crop after: :func:`pad_to_stride`). ``forward`` returns probabilities (sigmoid applied, as an
export in the ``probability`` layout does); ``logits`` returns the pre-sigmoid map, which the losses use for
numerically stable cross-entropy; ``block_logits`` the logits before the last depth-to-space,
which the exported model leaves to the runtime (a full-resolution transpose of floats costs
onnxruntime more than binarising the blocks costs the runtime).

Variants (:data:`VARIANTS`):

``paper``
    The 23-convolution layout of "Learning to simplify": three stride-2 down-convolutions
    (48 ... 256 channels), flat 3x3 convolutions up to 1024 channels at 1/8 resolution, three
    transposed ("1/2-stride") up-convolutions, batch normalisation and ReLU after every layer but
    the last. 44.8 M parameters, about 1.2 TMAC per 1280 x 1024 frame: a GPU model.
``compact`` (default)
    For CPUs: a stride-4 down-convolution stem, 3x3 flat convolutions at 1/4 and 1/8 resolution
    (16-32 channels), pixel-shuffle (depth-to-space) up steps and no full-resolution feature map.
    The stem's response is divided by the local mean brightness (a ~36 px window), so a darker
    exposure of the same scene gives nearly the same features; the log of that brightness is
    fed back as one more feature so the net can still tell shadow from light.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["VARIANTS", "CompactNet", "EdgeNet", "PaperNet", "build_net", "count_parameters", "pad_to_stride"]


class EdgeNet(nn.Module):
    """Base class: ``stride``, ``variant`` and the keyword arguments that rebuild the net."""

    variant: str = ""
    stride: int = 1
    #: The block size of the depth-to-space that ends :meth:`logits` (1: none): the export
    #: may leave it to the runtime (see :meth:`block_logits`).
    out_block: int = 1

    def __init__(self) -> None:
        super().__init__()
        self._config: dict[str, Any] = {}

    def config(self) -> dict[str, Any]:
        """Keyword arguments that rebuild this network with :func:`build_net`."""
        return {"variant": self.variant, **self._config}

    def block_logits(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        """The logits before the last depth-to-space: ``(N, out_block ** 2, H / out_block,
        W / out_block)``, channel ``dy * out_block + dx`` holding the pixel ``(dy, dx)`` of each
        cell (``pixel_shuffle`` / ONNX DepthToSpace mode CRD)."""
        raise NotImplementedError

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        z = self.block_logits(x)
        return F.pixel_shuffle(z, self.out_block) if self.out_block > 1 else z

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(x))


def _cbr(cin: int, cout: int, k: int, stride: int = 1) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


def _up(cin: int, cout: int) -> list[nn.Module]:
    return [nn.ConvTranspose2d(cin, cout, 4, 2, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


class PaperNet(EdgeNet):
    """The 23-layer net of Simo-Serra et al. 2016 (stride 8), sigmoid output."""

    variant = "paper"
    stride = 8

    def __init__(self) -> None:
        super().__init__()
        layers: list[nn.Module] = [
            *_cbr(1, 48, 5, 2), *_cbr(48, 128, 3), *_cbr(128, 128, 3),
            *_cbr(128, 256, 3, 2), *_cbr(256, 256, 3), *_cbr(256, 256, 3),
            *_cbr(256, 256, 3, 2), *_cbr(256, 512, 3), *_cbr(512, 1024, 3), *_cbr(1024, 1024, 3),
            *_cbr(1024, 1024, 3), *_cbr(1024, 1024, 3), *_cbr(1024, 512, 3), *_cbr(512, 256, 3),
            *_up(256, 256), *_cbr(256, 256, 3), *_cbr(256, 128, 3),
            *_up(128, 128), *_cbr(128, 128, 3), *_cbr(128, 48, 3),
            *_up(48, 48), *_cbr(48, 24, 3),
            nn.Conv2d(24, 1, 3, 1, 1),
        ]
        self.body = nn.Sequential(*layers)

    def block_logits(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


class CompactNet(EdgeNet):
    """CPU edge net, stride 8: 1/4-resolution stem, flat convs at 1/4 and 1/8, pixel-shuffle up.

    Layout: stem (8x8 conv, stride 4) -> ``pre4`` 3x3 flat convs at 1/4 -> 3x3 down conv
    (stride 2) -> ``flat8`` 3x3 flat convs at 1/8 -> 1x1 conv + depth-to-space (x2) added to the
    1/4 features -> ``flat4`` 3x3 flat convs at 1/4 -> ``head_kernel`` conv to 16 channels +
    depth-to-space (x4) -> full-resolution logits. ReLU after every conv but the last.

    Parameters
    ----------
    width, width8:
        Channels at 1/4 and 1/8 resolution.
    pre4, flat8, flat4:
        Numbers of 3x3 flat convolutions (see the layout).
    head_kernel:
        Kernel of the last conv (1 or 3).
    local_norm:
        Divide the stem response by the local mean brightness (see the module docstring).
    """

    variant = "compact"
    stride = 8
    out_block = 4

    def __init__(self, *, width: int = 16, width8: int = 24, pre4: int = 0, flat8: int = 2, flat4: int = 1, head_kernel: int = 1, local_norm: bool = True) -> None:
        super().__init__()
        if width < 1 or width8 < 1 or min(pre4, flat8, flat4) < 0 or head_kernel not in (1, 3):
            raise ValueError(
                f"`width`, `width8` must be >= 1, `pre4`, `flat8`, `flat4` >= 0 and `head_kernel` 1 or 3; got {width}, {width8}, {pre4}, {flat8}, {flat4}, {head_kernel}"
            )
        self._config = {"width": width, "width8": width8, "pre4": pre4, "flat8": flat8, "flat4": flat4, "head_kernel": head_kernel, "local_norm": local_norm}
        c4, c8 = width, width8
        self.local_norm = local_norm
        # Stride-4 "down" stem: an 8x8 window every 4 px (overlapping, so no 4x4 block seams).
        self.stem = nn.Conv2d(1, c4, 8, 4, 2, bias=not local_norm)
        if local_norm:
            # Per-channel gain on 1 / brightness and a term in log brightness, as 1x1 convs of a
            # one-channel map: cheap, and onnxruntime keeps the whole chain in its blocked layout.
            self.gain = nn.Conv2d(1, c4, 1, bias=False)
            self.level = nn.Conv2d(1, c4, 1)
            with torch.no_grad():
                self.gain.weight.fill_(1.0)
                self.level.weight.zero_()
                self.level.bias.zero_()
        self.pre4 = _flat(c4, pre4)
        self.down8 = nn.Sequential(nn.Conv2d(c4, c8, 3, 2, 1), nn.ReLU(inplace=True))
        self.flat8 = _flat(c8, flat8)
        self.up4 = nn.Conv2d(c8, 4 * c4, 1)  # "up": 1x1 conv to 4x the channels, depth-to-space by 2
        self.flat4 = _flat(c4, flat4)
        self.head = nn.Conv2d(c4, 16, head_kernel, 1, head_kernel // 2)  # 16 = 4 x 4 pixels per 1/4 cell

    def block_logits(self, x: torch.Tensor) -> torch.Tensor:
        f = self.stem(x)
        if self.local_norm:
            # Local mean brightness at 1/4 resolution over 9x9 cells (36 px); borders averaged
            # over the inside only, so a crop and the full frame see the same statistic.
            m = F.avg_pool2d(F.avg_pool2d(x, 4, 4), 9, 1, 4, count_include_pad=False) + 1.0 / 255.0
            f = f * self.gain(1.0 / m) + self.level(torch.log(m))
        f4 = self.pre4(F.relu(f))
        f8 = self.flat8(self.down8(f4))
        f4 = F.relu(f4 + self._up(f8))  # skip from the 1/4 level: sharper edges
        f4 = self.flat4(f4)
        return self.head(f4)  # 16 = 4 x 4 pixels per 1/4 cell, shuffled by `logits`


    def _up(self, f8: torch.Tensor) -> torch.Tensor:
        """``pixel_shuffle(up4(f8), 2)``, computed as the same sum in one transposed conv:
        onnxruntime's DepthToSpace is a slow transpose outside its blocked layout (about a
        tenth of the network's time). The 1x1 conv's bias differs per pixel of the 2 x 2 cell,
        so it enters as the weights of one more input channel of ones."""
        ones = f8[:, :1] * 0 + 1
        return F.conv_transpose2d(torch.cat([f8, ones], 1), self.up_transposed(self.up4.weight, self.up4.bias), stride=2)

    #: The name of :meth:`up_transposed`'s weights in an exported model (the exporter folds
    #: them into one initializer; :func:`~ppf_meam_train.export.load_onnx_net` unfolds them).
    UP_TRANSPOSED = "up4.transposed"

    @staticmethod
    def up_transposed(weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """The transposed conv's weights ``(c8 + 1, c4, 2, 2)`` of the up step's 1x1 conv
        (``weight`` ``(4 c4, c8, 1, 1)``, ``bias`` ``(4 c4,)``): channel ``c * 4 + dy * 2 + dx``
        of the 1x1 conv is the pixel ``(dy, dx)`` of channel ``c``; the bias is the last input's."""
        w = torch.cat([weight[:, :, 0, 0], bias[:, None]], 1)  # (4 c4, c8 + 1)
        return w.t().reshape(w.shape[1], weight.shape[0] // 4, 2, 2)

    @staticmethod
    def up_of_transposed(transposed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The inverse of :meth:`up_transposed`: the 1x1 conv's weight and bias."""
        w = transposed.reshape(transposed.shape[0], -1).t()  # (4 c4, c8 + 1)
        return w[:, :-1, None, None].contiguous(), w[:, -1].contiguous()


def _flat(c: int, n: int) -> nn.Sequential:
    return nn.Sequential(*[m for _ in range(n) for m in (nn.Conv2d(c, c, 3, 1, 1), nn.ReLU(inplace=True))])


VARIANTS: dict[str, type[EdgeNet]] = {"paper": PaperNet, "compact": CompactNet}


def build_net(variant: str = "compact", **kwargs: Any) -> EdgeNet:
    """A network by variant name (``"compact"`` or ``"paper"``) with its keyword arguments."""
    try:
        cls = VARIANTS[variant]
    except KeyError:
        raise ValueError(f"`variant` must be one of {sorted(VARIANTS)}, got {variant!r}") from None
    return cls(**kwargs)


def pad_to_stride(x: torch.Tensor, stride: int) -> tuple[torch.Tensor, tuple[int, int]]:
    """Pad ``(N, C, H, W)`` at the bottom / right (edge replication) to multiples of ``stride``;
    returns the padded tensor and the original ``(H, W)`` to crop back to."""
    h, w = x.shape[-2:]
    ph, pw = (-h) % stride, (-w) % stride
    if ph or pw:
        x = F.pad(x, (0, pw, 0, ph), mode="replicate")
    return x, (h, w)


def count_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


def macs_per_pixel(net: EdgeNet) -> float:
    """Multiply-accumulates per input pixel of the convolutions (a rough cost figure)."""
    total = 0.0
    hooks = []

    def hook(mod: nn.Module, inp: tuple[torch.Tensor, ...], out: torch.Tensor) -> None:
        nonlocal total
        w = mod.weight
        if isinstance(mod, nn.ConvTranspose2d):
            total += inp[0].numel() * w.shape[1] * w.shape[2] * w.shape[3]
        else:
            total += out.numel() * w.shape[1] * w.shape[2] * w.shape[3]

    for m in net.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
            hooks.append(m.register_forward_hook(hook))
    s = 8 * net.stride
    with torch.no_grad():
        net.eval()(torch.zeros(1, 1, s, s))
    for h in hooks:
        h.remove()
    return total / (s * s) if not math.isnan(total) else total
