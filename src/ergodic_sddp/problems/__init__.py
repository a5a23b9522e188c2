"""What a problem is: stochastic dynamics and built-in models, the Fourier basis, target densities,
the ergodic metric, and the problem types the solver reads."""
