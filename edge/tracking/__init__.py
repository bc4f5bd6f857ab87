"""From samples to poses, numpy only: features, windows, the pipeline, integration, the fused filter, covariance, metrics."""
