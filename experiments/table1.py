r"""The seed paper's Table I and Fig. 4: train and evaluate every head over several seeds.

  python -m experiments.table1 --preset=quick                     # CPU, small; all five heads, 3 seeds
  python -m experiments.table1 --preset=paper --seeds=3           # the paper's protocol (GPU)
  python -m experiments.table1 --preset=quick --heads=flow,rp_dense --seeds=2 --set epochs=5

Each head trains all its seeds in one job (`jax.vmap` over seeds, config field `num_seeds`) in
`<workdir>/<head>` (resumable: run the same command again), on one shared demo dataset. Writes
`results/table1/<preset>/table1.md` (each row's reading, train loss, test loss, validation and held-out
success, percentage as mean +- standard error over seeds, beside the paper's numbers, with the command,
hardware, jax version and date) and `fig4.png` beside it (`--results` to put them elsewhere).
Both are written atomically. With `eval_twins` (on in the paper preset, `--set eval_twins=true` elsewhere) a
head whose readout twin comes earlier in --heads is not trained: SFP-Dense's row is the RP-Dense networks
read out at point 0 (below).

  python -m experiments.table1 --preset=paper --seeds=3 --assemble   # train nothing: tabulate finished runs

`--assemble` builds the table from runs trained elsewhere (e.g. in chunks on a borrowed GPU by
`tools/gpu_chunk.sh`, whose packs are unpacked under --workdir): a head's seeds either in one vmapped
job `<head>/` or one per work directory, `<head>/` (seed 0), `<head>_s1/`, `<head>_s2/`, ... Each run's stored
config must equal the preset's (+ --set) up to head, seed, num_seeds and the resumable fields; runs not
finished are listed under the table with the epoch they reached. The hardware line names the cards the
runs were trained on. A head with no run of its own is taken from its readout twin's runs when their final
evaluations hold it (`heads.readout_twins`, config `eval_twins`, on in the paper preset): SFP-Dense trains
with RP-Dense's loss, so its row is the RP-Dense networks read out at point 0, paired by construction.

  python -m experiments.table1 --preset=quick --assemble --workdir=runs/table1_quick \
      --variant=runs/table1_quick_rp_tool:rp_dense,sfp_dense --variant=runs/table1_quick_lwp_softmax:lwp_dense

`--variant=ROOT:HEADS` adds the finished runs of another config under ROOT (their own stored config, shared by
its runs) as rows labelled with the fields in which it differs from the table's (`report.variant_label`), with
their reading, and paired against the table's RP-Dense configuration by configuration.
"""

from __future__ import annotations

import sys
from pathlib import Path

from absl import flags

from experiments.cli import run_main

def define_flags(flag_values=None) -> dict:
  """The CLI's flags, defined on ``flag_values`` (default absl's global FLAGS) only when called."""
  fv = {"flag_values": flags.FLAGS if flag_values is None else flag_values}
  return {
      "preset": flags.DEFINE_string("preset", "quick", "Config preset: paper, quick, test.", **fv),
      "seeds": flags.DEFINE_integer("seeds", 3, "Training seeds per method (vmapped in one job).", lower_bound=1,
                                    **fv),
      "heads": flags.DEFINE_list("heads", None, "Heads (rows), comma-separated (default: Table I's five, in "
                                 "the paper's order).", **fv),
      "workdir": flags.DEFINE_string("workdir", None, "Root of the per-head work directories (default: "
                                     "runs/table1_<preset>).", **fv),
      "results": flags.DEFINE_string("results", None, "Where table1.md and fig4.png go (default: "
                                     "results/table1/<preset>).", **fv),
      "set": flags.DEFINE_multi_string("set", [], "KEY=VALUE: a config override applied to every head "
                                       "(repeatable).", **fv),
      "assemble": flags.DEFINE_bool("assemble", False, "Train nothing: tabulate the finished runs under "
                                    "--workdir (one vmapped job per head, or one work directory per seed: <head>, "
                                    "<head>_s1, ...).", **fv),
      "variant": flags.DEFINE_multi_string("variant", [], "With --assemble: ROOT:HEAD[,HEAD...], the finished "
                                           "runs of another config under ROOT as labelled rows beside the table's "
                                           "(named by the fields they change; repeatable).", **fv),
  }


