"""Using a solution: closed-loop Monte Carlo, the feedback policy, receding-horizon re-planning."""
