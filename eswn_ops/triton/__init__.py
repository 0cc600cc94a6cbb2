"""Triton backend of eswn_ops (kernels + torch.library.triton_op registrations).

Importing this package registers ``torch.ops.eswn_ops.triton_<name>`` for every op of
csrc/registration.cpp (same arguments), with fake kernels and autograd whose backward calls
the registered triton backward op. Without an importable triton, ``AVAILABLE = False`` and
nothing else is exported.

CUDA tensors normally; CPU tensors only under the Triton interpreter (TRITON_INTERPRET=1,
for testing).
"""
AVAILABLE = False

try:
    import triton  # noqa: F401
    import triton.language  # noqa: F401
    from torch.library import triton_op as _triton_op, wrap_triton as _wrap_triton  # noqa: F401
except Exception:  # pragma: no cover - exercised only without triton
    __all__ = ["AVAILABLE"]
else:
    from eswn_ops.triton.radius_edges import radius_edges, radius_edges_backward
    from eswn_ops.triton.segment_max import segment_max, segment_max_backward
    from eswn_ops.triton.linear_segment_max import (linear_segment_max,
                                                    linear_segment_max_backward)
    from eswn_ops.triton.segment_mean_gather import segment_mean_gather
    from eswn_ops.triton.segment_softmax import segment_softmax, segment_softmax_backward
    from eswn_ops.triton._launch import get_launch_mode, set_launch_mode

    AVAILABLE = True
    __all__ = [
        "AVAILABLE",
        "radius_edges",
        "radius_edges_backward",
        "segment_max",
        "segment_max_backward",
        "linear_segment_max",
        "linear_segment_max_backward",
        "segment_mean_gather",
        "segment_softmax",
        "segment_softmax_backward",
        "get_launch_mode",
        "set_launch_mode",
    ]
