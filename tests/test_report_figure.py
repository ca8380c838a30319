"""Fig. 4's title names the task and the scale it was trained at (issue #38: readable at a glance)."""

from dense6d_jax import report
from dense6d_jax.train import config as config_lib


def test_fig4_title_names_the_task_and_the_scale():
  quick = config_lib.get_preset("quick")
  title = report.fig_title(quick, 3)
  d = quick.data
  assert title.startswith("PourWater6D" if d.env.dof == 6 else "PourWater (3-DoF)")
  for part in ("quick scale", f"{d.num_demos} demos", f"N = {d.num_points}", f"{quick.epochs} epochs", "3 seeds",
               "100 demos, N = 2000, 500 epochs"):
    assert part in title, (part, title)
  paper = report.fig_title(config_lib.get_preset("paper"), 1)
  assert "the paper's scale" in paper and "500 epochs" in paper and "1 seed(s)" in paper


def test_fig4_is_written_with_the_title(tmp_path):
  quick = config_lib.get_preset("quick")
  summaries = {"rp_dense": {"head": "rp_dense", "success": [0.1, 0.2]}, "flow": {"head": "flow", "success": [0.3]}}
  out = tmp_path / "fig4.png"
  report.plot_fig4(summaries, out, "caption", report.fig_title(quick, 2))
  assert out.read_bytes()[:4] == b"\x89PNG" and not list(tmp_path.glob("*.tmp*"))
