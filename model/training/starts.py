"""Where an evaluation's fits start (``hoitg evaluate --start network|random``): the network's answer, or a wrong
object pose put in its place, to measure how well the object fit recovers (synthetic scenes and photo cases)."""
from __future__ import annotations

import numpy as np

STARTS = ("network", "random")


def wrong_start(res, seed: int, shift_m: float = 0.30) -> None:
    """The network's object pose in ``res`` replaced by a wrong one (``--start random``): a uniformly random
    rotation and the translation moved ``shift_m`` in a random direction (both seeded by ``seed``)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng([seed, 29])
    r = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    d = rng.normal(size=3)
    t = np.asarray(res.translation, np.float64) + shift_m * d / np.linalg.norm(d)
    res.rotation, res.translation = r, t
    res.object_vertices = res.object_template_vertices @ r.T + t
