"""eswn_ops: compiled sparse kernels for Edge-Selective WeaveNet (ESWN) matching.

Ops (../shared/DESIGN.md section 2): radius_edges, segment_max, linear_segment_max,
segment_mean_gather, segment_softmax / segment_log_softmax. Data model: EdgeSet. Modules:
eswn_ops.nn (ESWN, DenseWeaveNet, losses). Backends: set_backend / backend (see _lib).
"""
from eswn_ops._lib import (  # noqa: F401
    DEFAULT_CUDA_BACKEND,
    LIB_LOADED,
    backend,
    compiled_has_cpu,
    compiled_has_cuda,
    get_backend,
    set_backend,
    triton_available,
)
from eswn_ops._ops import (  # noqa: F401
    linear_segment_max,
    radius_edges,
    segment_log_softmax,
    segment_max,
    segment_mean_gather,
    segment_softmax,
)
from eswn_ops._validate import trusted_indices  # noqa: F401
from eswn_ops.edge_set import EdgeSet, flat_to_pad, pad_to_flat  # noqa: F401
from eswn_ops import reference  # noqa: F401

__version__ = "0.1.0"
