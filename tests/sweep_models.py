"""A user model for the sweep tests: the unicycle, except that its drift raises for sigma > 0.5
(a user function that fails inside a worker, after the problem file has been accepted)."""
import ergodic_sddp as es


def fragile(sigma=0.0, noise="brownian"):
    system = es.unicycle(sigma, noise=noise)
    if sigma <= 0.5:
        return system

    def drift(x, u):
        raise ValueError(f"fragile model: no drift for sigma = {sigma}")

    return es.StochasticSystem(drift=drift, diffusion=system.diffusion, noise_scale=system.noise_scale,
                               noise=system.noise, name="fragile")
