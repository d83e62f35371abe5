"""Fast CPU operators of EPC++: bilinear warp, forward splatting and visibility,
PWC cost volume, HMP rigid-flow projection and the structural (SSIM + L1) matching cost.

Each public function runs the C++ kernel (``torch.ops.epc.*``) for CPU tensors
and the pure-PyTorch reference in :mod:`epc_ops.reference` on any other device.
"""
import torch  # noqa: F401  (loads libc10 and libtorch, which _C links against)

try:
    from . import _C  # noqa: F401  (loading the library registers torch.ops.epc.*)
except ImportError as error:  # pragma: no cover - exercised only on a broken install
    raise ImportError(
        "epc_ops: the compiled extension epc_ops._C could not be loaded "
        f"({error}). Rebuild it from the repository root with:\n"
        "    apt-get install -y libeigen3-dev && pip install torch==2.13.0 ninja setuptools\n"
        "    pip install --no-build-isolation .\n"
        "(the build also copies the library into ./epc_ops/ so that a checkout works too)."
    ) from error

from . import reference  # noqa: E402
from .ops import cost_volume, rigid_flow, splat, structural_cost, visibility, warp  # noqa: E402

__all__ = ["warp", "splat", "visibility", "cost_volume", "rigid_flow", "structural_cost", "reference"]
