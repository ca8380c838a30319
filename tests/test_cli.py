"""experiments.cli: the commit a record names."""
import subprocess

from experiments import cli


def test_git_commit_is_head_unless_named(monkeypatch):
  monkeypatch.delenv("DENSE6D_COMMIT", raising=False)
  head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
  assert cli.git_commit() == (head or "unknown")
  monkeypatch.setenv("DENSE6D_COMMIT", "abc1234")  # a copied tree's .git is not the code that was copied
  assert cli.git_commit() == "abc1234"
