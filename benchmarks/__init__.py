"""Developer benchmarks (``make bench``, ``python -m benchmarks.bench``): not part of the installed package."""
