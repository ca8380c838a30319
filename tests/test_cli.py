"""experiments.cli: the commit a record names; an entry point's help."""
import subprocess

import pytest
from absl import flags

from experiments import cli


def test_git_commit_is_head_unless_named(monkeypatch):
  monkeypatch.delenv("DENSE6D_COMMIT", raising=False)
  head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
  assert cli.git_commit() == (head or "unknown")
  monkeypatch.setenv("DENSE6D_COMMIT", "abc1234")  # a copied tree's .git is not the code that was copied
  assert cli.git_commit() == "abc1234"


def _define(fv: flags.FlagValues) -> dict:
  return {"out": flags.DEFINE_string("out", "a.json", "where the\n   results go", flag_values=fv),
          "fast": flags.DEFINE_bool("fast", False, "fewer steps", flag_values=fv),
          "set": flags.DEFINE_multi_string("set", [], "KEY=VALUE", flag_values=fv),
          "n": flags.DEFINE_integer("n", None, "count", flag_values=fv),
          "sizes": flags.DEFINE_list("sizes", ["1", "25"], "batch sizes", flag_values=fv)}


DOC = "Summary line.\n\n  python -m x --out=b\n  python -m x --fast\n\nDetails.\n"
FLAG_LINES = ["flags:", "  --out: where the results go (default: a.json)", "  --[no]fast: fewer steps (default: false)",
              "  --set: KEY=VALUE (repeatable)", "  --n: count", "  --sizes: batch sizes (default: 1,25)",
              "  --help, -h: this help; --helpfull: with the whole module docstring"]


def test_help_is_the_docstring_top_and_the_flags():
  fv = flags.FlagValues()
  fl = _define(fv)
  text = cli.usage(DOC, [fv[h.name] for h in fl.values()])
  assert text.splitlines() == ["Summary line.", "", "  python -m x --out=b", "  python -m x --fast", "", *FLAG_LINES]
  full = cli.usage(DOC, [fv[h.name] for h in fl.values()], full=True)
  assert full.splitlines() == ["Summary line.", "", "  python -m x --out=b", "  python -m x --fast", "", "Details.",
                               "", *FLAG_LINES]
  later = "Summary.\n\nWhat it measures.\n\nCPU:  python -m x --n=2\n\npython -m x --fast\n\nMore.\n\npython -m x"
  assert cli.usage(later, []).split("\n\n")[:4] == ["Summary.", "CPU:  python -m x --n=2", "python -m x --fast",
                                                  "flags:\n  --help, -h: this help; --helpfull: with the whole module docstring"]
  long = flags.DEFINE_string("long", None, "word " * 30, flag_values=fv)
  assert cli.usage("S.", [fv[long.name]], width=40).splitlines()[3:7] == [
      "  --long: word word word word word word", "      word word word word word word word",
      "      word word word word word word word", "      word word word word word word word"]
  value = flags.DEFINE_list("points", ["base@16000", "demos64@32000"], "points", flag_values=fv)
  assert cli.usage("S.", [fv[value.name]], width=30).splitlines()[3:5] == [  # a default is never split
      "  --points: points (default:", "      base@16000,demos64@32000)"]


def test_help_asked():
  assert cli.help_asked(["--out=x", "-h"]) == "short" and cli.help_asked(["--help"]) == "short"
  assert cli.help_asked(["--help", "--helpfull"]) == "full" and cli.help_asked(["-helpfull"]) == "full"
  assert cli.help_asked(["--out=x"]) is None and cli.help_asked(["--", "--help"]) is None
  assert cli.help_asked([]) is None and cli.help_asked(["--hel"]) is None


def test_run_main_help_exits_0_without_running(capsys):
  """The flags' help (this module's docstring on top), exit status 0; a bad flag is still exit status 1."""
  ran = []
  assert cli.run_main(_define, "x", ran.append, ["--out=b.json", "-h"]) == 0
  out = capsys.readouterr().out
  assert out.splitlines() == [__doc__, "", *FLAG_LINES] and not ran
  assert cli.run_main(_define, "x", ran.append, ["--nosuchflag"]) == 1
  assert "nosuchflag" in capsys.readouterr().err and not ran
  assert cli.run_main(_define, "x", lambda fl: fl["n"].value, ["--n=7"]) == 7
  with pytest.raises(SystemExit) as e:
    cli.parse_flags(_define, "x", ["--help"])
  assert e.value.code == 0 and capsys.readouterr().out == out


@pytest.mark.parametrize("args, says", [
    (["--preset=test", "--num_configs=3"], "the test preset has 2 heldout configurations"),
    (["--preset=test", "--set=num_particles=64"], "with --preset the env is the preset's own"),
])
def test_pour_on_a_preset_s_configurations_names_bad_input(args, says):
  proc = subprocess.run(["python", "-m", "experiments.pour", *args], capture_output=True, text=True, timeout=120)
  assert proc.returncode != 0 and says in proc.stderr + proc.stdout
