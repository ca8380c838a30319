"""How far above the height where its tilt starts does each demo's transport go? Session 14 throwaway check, kept
as run (not part of the package, untested): python results/logs/session14/carry_height_check.py DATASET_DIR"""
import sys
import numpy as np
z = np.load(sys.argv[1] + "/train.npz")
ep, st, a, pv = z["episode"], z["step"], z["action"], z["pivot"]
worst = []
for e in np.unique(ep):
  m = ep == e
  order = np.argsort(st[m]); acts = a[m][order]; piv = pv[m][order]
  t0 = np.flatnonzero(np.abs(acts[:, 4]) > 0)[0]  # first tilt step
  worst.append(piv[:t0, 2].max() - piv[t0, 2])
print(f"{len(worst)} demos: highest transport pivot z minus pivot z at the first tilt step: "
      f"max {np.max(worst):.4f} m, min {np.min(worst):.4f} m")
early = a[st < 10].mean(0)
print(f"mean action over steps 0-9: dx {early[0]:+.4f} dz {early[2]:+.4f} (m per policy step), dry {early[4]:+.4f} rad")
