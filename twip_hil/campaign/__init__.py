"""Workspace campaigns (``twip-hil sweep``): thousands of simulated runs over a grid or a
Latin hypercube of inputs, on every core or a Dask cluster, into one Parquet file.

inputs: what a sample is; spec: axes, spec files and the samples they span; engine: one batch
through the batch simulator; store: the Parquet file; execute: the process pool or Dask;
scheduler: the Dask scheduler's address, the check that it is one, its client;
boundary: the largest recoverable value per point; sweep: the campaign from end to end.
"""
