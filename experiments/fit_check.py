r"""Does a trained policy reproduce its own training labels along a demo? Label beside prediction, step by step.

  python -m experiments.fit_check --workdir=runs/quick_rp_dense_s0
  python -m experiments.fit_check --workdir=W --dataset=data/demos_9a7d1e900b --episodes=0,5 --split=test

Loads the policy of a work directory (`load_policy`) and the demos it was trained on (its config's dataset,
or ``--dataset``), and for each listed episode of the split prints, at policy steps 0-15, 20 and 30, the
demonstrator's action (dx, dz, r_y: the 3-DoF components; m and rad per policy step) beside the policy's
action on the same observation, averaged over ``--keys`` readout keys (the random point of RP-Dense), and
the pivot's height. A policy that fits its training demos here but fails held-out configurations does not
generalise; one that does not fit them is under-trained. Nothing is simulated.
"""

from __future__ import annotations

from absl import app, flags
import jax
import numpy as np

from dense6d_jax.data import dataset as dataset_lib
from dense6d_jax.train import load_policy
from experiments import cli

_WORKDIR = flags.DEFINE_string("workdir", None, "the run's work directory", required=True)
_DATASET = flags.DEFINE_string("dataset", None, "demo directory (default: the run's own dataset)")
_SPLIT = flags.DEFINE_enum("split", "train", ["train", "test"], "which split's episodes")
_EPISODES = flags.DEFINE_list("episodes", ["0", "5"], "episode indices of the split")
_KEYS = flags.DEFINE_integer("keys", 8, "readout keys averaged per step")
STEPS = tuple(range(16)) + (20, 30)


def main(argv):
  del argv
  policy = load_policy(_WORKDIR.value)
  ds = dataset_lib.load(_DATASET.value or policy.config.dataset_path())
  split = ds.train if _SPLIT.value == "train" else ds.test
  act = jax.jit(policy.act)
  for e in (int(x) for x in _EPISODES.value):
    if not np.any(split["episode"] == e):
      raise app.UsageError(f"episode {e} is not in the {_SPLIT.value} split (episodes 0..{split['episode'].max()})")
    print(f"== {_WORKDIR.value}, {_SPLIT.value} episode {e}: step | label (dx, dz, r_y) | policy (mean of "
          f"{_KEYS.value} keys) | pivot z")
    for t in STEPS:
      rows = np.flatnonzero((split["episode"] == e) & (split["step"] == t))
      if not rows.size:
        continue
      i = rows[0]
      acts = np.stack([np.asarray(act(split["points"][i], split["classes"][i], split["mask"][i],
                                      jax.random.PRNGKey(k))) for k in range(_KEYS.value)]).mean(0)
      a = split["action"][i]
      print(f"{t:3d} | {a[0]:+.4f} {a[2]:+.4f} {a[4]:+.4f} | {acts[0]:+.4f} {acts[2]:+.4f} {acts[4]:+.4f} | "
            f"{split['pivot'][i][2]:.3f}")


if __name__ == "__main__":
  cli.app_run(main)
