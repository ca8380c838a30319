"""What an evaluation prints: progress lines as it runs (which part, episodes done, seconds, elapsed, ETA),
validation before the held-out configurations, which are labelled a report, in the trainer's and the
evaluation CLI's output; experiments.evaluate rolls out the held-out configurations only when asked."""

import pytest

from dense6d_jax.train import evaluator, loop
from experiments import evaluate as evaluate_cli
from experiments import train as train_cli
from test_train import STEPS, synthetic_config, synthetic_dataset


class _Clock:
  def __init__(self):
    self.now = 0.0

  def __call__(self):
    return self.now


def test_progress_lines_give_episodes_part_seconds_elapsed_and_eta():
  """The lines of a made-up evaluation (a split loss, then four rollout parts of 25 episodes, the first
  compiling 50 of its 80 s), against ETAs worked out by hand: episodes left x run seconds per episode."""
  clock, lines = _Clock(), []
  p = evaluator.EvalProgress(lines.append, episodes=100, clock=clock)
  p.emit("evaluating: a made-up evaluation")
  clock.now = 2.0
  p.start("train loss (1600 samples)")
  clock.now = 12.0
  p.finish("train loss (1600 samples)", 10.0, compile_s=8.0)
  p.start("validation, rp_dense", 25)
  clock.now = 62.0
  p.compiled("validation, rp_dense", 50.0)
  clock.now = 92.0
  p.finish("validation, rp_dense", 80.0, compile_s=50.0, episodes=25)  # 30 s run: 1.2 s an episode
  for what, run_s in (("validation, sfp_dense", 18.0), ("held-out (report), rp_dense", 30.0),
                      ("held-out (report), sfp_dense", 24.0)):
    p.start(what, 25)
    clock.now += run_s
    p.finish(what, run_s, episodes=25)
  p.summary(clock.now)
  assert lines == [
      "[eval] evaluating: a made-up evaluation | elapsed 0.0s",
      "[eval] train loss (1600 samples) ... | elapsed 2.0s",
      "[eval] train loss (1600 samples): done in 10.0s (compile 8.0s) | elapsed 12.0s",
      "[eval] validation, rp_dense: rolling out 25 episodes ... | elapsed 12.0s",
      "[eval] validation, rp_dense: compiled in 50.0s | elapsed 62.0s",
      "[eval] validation, rp_dense: 25/100 episodes | part 80.0s (compile 50.0s) | ETA 90s | elapsed 92.0s",
      "[eval] validation, sfp_dense: rolling out 25 episodes ... | elapsed 92.0s",
      "[eval] validation, sfp_dense: 50/100 episodes | part 18.0s | ETA 48s | elapsed 110.0s",  # 50 x 0.96
      "[eval] held-out (report), rp_dense: rolling out 25 episodes ... | elapsed 110.0s",
      "[eval] held-out (report), rp_dense: 75/100 episodes | part 30.0s | ETA 26s | elapsed 140.0s",  # 25 x 78/75
      "[eval] held-out (report), sfp_dense: rolling out 25 episodes ... | elapsed 140.0s",
      "[eval] held-out (report), sfp_dense: 100/100 episodes | part 24.0s | ETA 0s | elapsed 164.0s",
      "[eval] evaluation done in 164.0s: compiles 58.0s, split losses 2.0s, rollouts 102.0s | elapsed 164.0s"]
  quiet = evaluator.EvalProgress(None, episodes=4)
  quiet.finish("validation", 1.0, episodes=2)  # no log: counts, prints nothing
  assert quiet.eta() == "1s" and quiet.done == 2


