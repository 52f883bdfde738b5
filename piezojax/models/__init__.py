"""Physics only: pure functions of parameter pytrees and states (SPEC §1–4). They know nothing
of time grids, batches, files, plots, gradient strategies or compilers."""
