"""Convolutions as matrix products, with pre-packed weights, for CPU inference.

The two products themselves, :func:`conv1d_as_matmul` and :func:`conv_transpose1d_as_matmul`, also
run the large convolutions of a CPU training step (:mod:`lerobot_attention_dp3.training`).

Private torch operators used here (checked with torch 2.7-2.11, the versions ``pyproject.toml``
allows): ``torch.ops.mkl._mkl_reorder_linear_weight`` and ``torch.ops.mkl._mkl_linear`` (MKL's packed
float32 GEMM, x86 wheels), ``torch.ops.mkldnn._reorder_linear_weight``,
``torch.ops.mkldnn._linear_pointwise`` and ``torch.ops.mkldnn._is_mkldnn_bf16_supported`` (oneDNN's packed
float32 and bfloat16 GEMMs), and ``Tensor._version`` (to notice in-place weight updates). Each operator
is looked up with ``hasattr`` when this module is imported; where one is missing (ARM, macOS, a torch
that renamed it) :data:`PACKED_GEMMS` lacks that entry and the layers fall back to
``nn.functional.linear``, which is the same product without the packed weight. A compiled copy reaches
the packed products through one operator of this package, :func:`packed_linear` (public
``torch.library``), so inductor fuses the small operations around them and leaves the products to the
GEMM the first chunk timed fastest.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor, nn

# oneDNN lays a packed weight out for the row count it is told. Laid out for fewer than 16 rows, a
# float32 product measured up to 1.7x slower at the U-Net's 4 and 8 rows on an AMD EPYC (a 2048 x 10240
# weight at 4 rows: 5.0 ms laid out for 4, 3.0 ms for 16), and bfloat16 no faster.
ONEDNN_PACK_MIN_ROWS = 16


class PackedGemm(NamedTuple):
    """A matrix product with a pre-packed weight: ``pack(weight (N, K), rows) -> packed`` once per weight
    and row count, then ``product(rows (M, K), packed, weight, bias (N,) | None) -> (M, N)`` per call."""

    pack: Callable[[Tensor, int], Tensor]
    product: Callable[[Tensor, Tensor, Tensor, Tensor | None], Tensor]


def _mkl_pack(weight: Tensor, rows: int) -> Tensor:
    return torch.ops.mkl._mkl_reorder_linear_weight(weight, rows)


def _mkl_product(rows: Tensor, packed: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    return torch.ops.mkl._mkl_linear(rows.contiguous(), packed, weight, bias, rows.shape[0])


def _onednn_pack(weight: Tensor, rows: int) -> Tensor:
    return torch.ops.mkldnn._reorder_linear_weight(weight, max(rows, ONEDNN_PACK_MIN_ROWS))


def _onednn_product(rows: Tensor, packed: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    return torch.ops.mkldnn._linear_pointwise(rows.contiguous(), packed, bias, "none", [], "")


# The pre-packed GEMMs of this torch build: dtype -> {name: PackedGemm}. x86 wheels have MKL's and
# oneDNN's float32 products and, where the CPU supports bf16, oneDNN's bfloat16 one; ARM and macOS
# builds may have none and use the plain product. Which is fastest depends on the CPU: MKL's float32
# product is 1.3-1.5x faster than the plain one on an Intel Xeon, while on an AMD EPYC it is slower
# and oneDNN's is 2.4-2.7x faster (BENCHMARKS.md), so the policy times them (:func:`.cpu.choose_packing`).
PACKED_GEMMS: dict[torch.dtype, dict[str, PackedGemm]] = {}
_ONEDNN = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_reorder_linear_weight")
if torch.backends.mkl.is_available() and hasattr(torch.ops.mkl, "_mkl_reorder_linear_weight"):
    PACKED_GEMMS.setdefault(torch.float32, {})["mkl"] = PackedGemm(_mkl_pack, _mkl_product)
if _ONEDNN:  # one operator pair for both precisions: oneDNN dispatches on the weight's dtype
    _ONEDNN_GEMM = PackedGemm(_onednn_pack, _onednn_product)
    PACKED_GEMMS.setdefault(torch.float32, {})["onednn"] = _ONEDNN_GEMM
    if getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: False)():
        PACKED_GEMMS[torch.bfloat16] = {"onednn": _ONEDNN_GEMM}


# The pre-packed GEMM that inductor's freezing packs a compiled graph's matrix products for on x86
# (torch/_inductor/fx_passes/mkldnn_fusion.py): MKL's in float32 where torch has MKL, oneDNN's in bfloat16.
# A compiled copy leaves its layers to inductor where that is the GEMM the first chunk timed fastest
# (inductor fuses around its own products: 0.246 against 0.269 s a bf16 chunk through packed_linear at
# DP3's U-Net on an AMD EPYC) and calls packed_linear otherwise.
INDUCTOR_GEMMS = {torch.float32: "mkl", torch.bfloat16: "onednn"}


class GemmInference:
    """Matrix product of the convolutions below, with a pre-packed weight for CPU inference.

    At batch 1 the U-Net's products are ``(4..16, K) x (K, N)`` with weights of up to 84 MB: PyTorch's
    ``addmm`` repacks the whole weight on every call and streamed it at about 13 GB/s on an Intel Xeon
    (7-9 GB/s on an AMD EPYC), while a pre-packed product reads it once in its own layout: MKL's
    reached 19-21 GB/s on the Xeon, oneDNN's 17-31 GB/s in float32 and 18-39 GB/s in bfloat16 on the
    EPYC. ``packing`` names the :data:`PACKED_GEMMS` entry of the weight's dtype to use (None: the
    plain product). The packed copy is built on the first inference call, rebuilt whenever the weight
    changes (an optimiser step, ``load_state_dict``, ``.to()``), the row count or ``packing`` does, and
    is never saved or deep-copied. It costs memory (about the weight's size again). Weights under
    ``PACK_MIN_WEIGHTS`` elements (4 MB in float32, the size of this CPU's L2) are left alone: the small
    presets run from cache, where packing measured slower.
    """

    PACK_MIN_WEIGHTS = 2**20
    packing: str | None = None
    _packed: tuple[tuple, Tensor] | None = None
    _compiled_id: int | None = None

    def _matmul(self, rows: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        """``rows (M, K) @ weight (N, K)^T + bias``: ``(M, N)``."""
        gemm = PACKED_GEMMS.get(rows.dtype, {}).get(self.packing)
        if gemm is None or torch.is_grad_enabled() or weight.numel() < self.PACK_MIN_WEIGHTS:
            return nn.functional.linear(rows, weight, bias)
        if torch.compiler.is_compiling():  # a copy that compile_for_inference registered
            return packed_linear(rows, weight, bias, self._compiled_id)
        return self.packed_product(rows, weight, bias)

    def packed_product(self, rows: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        """``rows (M, K) @ weight (N, K)^T + bias`` ``(M, N)`` through the pre-packed GEMM ``packing`` of
        ``rows``' dtype, packing ``weight`` (this layer's weight or a view of it) first where needed."""
        gemm = PACKED_GEMMS[rows.dtype][self.packing]
        key = (rows.shape[0], rows.dtype, self.packing, self.weight.data_ptr(), self.weight._version)
        if self._packed is None or self._packed[0] != key:
            self._packed = None  # free the stale copy before packing a new one
            self._packed = (key, gemm.pack(weight.contiguous(), rows.shape[0]))
        return gemm.product(rows, self._packed[1], weight, bias)

    def __getstate__(self):
        state = super().__getstate__()
        return {**state, "_packed": None}


# The GEMM layers of compiled copies, by the id their graphs call packed_linear with. A compiled graph
# holds its layers (they are the copy's modules); an entry goes when its layer does.
_COMPILED_LAYERS: weakref.WeakValueDictionary[int, GemmInference] = weakref.WeakValueDictionary()


def register_compiled_layers(module: nn.Module) -> None:
    """Give every :class:`GemmInference` layer below ``module`` the id that its compiled graph calls
    :func:`packed_linear` with; call before compiling ``module``."""
    for layer in module.modules():
        if isinstance(layer, GemmInference):
            layer._compiled_id = id(layer)
            _COMPILED_LAYERS[id(layer)] = layer


@torch.library.custom_op("lerobot_attention_dp3::packed_linear", mutates_args=())
def packed_linear(rows: Tensor, weight: Tensor, bias: Tensor | None, layer: int) -> Tensor:
    """``rows (M, K) @ weight (N, K)^T + bias`` ``(M, N)`` through the pre-packed GEMM of the
    :class:`GemmInference` layer ``layer`` (:func:`register_compiled_layers`), which keeps the packed copy.

    An operator rather than the call itself because inductor cannot trace a packed layout (oneDNN's is
    opaque) and, left to itself, packs float32 weights for MKL's GEMM on every x86 CPU (2.8x slower than
    oneDNN's on an AMD EPYC, BENCHMARKS.md); as an operator the product runs as the layer chose.
    """
    return _COMPILED_LAYERS[layer].packed_product(rows, weight, bias)


@packed_linear.register_fake
def _packed_linear_shape(rows: Tensor, weight: Tensor, bias: Tensor | None, layer: int) -> Tensor:
    return rows.new_empty(rows.shape[0], weight.shape[0])


class MatmulConv1d(GemmInference, nn.Conv1d):
    """``nn.Conv1d`` that runs as unfold + one matrix product on CPU (same parameters and state dict).

    Written here because no library offers it: PyTorch's CPU ``conv1d`` has no fast bfloat16 path at
    DP3's shapes (batch 1, 4-16 time steps, up to 2048 x 2048 x 5 kernels: 2.5 s per 10-step chunk of the
    default U-Net on this project's CPU, against 0.45 s through the GEMM, which uses the CPU's bf16
    matrix units), and a GEMM can use a pre-packed weight (see :class:`GemmInference`). Results match
    ``nn.Conv1d`` (the computation is :func:`conv1d_as_matmul`'s).
    """

    def forward(self, x: Tensor) -> Tensor:
        if (
            x.device.type != "cpu"
            or self.groups != 1
            or self.dilation != (1,)
            or self.padding_mode != "zeros"
        ):
            return super().forward(x)
        (stride,), (pad,) = self.stride, self.padding
        return conv1d_as_matmul(x, self.weight, self.bias, stride, pad, self._matmul)


class MatmulConvTranspose1d(GemmInference, nn.ConvTranspose1d):
    """``nn.ConvTranspose1d`` as one matrix product + ``fold`` on CPU (same parameters and state dict).

    Written here for the same reason as :class:`MatmulConv1d`: PyTorch's CPU transposed convolution
    (``slow_conv_transpose2d``) reads the U-Net's 1024 x 1024 x 4 up-sampling kernels at about 4 GB/s.
    The computation is :func:`conv_transpose1d_as_matmul`'s.
    """

    def forward(self, x: Tensor, output_size: list[int] | None = None) -> Tensor:
        if (x.device.type != "cpu" or output_size is not None or self.groups != 1 or self.dilation != (1,)
                or self.padding_mode != "zeros"):
            return super().forward(x, output_size)
        (stride,), (pad,), (extra,) = self.stride, self.padding, self.output_padding
        return conv_transpose1d_as_matmul(x, self.weight, self.bias, stride, pad, extra, self._matmul)


def conv1d_as_matmul(
    x: Tensor, weight: Tensor, bias: Tensor | None, stride: int, padding: int,
    matmul: Callable[[Tensor, Tensor, Tensor | None], Tensor] = nn.functional.linear,
) -> Tensor:
    """``nn.functional.conv1d`` (zero padding, no dilation, one group) as unfold + one matrix product.

    ``x`` ``(B, C_in, L)``, ``weight`` ``(C_out, C_in, k)``, ``bias`` ``(C_out,)`` or None; ``matmul(rows
    (M, K), weight (N, K), bias) -> (M, N)`` is the product (``nn.functional.linear``, or a layer's
    pre-packed one). Returns ``(B, C_out, L_out)``, differentiable when ``matmul`` is.
    """
    out_channels, _, k = weight.shape
    columns = nn.functional.pad(x, (padding, padding)).unfold(2, k, stride)  # (B, C_in, L_out, k)
    length = columns.shape[2]
    columns = columns.permute(0, 2, 1, 3).reshape(x.shape[0] * length, -1)  # (B * L_out, C_in * k)
    out = matmul(columns, weight.reshape(out_channels, -1), bias)
    return out.reshape(x.shape[0], length, out_channels).transpose(1, 2)


def conv_transpose1d_as_matmul(
    x: Tensor, weight: Tensor, bias: Tensor | None, stride: int, padding: int, output_padding: int,
    matmul: Callable[[Tensor, Tensor, Tensor | None], Tensor] = nn.functional.linear,
) -> Tensor:
    """``nn.functional.conv_transpose1d`` (no dilation, one group) as one matrix product + ``fold``.

    ``x`` ``(B, C_in, L)``, ``weight`` ``(C_in, C_out, k)``, ``bias`` ``(C_out,)`` or None, ``matmul`` as
    in :func:`conv1d_as_matmul`. Every input step ``s`` contributes ``x[:, s] @ W`` (``C_out x k``
    values) to output steps ``s * stride - padding + 0..k-1``; ``fold`` sums those overlapping
    contributions. Returns ``(B, C_out, (L - 1) * stride - 2 * padding + k + output_padding)``.
    """
    in_channels, out_channels, k = weight.shape
    batch, _, length = x.shape
    rows = x.transpose(1, 2).reshape(batch * length, in_channels)  # (B * L, C_in)
    contributions = matmul(rows, weight.reshape(in_channels, out_channels * k).t(), None)
    contributions = contributions.reshape(batch, length, -1).transpose(1, 2)  # (B, C_out * k, L)
    full = (length - 1) * stride + k
    out = nn.functional.fold(contributions, (1, full + output_padding), (1, k), stride=(1, stride))
    out = out[:, :, 0, padding : full + output_padding - padding]  # (B, C_out, L_out)
    return out + bias[:, None] if bias is not None else out


def use_matmul_convs(module: nn.Module, packing: str | None) -> None:
    """Run every ``nn.Conv1d`` / ``nn.ConvTranspose1d`` below ``module`` in its GEMM form, in place, with
    the pre-packed product ``packing`` (a :data:`PACKED_GEMMS` name; None: the plain product).

    Each layer's class changes to its subclass above; its parameters (and so the state dict) stay the
    same tensors, so a float32 inference copy made this way holds no second set of weights.
    """
    for layer in module.modules():
        if type(layer) is nn.Conv1d:
            layer.__class__ = MatmulConv1d
        elif type(layer) is nn.ConvTranspose1d:
            layer.__class__ = MatmulConvTranspose1d
        else:
            continue
        layer.packing = packing