def test_the_trainer_prints_the_final_evaluations_progress(tmp_path):
  """Between the last epoch's line and the final line, the evaluation says what it does, part by part."""
  lines = []
  loop.train_and_evaluate(synthetic_config(synthetic_dataset(tmp_path / "ds"), epochs=1), tmp_path / "run",
                          log=lines.append)
  last = next(i for i, ln in enumerate(lines) if ln.startswith("epoch 1/1"))
  final = next(i for i, ln in enumerate(lines) if ln.startswith("final (epoch 1)"))
  ev = [ln for ln in lines[last + 1:final] if ln.startswith("[eval] ")]
  assert ev[0].startswith("[eval] evaluating: split losses (train, test); no rollouts | elapsed ")
  train, test = f"train loss ({4 * STEPS} samples)", f"test loss ({2 * STEPS} samples)"  # 4 and 2 episodes
  assert ev[1].startswith(f"[eval] {train} ... | elapsed ")
  assert ev[2].startswith(f"[eval] {train}: compiled in ")  # compile timed apart
  assert ev[3].startswith(f"[eval] {train}: done in ") and "(compile " in ev[3]
  assert ev[4].startswith(f"[eval] {test} ... ")
  assert ev[-1].startswith("[eval] evaluation done in ") and "compiles " in ev[-1]
  assert all(" | elapsed " in ln for ln in ev)


def _record(heldout: bool = True) -> dict:
  block = lambda s: {"success": [s], "performance": [s + 0.05], "per_config": {"success": [[s, s]]}}
  rec = {"head": "rp_dense", "epoch": 3, "complete": True, "validation": block(0.5),
         "twins": {"sfp_dense": {"validation": block(0.25)}}, "train_loss": [0.1], "test_loss": [0.2],
         "eval_s": 1.0}
  if heldout:
    rec.update(heldout=block(0.75), **block(0.75))
    rec["twins"]["sfp_dense"].update(heldout=block(0.0), **block(0.0))
  return rec


def test_the_trainer_reports_validation_first_and_held_out_as_a_report(capsys):
  assert train_cli.report(_record(), None, "runs/x") == 0
  assert capsys.readouterr().out.splitlines() == [
      "validation: success rate [0.5] | performance [0.55] (rp_dense, 2 configurations)",
      "  sfp_dense (same networks): success rate [0.25] | performance [0.3]",
      "held-out (report): success rate [0.75] | performance [0.8] (rp_dense, 2 configurations)",
      "  sfp_dense (same networks): success rate [0.0] | performance [0.05]",
      "epoch 3 | workdir runs/x"]
  line = evaluator.eval_line(3, _record())
  assert line.index("validation: success 0.5 |") < line.index("held-out (report): success 0.75 |")
  # a record of the held-out configurations only, at its top level (before the validation split)
  old = {"head": "flow", "epoch": 2, "success": [0.5], "performance": [0.6]}
  assert evaluator.success_lines(old) == ["held-out (report): success rate [0.5] | performance [0.6] (flow)"]


@pytest.mark.parametrize("argv, split", [([], "validation"), (["--split=heldout"], "heldout"),
                                         (["--heldout"], None), (["--heldout", "--split=heldout"], "heldout"),
                                         (["--readouts=tool_mean,mean"], "validation")])
def test_evaluate_rolls_out_held_out_only_when_asked(monkeypatch, capsys, argv, split):
  """--split and --heldout reach evaluate_workdir (default: validation only; --heldout adds the held-out
  configurations, None = both sets) and the lines lead with validation."""
  asked = []

  def fake(workdir, epoch=None, log=print, rejection_rules=False, split=None, readouts=()):
    asked.append(split)
    assert readouts == (tuple(argv[-1].split("=")[1].split(",")) if argv[-1:] and "readouts" in argv[-1] else ())
    rec = {**_record(heldout=split != "validation"), "epoch": 7}
    if split == "heldout":
      del rec["validation"], rec["twins"]["sfp_dense"]["validation"]
    return rec

  monkeypatch.setattr(evaluator, "evaluate_workdir", fake)
  assert evaluate_cli.main(["--workdir=runs/x", *argv]) == 0
  assert asked == [split]
  out = capsys.readouterr().out.splitlines()
  lead = "held-out (report): success rate [0.75]" if split == "heldout" else "validation: success rate [0.5]"
  assert out[0].startswith(lead) and out[-1] == "epoch 7 | workdir runs/x"
  assert [ln.split(":")[0] for ln in out if not ln.startswith(" ")][:-1] == {
      "validation": ["validation"], "heldout": ["held-out (report)"], None: ["validation", "held-out (report)"]}[split]
  assert evaluate_cli.main(["--workdir=runs/x", "--split=test"]) == 1
  assert "--split" in capsys.readouterr().err
