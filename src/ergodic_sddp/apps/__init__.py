"""What the command line runs: the CLI, progress display, the paper study, comparisons, figures,
sweeps and searches (the benchmarks live outside the package, in benchmarks/). Thin layers over the library."""
