"""Evaluation: the paper's metrics, results files and tables, the warp ceilings, the backbone probe."""
