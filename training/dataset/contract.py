"""The contract of a model trained on a dataset: the manifest's image size, rate and action limits.

One function for every training (:func:`dataset_contract`): the trainer states what it decides (τP, τF,
embedding width, goal definition) in a ``base`` contract; the dataset's manifest fills in the geometry,
the frame rate and the robot's action limits, after checking the config's expectations on them.
"""

from __future__ import annotations

import math
from dataclasses import replace

from export.contract import Contract
from training.dataset.format import Dataset
from training.errors import ConfigError


def dataset_contract(ds: Dataset, base: Contract | None = None, expect: dict[str, float | None] | None = None) -> Contract:
    """``base`` (default: the default contract) with ``ds``'s image size, rate and action limits.

    ``expect`` maps a config key (``data.image_height``, ``data.image_width``, ``data.rate_hz``) to the
    value the config expects (None = accept the manifest's); a mismatch raises :class:`ConfigError`.
    """
    m = ds.manifest
    have = {"image_height": m.image_height, "image_width": m.image_width, "rate_hz": m.rate_hz}
    for key, want in (expect or {}).items():
        got = have[key.rpartition(".")[2]]
        if want is not None and not math.isclose(float(want), float(got)):
            raise ConfigError(
                f"dataset {ds.root} does not match the config: its manifest says {key.split('.')[1]}={got}, "
                f"the config expects {key}={want}"
            )
    base = base or Contract()
    c = replace(base, input=replace(base.input, height=m.image_height, width=m.image_width, rate_hz=m.rate_hz))
    return c.with_limits(m.action_min, m.action_max)
