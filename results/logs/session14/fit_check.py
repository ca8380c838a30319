"""Does a policy reproduce its own training labels along a demo (steps 0-30)? Session 14 throwaway diagnostic,
kept as run (not part of the package, untested): python results/logs/session14/fit_check.py WORKDIR DATASET_DIR"""
import sys
import jax, jax.numpy as jnp, numpy as np
from dense6d_jax.train import load_policy
wd, data = sys.argv[1], sys.argv[2]
pol = load_policy(wd)
z = np.load(data + "/train.npz")
ep, step = z["episode"], z["step"]
cls = z["class_id"]
for e in [0, 5]:
  print(f"== {wd} episode {e}: step | label (dx, dz, dry) | policy (mean of 8 keys)")
  for t in list(range(0, 16)) + [20, 30]:
    i = np.flatnonzero((ep == e) & (step == t))[0]
    pts = jnp.asarray(z["points"][i]); c = cls[i]
    mask = jnp.asarray(c != 255)
    oh = jax.nn.one_hot(jnp.asarray(np.where(c == 255, 0, c)), 3) * mask[:, None]
    acts = np.stack([np.asarray(pol.act(pts, oh, mask, jax.random.PRNGKey(k))) for k in range(8)])
    a = z["action"][i]
    print(f"{t:3d} | {a[0]:+.4f} {a[2]:+.4f} {a[4]:+.4f} | {acts[:,0].mean():+.4f} {acts[:,2].mean():+.4f} {acts[:,4].mean():+.4f}  pivot z {z['pivot'][i][2]:.3f}")
