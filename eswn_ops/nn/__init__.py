"""Modules: the ESWN matcher, the dense WeaveNet baseline, the loss and match helpers."""
from eswn_ops.nn.dense import DenseWeaveNet  # noqa: F401
from eswn_ops.nn.eswn import ESWN, MatchResult, OutputLayer, WeaveLayer  # noqa: F401
from eswn_ops.nn.loss import matching_nll  # noqa: F401
from eswn_ops.nn.matching import argmax_matches, dense_scores, dual_softmax  # noqa: F401
