"""Performance benchmarks (``make bench``): medians and p99 measured in one process run."""
