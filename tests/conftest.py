import os
import sys

import pytest
import torch

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("ESWN_OPS_QUIET", "0")
# Without a GPU the Triton kernels are tested on CPU tensors by Triton's interpreter; it must be
# switched on before triton is first imported.
try:
    import torch as _t

    if not _t.cuda.is_available():
        os.environ.setdefault("TRITON_INTERPRET", "1")
except ImportError:  # pragma: no cover
    pass

import eswn_ops  # noqa: E402


def device_backends():
    """(device, backend) combinations to test against the reference."""
    combos = []
    if eswn_ops.compiled_has_cpu():
        combos.append(("cpu", "compiled"))
    if torch.cuda.is_available():
        if eswn_ops.compiled_has_cuda():
            combos.append(("cuda", "compiled"))
        if eswn_ops.triton_available():
            combos.append(("cuda", "triton"))
    return combos


DEVICE_BACKENDS = device_backends()
DEVICE_BACKEND_IDS = [f"{d}-{b}" for d, b in DEVICE_BACKENDS]


@pytest.fixture(autouse=True)
def _deterministic_seed():
    torch.manual_seed(0)
    yield
    eswn_ops.set_backend("auto")
