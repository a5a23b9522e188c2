"""Search for hidden targets by ergodic exploration of the expected information density (EID).

Modules, one job each: ``sensors`` (measurement models), ``belief`` (grid Bayes filters),
``eid`` (the EID and its projection onto phi_k), ``execute`` (the noisy robot measuring),
``baselines`` (lawnmower, greedy), ``loop`` (the search), ``trials`` (the Monte Carlo over
target placements and noise). Its ``search`` function is the package's ``es.search``
(``import ergodic_sddp as es; es.search(...)``): the subpackage has a name of its own, so that
``ergodic_sddp.search`` is one thing. docs/search.md explains the choices.
"""

from .loop import METHODS, SearchResult, search
from .sensors import Sensor, bearing_sensor, range_detector, user_sensor

__all__ = ["METHODS", "SearchResult", "Sensor", "bearing_sensor", "range_detector", "search", "user_sensor"]
