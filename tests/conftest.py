import os
import sys

import pytest
import torch

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("ESWN_OPS_QUIET", "0")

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
