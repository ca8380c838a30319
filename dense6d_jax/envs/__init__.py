"""Environments and their registry: ``make("pour_water", **overrides)``."""

from __future__ import annotations

import dataclasses

from dense6d_jax.envs import pour_water

_REGISTRY = {"pour_water": (pour_water.PourWater, pour_water.default_config)}


def names() -> list[str]:
  return sorted(_REGISTRY)


def make(name: str, **overrides):
  """Build a registered environment; ``overrides`` replace fields of its config.

  Raises ValueError for an unknown env name, an unknown config field (listing the valid ones) or an
  out-of-range value (naming the field).
  """
  if name not in _REGISTRY:
    raise ValueError(f"unknown environment {name!r}; registered: {names()}")
  cls, default = _REGISTRY[name]
  config = default()
  fields = {f.name for f in dataclasses.fields(config)}
  unknown = sorted(set(overrides) - fields)
  if unknown:
    raise ValueError(f"{name}: unknown config field(s) {unknown}; valid fields: {sorted(fields)}")
  if "water_dim_range" in overrides:
    overrides["water_dim_range"] = tuple(overrides["water_dim_range"])
  return cls(dataclasses.replace(config, **overrides))


__all__ = ["make", "names", "pour_water"]
