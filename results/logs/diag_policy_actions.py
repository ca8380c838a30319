import sys, numpy as np, jax, jax.numpy as jnp
from dense6d_jax.train import load_policy
from dense6d_jax.data import dataset
wd = sys.argv[1]
pol = load_policy(wd)
ds = dataset.load(pol.config.dataset_path())
tr = ds.test
act = jax.jit(pol.act)
np.set_printoptions(precision=4, suppress=True, linewidth=150)
for ep in [0]:
  idx = np.where(tr["episode"] == ep)[0]
  for i in idx[[0,1,2,3,4,5,6,8,10,12,15,20,30,50,70,90]]:
    a = np.asarray(act(tr["points"][i], tr["classes"][i], tr["mask"][i], jax.random.PRNGKey(int(i))))
    print(tr["step"][i], "label", tr["action"][i][[0,2,4]], "pred", a[[0,2,4]], "other", a[[1,3,5]])
