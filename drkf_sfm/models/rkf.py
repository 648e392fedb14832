"""Rotated Kernel Fusion (RKF) convolution and its re-parameterization into one kernel.

An RKF layer holds a single kernel W and computes ``sum_n a_n * conv(x, rot_n(W)) + b`` with
``theta_n = 2*pi*n/N``. Convolution is linear in the kernel, so this equals
``conv(x, sum_n a_n * rot_n(W)) + b``: the branches fold into one ordinary kernel of the same
shape (``fused_weight``), which is what ``to_conv`` ships and what the training forward uses
by default (same outputs and gradients as the N explicit branches, N times cheaper).

Rotations by multiples of 90 degrees are exact (``torch.rot90``). Other angles (N = 8, 16)
resample the kernel bilinearly on its own k x k grid, which is only approximate: a 3x3 grid
cannot represent a 45-degree rotated kernel exactly and the corners are blurred.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

FUSIONS = ("sum", "learned")


def rotate_kernel(weight: torch.Tensor, theta: float) -> torch.Tensor:
    """Rotate kernels (..., k, k) counter-clockwise by ``theta`` radians on their own grid.

    Exact for multiples of pi/2 (torch.rot90), bilinear otherwise (zeros outside the grid).
    """
    quarter = theta / (math.pi / 2)
    if abs(quarter - round(quarter)) < 1e-9:
        return torch.rot90(weight, int(round(quarter)) % 4, dims=(-2, -1))
    k_h, k_w = weight.shape[-2:]
    flat = weight.reshape(-1, 1, k_h, k_w)
    c, s = math.cos(theta), math.sin(theta)
    # grid_sample maps output coords to input coords: use the inverse rotation. The sign of
    # the sine matches torch.rot90 (dims=(-2, -1)), which turns the first row to the left column.
    affine = torch.tensor([[c, -s, 0.0], [s, c, 0.0]], dtype=weight.dtype, device=weight.device)
    grid = F.affine_grid(affine[None].expand(flat.shape[0], 2, 3), list(flat.shape), align_corners=True)
    out = F.grid_sample(flat, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.reshape(weight.shape)


class RKFConv2d(nn.Module):
    """Convolution whose kernel is fused over N rotated copies of itself.

    Args:
        fusion: ``"sum"`` (the paper: all branches weighted 1) or ``"learned"`` (one weight per
            branch and output channel; still linear, still foldable).
        fusion_init: initial branch weights for ``"learned"``: ``"equal"`` (1/N each) or
            ``"asym"`` (1 for the upright branch, 0.1 for the others), see README (training).
        explicit: run the N branches separately (for the equivalence test and timing);
            the default folds the kernels first.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 1,
        padding: int | None = None,
        bias: bool = True,
        n_rot: int = 4,
        fusion: str = "sum",
        fusion_init: str = "asym",
        explicit: bool = False,
    ):
        super().__init__()
        if fusion not in FUSIONS:
            raise ValueError(f"fusion must be one of {FUSIONS}, got {fusion!r}")
        if n_rot < 1:
            raise ValueError("n_rot must be >= 1")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride = kernel_size, stride
        self.padding = (kernel_size - 1) // 2 if padding is None else padding
        self.n_rot, self.fusion, self.explicit = n_rot, fusion, explicit
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        nn.init.kaiming_normal_(self.weight, mode="fan_out", nonlinearity="relu")
        if fusion == "learned":
            if fusion_init == "equal":
                init = torch.full((n_rot,), 1.0 / n_rot)
            elif fusion_init == "asym":
                init = torch.full((n_rot,), 0.1)
                init[0] = 1.0
            else:
                raise ValueError(f"unknown fusion_init {fusion_init!r}")
            self.branch_weight = nn.Parameter(init.repeat(out_channels, 1))  # (C_out, N)
        else:
            self.register_parameter("branch_weight", None)
            # Sum of N unit branches: rescale the init so activations keep their variance.
            with torch.no_grad():
                self.weight.mul_(1.0 / math.sqrt(n_rot))

    @property
    def thetas(self) -> list[float]:
        return [2 * math.pi * n / self.n_rot for n in range(self.n_rot)]

    def rotated_kernels(self) -> torch.Tensor:
        """(N, C_out, C_in, k, k): the kernel rotated by each theta_n, branch weights applied."""
        kernels = torch.stack([rotate_kernel(self.weight, t) for t in self.thetas])
        if self.branch_weight is not None:
            kernels = kernels * self.branch_weight.t()[:, :, None, None, None]
        return kernels

    def fused_weight(self) -> torch.Tensor:
        """The single folded kernel (C_out, C_in, k, k)."""
        return self.rotated_kernels().sum(0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.explicit:
            return F.conv2d(x, self.fused_weight(), self.bias, self.stride, self.padding)
        out = None
        for kernel in self.rotated_kernels():
            y = F.conv2d(x, kernel, None, self.stride, self.padding)
            out = y if out is None else out + y
        return out if self.bias is None else out + self.bias[None, :, None, None]

    @torch.no_grad()
    def to_conv(self) -> nn.Conv2d:
        """A plain ``nn.Conv2d`` with the folded kernel: identical outputs, 1/N of the work."""
        conv = nn.Conv2d(self.in_channels, self.out_channels, self.kernel_size, self.stride,
                         self.padding, bias=self.bias is not None)
        conv = conv.to(self.weight.device, self.weight.dtype)
        conv.weight.copy_(self.fused_weight())
        if self.bias is not None:
            conv.bias.copy_(self.bias)
        return conv

    fuse = to_conv

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"stride={self.stride}, padding={self.padding}, n_rot={self.n_rot}, "
                f"fusion={self.fusion}, explicit={self.explicit}")


def deploy_rkf(module: nn.Module) -> nn.Module:
    """Replace every RKFConv2d inside ``module`` (in place) by its folded ``nn.Conv2d``."""
    for name, child in list(module.named_children()):
        if isinstance(child, RKFConv2d):
            setattr(module, name, child.to_conv())
        else:
            deploy_rkf(child)
    return module


def set_explicit(module: nn.Module, explicit: bool) -> nn.Module:
    """Switch every RKF layer between the folded and the explicit N-branch forward."""
    for m in module.modules():
        if isinstance(m, RKFConv2d):
            m.explicit = explicit
    return module
