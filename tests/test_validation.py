"""Bad input: every error of DESIGN.md section 2 gives a clear Python exception of the stated
type whose message names the argument (never a crash or silent garbage)."""
import math

import pytest
import torch

import eswn_ops

X = torch.randn(6, 3)
PTR = torch.tensor([0, 2, 2, 6])
PERM = torch.tensor([5, 4, 3, 2, 1, 0])
W = torch.randn(4, 3)
B = torch.randn(4)

SEG_OPS = {
    "segment_max": lambda x, ptr, perm=None: eswn_ops.segment_max(x, ptr, perm),
    "segment_mean_gather": lambda x, ptr, perm=None: eswn_ops.segment_mean_gather(x, ptr, perm),
    "segment_softmax": lambda x, ptr, perm=None: eswn_ops.segment_softmax(x, ptr, perm),
    "segment_log_softmax": lambda x, ptr, perm=None: eswn_ops.segment_log_softmax(x, ptr, perm),
    "linear_segment_max": lambda x, ptr, perm=None: eswn_ops.linear_segment_max(x, W, B, ptr,
                                                                                perm),
}

BAD_SEGMENT_INPUTS = [
    # (id, x, ptr, perm, exception, word in message)
    ("x-int", X.long(), PTR, None, TypeError, "x"),
    ("x-not-tensor", [[1.0]], PTR, None, TypeError, "x"),
    ("x-rank3", X[None], PTR, None, ValueError, "x"),
    ("ptr-float", X, PTR.float(), None, TypeError, "ptr"),
    ("ptr-rank2", X, PTR[None], None, ValueError, "ptr"),
    ("ptr-empty", X, PTR[:0], None, ValueError, "ptr"),
    ("ptr-not-monotone", X, torch.tensor([0, 4, 2, 6]), None, ValueError, "ptr"),
    ("ptr-short-end", X, torch.tensor([0, 2, 5]), None, ValueError, "ptr"),
    ("ptr-long-end", X, torch.tensor([0, 2, 7]), None, ValueError, "ptr"),
    ("ptr-nonzero-start", X, torch.tensor([1, 2, 6]), None, ValueError, "ptr"),
    ("ptr-device", X, PTR.to("meta"), None, ValueError, "ptr"),
    ("perm-length", X, PTR, PERM[:5], ValueError, "perm"),
    ("perm-float", X, PTR, PERM.float(), TypeError, "perm"),
    ("perm-range-high", X, PTR, torch.tensor([0, 1, 2, 3, 4, 6]), IndexError, "perm"),
    ("perm-range-negative", X, PTR, torch.tensor([0, 1, 2, 3, 4, -1]), IndexError, "perm"),
    ("perm-duplicate", X, PTR, torch.tensor([0, 1, 2, 3, 4, 4]), ValueError, "perm"),
    ("perm-device", X, PTR, PERM.to("meta"), ValueError, "perm"),
]


@pytest.mark.parametrize("op", list(SEG_OPS))
@pytest.mark.parametrize("case", BAD_SEGMENT_INPUTS, ids=[c[0] for c in BAD_SEGMENT_INPUTS])
def test_segment_ops_reject_bad_input(op, case):
    _, x, ptr, perm, exc, word = case
    if op != "linear_segment_max" and case[0] == "x-rank3":
        pass
    with pytest.raises(exc, match=word):
        SEG_OPS[op](x, ptr, perm)


@pytest.mark.parametrize("weight,bias,exc,word", [
    (W[:, :2], B, ValueError, "weight"),
    (W, B[:3], ValueError, "bias"),
    (W.double(), B, TypeError, "weight"),
    (W.long(), B, TypeError, "weight"),
    (W, B[None], ValueError, "bias"),
])
def test_linear_segment_max_rejects_bad_weights(weight, bias, exc, word):
    with pytest.raises(exc, match=word):
        eswn_ops.linear_segment_max(X, weight, bias, PTR)


XA = torch.randn(5, 3)
XB = torch.randn(4, 3)
PA = torch.tensor([0, 2, 5])
PB = torch.tensor([0, 1, 4])


