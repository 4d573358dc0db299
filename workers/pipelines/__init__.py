"""Pipelines: load a dataset, run one algorithm, write the contract's output files (CLI and worker alike)."""
