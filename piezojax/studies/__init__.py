"""Studies built on simulate and the metrics: scenario families, Monte Carlo sweeps, gain
tuning and the worst-case disturbance search."""