@pytest.mark.parametrize("kw,exc,word", [
    (dict(xa=XA.long()), TypeError, "xa"),
    (dict(xb=XB.double()), TypeError, "xb"),
    (dict(xa=XA[:, :2]), ValueError, "feature size"),
    (dict(xa=XA[None]), ValueError, "xa"),
    (dict(xb=XB[0]), ValueError, "xb"),
    (dict(ptr_a=torch.tensor([0, 3, 2, 5])), ValueError, "ptr_a"),
    (dict(ptr_a=torch.tensor([0, 2, 4])), ValueError, "ptr_a"),
    (dict(ptr_b=torch.tensor([0, 1, 5])), ValueError, "ptr_b"),
    (dict(ptr_b=torch.tensor([0, 4])), ValueError, "ptr_a and ptr_b"),
    (dict(ptr_a=PA.float()), TypeError, "ptr_a"),
    (dict(ptr_b=PB.to("meta")), ValueError, "ptr_b"),
    (dict(xb=XB.to("meta")), ValueError, "xb"),
    (dict(r=-0.5), ValueError, "r "),
    (dict(r=float("nan")), ValueError, "r "),
    (dict(r="1"), TypeError, "r "),
    (dict(max_neighbors=-2), ValueError, "max_neighbors"),
    (dict(max_neighbors=1.5), TypeError, "max_neighbors"),
    (dict(max_edges=-1), ValueError, "max_edges"),
    (dict(xa=torch.tensor([[0.0, float("nan"), 0.0]] * 5)), ValueError, "xa"),
    (dict(xb=torch.tensor([[0.0, float("inf"), 0.0]] * 4)), ValueError, "xb"),
])
def test_radius_edges_rejects_bad_input(kw, exc, word):
    args = dict(xa=XA, xb=XB, ptr_a=PA, ptr_b=PB, r=1.0, max_neighbors=None, max_edges=None)
    args.update(kw)
    with pytest.raises(exc, match=word):
        eswn_ops.radius_edges(**args)


def test_radius_edges_max_edges_message_states_count():
    xa = torch.zeros(4, 2)
    xb = torch.zeros(5, 2)
    with pytest.raises(ValueError, match=r"20") as info:
        eswn_ops.radius_edges(xa, xb, torch.tensor([0, 4]), torch.tensor([0, 5]), 0.5,
                              max_edges=19)
    assert "max_edges" in str(info.value)


@pytest.mark.skipif(not eswn_ops.compiled_has_cpu(), reason="compiled CPU library not built")
@pytest.mark.parametrize("call,word", [
    (lambda o: o.segment_max(X, torch.tensor([0, 4, 2, 6]), None), "ptr"),
    (lambda o: o.segment_max(X, torch.tensor([0, 2, 9]), None), "ptr"),
    (lambda o: o.segment_max(X, PTR, torch.tensor([0, 1, 2, 3, 4, 60])), "perm"),
    (lambda o: o.segment_mean_gather(X, PTR, torch.tensor([0, 1, 2, 3, 4, -7])), "perm"),
    (lambda o: o.segment_softmax(X, torch.tensor([0, 7, 6]), None, False), "ptr"),
    (lambda o: o.linear_segment_max(X, W, B, torch.tensor([0, 9, 6]), None), "ptr"),
    (lambda o: o.segment_max_backward(torch.ones(2, 3), torch.full((2, 3), 9), 6), "arg"),
    (lambda o: o.radius_edges(XA, XB, torch.tensor([0, 3, 2, 5]), PB, 1.0, -1, -1), "ptr_a"),
    (lambda o: o.radius_edges(XA, XB, PA, torch.tensor([0, 9]), 1.0, -1, -1), "ptr_b"),
    (lambda o: o.radius_edges(XA, XB, PA, PB, -1.0, -1, -1), "r"),
    (lambda o: o.radius_edges(XA * math.inf, XB, PA, PB, 1.0, -1, -1), "xa"),
])
def test_compiled_ops_check_values_themselves(call, word):
    """Calling torch.ops.eswn_ops.* directly (no Python validation) must raise, not crash."""
    with pytest.raises((RuntimeError, ValueError, IndexError), match=word):
        call(torch.ops.eswn_ops)


def test_backend_names():
    with pytest.raises(ValueError, match="backend"):
        eswn_ops.set_backend("fortran")
    with pytest.raises(TypeError, match="backend"):
        eswn_ops.set_backend(3)
