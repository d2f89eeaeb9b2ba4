"""Post-flight pipeline: flight record in, metric gravity-aligned map products out."""
