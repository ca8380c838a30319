"""experiments.plot_optimize: the figure from optimize_pour records, and its errors on bad input."""

import json

import imageio.v2 as imageio
import numpy as np

from experiments import plot_optimize


def _record(d, objective, performance):
  d.mkdir(parents=True)
  (d / "record.json").write_text(json.dumps({"command": "python -m experiments.optimize_pour --num_configs=2",
                                             "commit": "abc1234", "history": {"objective": objective,
                                                                              "performance": performance}}))
  return str(d)


def test_plot_writes_a_png_and_names_bad_input(tmp_path, capsys):
  a = _record(tmp_path / "a", [[0.5, 0.6], [0.55, 0.62]], [[0.8, 0.9], [0.82, 0.91]])
  b = _record(tmp_path / "b", [[0.5, 0.6], [0.4, 0.5]], [[0.8, 0.9], [0.7, 0.85]])
  out = tmp_path / "fig.png"
  assert plot_optimize.main([f"--records={a},{b}", "--labels=gradient,random", f"--out={out}"]) == 0
  img = imageio.imread(out)
  assert img.shape[0] > 200 and img.shape[1] > 500
  assert len(np.unique(img.reshape(-1, img.shape[-1]), axis=0)) > 10  # something was drawn
  assert not list(tmp_path.glob("*.tmp*"))  # no half-written file left
  assert plot_optimize.main([f"--records={a},{b}", "--labels=one", f"--out={out}"]) == 1
  assert "2 records" in capsys.readouterr().err
  assert plot_optimize.main([f"--records={tmp_path / 'none'}", f"--out={out}"]) == 1
  assert "no record.json" in capsys.readouterr().err
  assert plot_optimize.main([f"--records={a}", f"--out={tmp_path / 'fig.jpg'}"]) == 1
  _record(tmp_path / "c", [[0.5]], [[0.8]])
  bad = tmp_path / "c" / "record.json"
  bad.write_text(json.dumps({"history": {"objective": [[0.5]]}}))
  assert plot_optimize.main([f"--records={tmp_path / 'c'}", f"--out={out}"]) == 1
  assert "'performance'" in capsys.readouterr().err
