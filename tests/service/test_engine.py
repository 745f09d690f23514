"""The engine's model version: what a stored memory is checked against."""

import dataclasses

from models.pipeline import Pipeline
from service.engine import _TINY_ENCODER, _TINY_LINGUNET_WIDTH, _TINY_MEMORY, _fingerprint


def _tiny(seed: int = 0) -> Pipeline:
    return Pipeline.random_init(_TINY_ENCODER, _TINY_MEMORY, _TINY_LINGUNET_WIDTH, seed=seed)


def test_the_version_names_the_weights_and_the_configs() -> None:
    """test that the model version is the same for the same weights and configs, and differs
    for other weights, another pipeline setting and an encoder whose weights are the same but
    whose features project at another resolution (other memories from the same frames)."""
    base = _fingerprint(_tiny())
    assert _fingerprint(_tiny()) == base
    assert _fingerprint(_tiny(seed=1)) != base
    other = _tiny()
    other.cfg = dataclasses.replace(other.cfg, height_gate_m=0.1)
    assert _fingerprint(other) != base
    finer = _tiny()
    finer.encoder.config = dataclasses.replace(finer.encoder.config, feat_upsample=4)
    assert _fingerprint(finer) != base
