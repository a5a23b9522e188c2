"""What the command line runs: the CLI, progress display, the paper study, comparisons, figures,
sweeps and benchmarks. Thin layers over the library."""
