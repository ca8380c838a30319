r"""Collect the scripted demonstrator's demos into a dataset directory.

  python -m experiments.collect_demos --num_demos=100 --out=data/demos
  python -m experiments.collect_demos --preset=paper --set=batch_size=50,num_test_demos=5 --out=DIR
  python -m experiments.collect_demos --preset=tiny --env='water_dim_range=(3,3),num_particles=108' --out=/tmp/tiny

Flags only pick a preset of ``dense6d_jax.data.collect.CollectConfig`` and override its fields: ``--set`` for
any field (``env.pbf.cohesion=0.5`` reaches the nested env and solver configs), ``--env`` for the env's
(``envs.make`` names: the PBF settings also by their own, ``unroll_walls=False``); ``--num_demos`` is a
shortcut for ``--set=num_demos=...``. Values are Python literals (``4``, ``0.5``, ``True``) or bare strings
(``dense6d_jax.overrides``).
"""

from __future__ import annotations

from absl import app, flags

from dense6d_jax import overrides
from dense6d_jax.data import collect
from experiments import cli


def define_flags(flag_values=None) -> dict:
  """The CLI's flags, defined on ``flag_values`` (default absl's global FLAGS) only when called, so that
  importing this module (tests, other scripts) defines none."""
  fv = {"flag_values": flags.FLAGS if flag_values is None else flag_values}
  return {
      "preset": flags.DEFINE_enum("preset", "paper", sorted(collect.PRESETS), "CollectConfig preset.", **fv),
      "out": flags.DEFINE_string("out", None, "Output dataset directory (required).", **fv),
      "num_demos": flags.DEFINE_integer("num_demos", None, "Successful training demos (overrides the preset).",
                                        **fv),
      "set": flags.DEFINE_string("set", "", "CollectConfig overrides, key=value,...", **fv),
      "env": flags.DEFINE_string("env", "", "Env config overrides, key=value,... (merged over the preset's).",
                                 **fv),
      "overwrite": flags.DEFINE_bool("overwrite", False, "Replace an existing dataset at --out.", **fv),
  }


def build_config(preset: str, num_demos: int | None, set_text: str, env_text: str) -> collect.CollectConfig:
  """The preset with the overrides applied; unknown field or wrong type -> ValueError naming it."""
  updates = overrides.parse(set_text)
  if num_demos is not None:
    updates["num_demos"] = num_demos
  cfg = overrides.apply(collect.PRESETS[preset], updates)
  env = overrides.parse(env_text)
  return overrides.apply(cfg, {"env": cfg.env.replace(**env)}) if env else cfg


def main(argv, fl: dict) -> None:
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  if not fl["out"].value:
    raise app.UsageError("--out is required")
  cfg = build_config(fl["preset"].value, fl["num_demos"].value, fl["set"].value, fl["env"].value)
  collect.collect(cfg, fl["out"].value, overwrite=fl["overwrite"].value)


if __name__ == "__main__":
  _FLAGS = define_flags()
  cli.app_run(lambda argv: main(argv, _FLAGS))
