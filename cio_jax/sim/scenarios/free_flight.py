"""Family ``free-flight``: rich manoeuvres (sums of sinusoids on the velocity and yaw
rate) with no contact, for system identification."""

from __future__ import annotations

import numpy as np

from cio_jax.sim.scenarios._base import MISSION_FREE, EpisodeBatch, Family, Scenario, _common, floor_plane, register


def template(sc: Scenario):
    return (floor_plane(),)


def _sample_free(sc: Scenario, rng, n: int, cfg) -> EpisodeBatch:
    c = _common(sc, rng, n)
    M = c["sine_amp"].shape[-1]
    amp = rng.uniform(0.2, 1.0, (n, 4, M)) * np.array([1.0, 1.0, 0.5, 0.8])[None, :, None]
    c["sine_amp"] = amp
    c["sine_freq"] = rng.uniform(0.5, 4.0, (n, 4, M))
    c["sine_phase"] = rng.uniform(0, 2 * np.pi, (n, 4, M))
    p0 = np.stack([np.zeros(n), np.zeros(n), np.full(n, 20.0)], -1)
    return EpisodeBatch(obstacle_pos=np.zeros((n, 1, 3)), obstacle_quat=np.tile([1.0, 0, 0, 0], (n, 1, 1)),
                        init_pos=p0, init_yaw=rng.uniform(-np.pi, np.pi, n), rolling=np.zeros(n),
                        approach_dir=np.tile([1.0, 0, 0], (n, 1)), approach_speed=np.zeros(n), **c)



register(Family("free-flight", template, _sample_free, MISSION_FREE, 4.0, ("duration",),
                "contact-free manoeuvres for system identification"))