def run(fl: dict, command: str) -> int:
  """Table I as the parsed flags ask for; exit status 1 with the reason on stderr."""
  # Imported after the flags are parsed: a bad flag fails before jax and the simulator are loaded.
  from dense6d_jax import atomic, hardware, heads as heads_lib, report  # pylint: disable=g-import-not-at-top
  from dense6d_jax.report import reading  # pylint: disable=g-import-not-at-top
  from dense6d_jax.data.dataset import DatasetError  # pylint: disable=g-import-not-at-top
  from dense6d_jax.train import config as config_lib, loop  # pylint: disable=g-import-not-at-top
  from dense6d_jax.train.checkpoint import WorkdirError  # pylint: disable=g-import-not-at-top
  heads = [h.strip() for h in fl["heads"].value or report.PAPER if h.strip()]
  unknown = [h for h in heads if h not in report.PAPER]
  if unknown:
    print(f"error: unknown head(s) {unknown}; valid heads: {', '.join(report.PAPER)}", file=sys.stderr)
    return 1
  seeds = fl["seeds"].value
  try:
    # The first head first, so that --set head_options.* is checked against the heads it is meant for (each
    # head's config below must accept them too), not against the preset's own head.
    base = config_lib.apply_overrides(config_lib.get_preset(fl["preset"].value),
                                      [f"head={heads[0]}", *fl["set"].value, f"num_seeds={seeds}"])
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  root = Path(fl["workdir"].value or f"runs/table1_{fl['preset'].value}")
  hw = hardware.describe()
  config_line = report.config_line(base)
  results = Path(fl["results"].value or f"results/table1/{fl['preset'].value}")
  summaries = {}
  variants = []
  for spec in fl["variant"].value:
    v_root, _, v_heads = spec.rpartition(":")
    v_heads = [h.strip() for h in v_heads.split(",") if h.strip()]
    bad = [h for h in v_heads if h not in report.PAPER]
    if not v_root or not v_heads or bad:
      print(f"error: --variant={spec!r}: want ROOT:HEAD[,HEAD...] with heads among {', '.join(report.PAPER)}",
            file=sys.stderr)
      return 1
    variants.append((Path(v_root), v_heads))
  if variants and not fl["assemble"].value:
    print("error: --variant tabulates finished runs: it needs --assemble", file=sys.stderr)
    return 1
  if fl["assemble"].value:
    seed_list = list(range(base.seed, base.seed + seeds))
    try:
      summaries, pending, trained_on = report.assemble(root, heads, seed_list, base)
      variant_lines = []
      for v_root, v_heads in variants:
        rows, v_pending, v_hw = report.assemble_variant(v_root, v_heads, seed_list, base)
        summaries.update(rows)
        pending = [*pending, *v_pending]
        if rows:
          label = next(iter(rows.values()))["variant"]
          variant_lines.append(f"{label} ({v_root}; trained on {', '.join(v_hw['devices'])}, jax {v_hw['jax']}, "
                               f"demos sha256 {str(v_hw['dataset_sha256'])[:16]}...)")
    except ValueError as e:
      print(f"error: {e}", file=sys.stderr)
      return 1
    for line in pending:
      print(f"not finished: {line}", flush=True)
    if not summaries:
      print(f"error: no head has finished all {seeds} seed(s) under {root}; nothing written", file=sys.stderr)
      return 1
    hw_line = {**trained_on, "cpu": f"{hw['cpu']} (tabulated there; the runs' own host CPUs are in their "
               "summary.json)", "cpu_count": hw["cpu_count"]}
    config_line += (f"; trained on {', '.join(trained_on['devices'])} (jax {trained_on['jax']}), demos sha256 "
                    f"{str(trained_on['dataset_sha256'])[:16]}... for every run; tabulated from {root}")
    if variant_lines:
      config_line += "; labelled variant rows, this config but for: " + "; ".join(variant_lines)
    atomic.write_text(results / "table1.md", report.render_table(summaries, command, hw_line, config_line, pending))
    report.plot_fig4(summaries, results / "fig4.png", report.fig_caption(command, hw_line, base),
                     report.fig_title(base, seeds))
    print(f"wrote {results / 'table1.md'} and {results / 'fig4.png'} ({len(summaries)}/{len(heads)} methods)",
          flush=True)
    return 0
  # With eval_twins, a head whose readout twin comes earlier in --heads is not trained again: its row is
  # the twin's networks read out with it (as --assemble does), e.g. SFP-Dense from the RP-Dense runs.
  readout_of: dict[str, str] = {}
  if base.eval_twins:
    for head in heads:
      twins = heads_lib.readout_twins(head, **dict(base.head_options))
      src = next((h for h in heads[:heads.index(head)] if h in twins and h not in readout_of), None)
      if src is not None:
        readout_of[head] = src

  def write_table(pending):
    ordered = {h: summaries[h] for h in heads if h in summaries}
    atomic.write_text(results / "table1.md", report.render_table(ordered, command, hw, config_line, pending))
    return ordered

  for head in heads:
    if head in readout_of:
      continue
    cfg = config_lib.apply_overrides(base, [f"head={head}"])
    print(f"===== {head}: {seeds} seed(s) in {root / head}", flush=True)
    try:
      summary = loop.train_and_evaluate(cfg, root / head)
    except (ValueError, DatasetError, WorkdirError, loop.TrainingDiverged) as e:
      print(f"error ({head}): {e}", file=sys.stderr)
      return 1
    if not summary.get("complete", True):  # stopped on --set max_train_seconds: resume in a later call
      pending = [f"{head} (stopped on its time budget at epoch {summary['epoch']}/{summary['epochs']})"]
      pending += [h for h in heads if h not in summaries and h != head]
      if summaries:
        write_table(pending)
      print(f"{head} stopped on its time budget at epoch {summary['epoch']}/{summary['epochs']}; run the same "
            "command again to resume it (finished heads are re-evaluated, not retrained)", flush=True)
      return 0
    summaries[head] = {**summary, "reading": reading.reading(cfg)}
    for reader in [h for h, src in readout_of.items() if src == head]:
      row = report.readout_summary(summary, reader, head)
      if row is None:
        print(f"error ({reader}): the final evaluation in {root / head} has no {reader} readout", file=sys.stderr)
        return 1
      summaries[reader] = {**row, "reading": reading.reading(config_lib.apply_overrides(base, [f"head={reader}"]))}
      print(f"===== {reader}: not trained apart, the {head} networks read out with {reader} (eval_twins)",
            flush=True)
    # Rewritten after every head, so an interrupted table keeps the methods that finished.
    pending = [h for h in heads if h not in summaries]
    ordered = write_table(pending)
    report.plot_fig4(ordered, results / "fig4.png", report.fig_caption(command, hw, base),
                     report.fig_title(base, seeds))
    print(f"wrote {results / 'table1.md'} and {results / 'fig4.png'} ({len(summaries)}/{len(heads)} methods)",
          flush=True)
  return 0


def main(argv: list[str] | None = None) -> int:
  """``python -m experiments.table1`` with the flags in ``argv`` (without the program name; default
  ``sys.argv[1:]``); exit status 1 with the reason on stderr."""
  argv = sys.argv[1:] if argv is None else list(argv)
  return run_main(define_flags, "experiments.table1", lambda fl: run(fl, " ".join(["python -m experiments.table1",
                                                                                   *argv])), argv)


if __name__ == "__main__":
  sys.exit(main())
