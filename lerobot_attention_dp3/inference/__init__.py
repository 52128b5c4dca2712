"""CPU inference acceleration for the policies' U-Net, applied to the inference copy only.

The model that trains, saves and loads (:mod:`lerobot_attention_dp3.modeling_attention_dp3`) is built
from LeRobot's stock ``DiffusionConditionalUnet1d`` layers. When the policy samples, it asks
:class:`InferenceUnets` (its one entry point here) for the U-Net to call. That is a copy of the model's
U-Net, rebuilt when the weights change, which this package may:

- cast to bfloat16 (``inference_dtype``), halving the weight traffic that bounds CPU latency;
- run its convolutions as unfold + GEMM with pre-packed MKL or oneDNN weights (:mod:`.gemm`:
  ``fast_inference``, ``cpu_packed_weights``);
- compute each residual block's FiLM conditioning once per chunk rather than once per DDIM step
  (:mod:`.film`);
- compile with frozen weights (:func:`.copies.compile_for_inference`: ``compile_model``).

Every piece falls back to the stock computation where what it needs is missing, and
``--policy.fast_inference=false`` samples with the stock layers. Which private torch operators each
module relies on, and for which versions, is in its docstring.
"""

from .copies import InferenceUnets, compile_for_inference, inference_copy
from .film import FiLMEncoder, FiLMSchedule, FiLMScheduledUnet
from .gemm import PACKED_GEMMS, GemmInference, MatmulConv1d, MatmulConvTranspose1d, use_matmul_convs

__all__ = [
    "PACKED_GEMMS",
    "FiLMEncoder",
    "FiLMSchedule",
    "FiLMScheduledUnet",
    "GemmInference",
    "InferenceUnets",
    "MatmulConv1d",
    "MatmulConvTranspose1d",
    "compile_for_inference",
    "inference_copy",
    "use_matmul_convs",
]
