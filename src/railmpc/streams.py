"""Every random stream of a run, in one place.

A run's seed (``simulation.seed``) feeds independent streams, one per source of chance,
told apart by their NumPy ``SeedSequence`` spawn keys. A section of a journey draws its
noise, faults and lost readings from streams of its own (the section's index in the key),
so no section's draws coincide with another section's or another seed's; the model
errors (the true train) are drawn once per run and are the same in every section.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class Stream(IntEnum):
    SENSOR = 0  # sensor noise
    PROCESS = 1  # the random acceleration
    MODEL_ERROR = 2  # the true mass and delays drawn per seed (one train per run)
    FAULTS = 3  # injected solver faults
    LOSS = 4  # lost readings


SECTION = 5  # the spawn key's head of a journey section's streams: (SECTION, index, stream)


def rng(seed: int, stream: Stream, section: int | None = None) -> np.random.Generator:
    """The generator of ``stream`` in run ``seed`` (``section``: a journey section's own;
    the model errors ignore it)."""
    key: tuple[int, ...] = (int(stream),)
    if section is not None and stream is not Stream.MODEL_ERROR:
        key = (SECTION, section, int(stream))
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=key))
