"""Learning-quality study: ESWN vs dual-softmax vs log-domain Sinkhorn on synthetic non-rigid
partial matching. Run ``python -m benchmarks.quality --help``."""
