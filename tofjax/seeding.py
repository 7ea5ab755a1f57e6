"""A run's sources of randomness and the seed of each.

One seed (config.seed) drives every source unless config.seed_sources gives a source its own, so
that a study can vary one source with the others held fixed (tofjax.studies.variance):

    init          the initial draws of the parameters (training.train.seed_keys)
    data_order    the shuffling of the training set, epoch by epoch (data.pipeline)
    augmentation  the augmentation draws and the point subsampling of each training sample
    step_keys     the per-step keys (drop-path), fold_in(base, step)

The evaluation inputs take a fixed seed of their own (data.loaders.EVAL_SEED), never these.
"""

from __future__ import annotations

from tofjax.errors import ConfigError

SEED_SOURCES = ("init", "data_order", "augmentation", "step_keys")


def source_seeds(config) -> dict[str, int]:
    """{source: seed} of a run: config.seed_sources' entries, -1 (or absent) = config.seed."""
    own = config.get("seed_sources") or {}
    unknown = sorted(set(own) - set(SEED_SOURCES))
    if unknown:
        raise ConfigError(f"config.seed_sources: unknown source(s) {unknown}; known: {', '.join(SEED_SOURCES)}")
    seeds = {}
    for name in SEED_SOURCES:
        value = int(own.get(name, -1))
        if value < -1:
            raise ConfigError(f"config.seed_sources.{name}={value}: a seed >= 0, or -1 for config.seed")
        seeds[name] = int(config.seed) if value == -1 else value
    return seeds


def uses_own_seeds(config) -> bool:
    """Whether any source has a seed of its own (not config.seed)."""
    return any(int(v) != -1 for v in (config.get("seed_sources") or {}).values())
