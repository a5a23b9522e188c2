"""A user model for the sweep tests: the unicycle, except that for sigma > 0.5 it raises when it
is built inside a Dask worker (a user function that fails in a worker after the client has
accepted the problem file: the client checks every point's file before submitting it)."""
import multiprocessing

import ergodic_sddp as es


def fragile(sigma=0.0, noise="brownian"):
    if sigma > 0.5 and multiprocessing.current_process().name != "MainProcess":
        raise ValueError(f"fragile model: no drift for sigma = {sigma}")
    return es.unicycle(sigma, noise_reading=noise)


def sleepy(sigma=0.0, noise="brownian"):
    """The unicycle, except that for sigma > 0.5 it hangs when built inside a Dask worker (a user
    function that never returns: the sweep's --point-timeout must record the point and go on)."""
    import time
    if sigma > 0.5 and multiprocessing.current_process().name != "MainProcess":
        time.sleep(600)
    return es.unicycle(sigma, noise_reading=noise)
