"""Command-line helpers shared by the entry points (experiments/, benchmarks/, tools/): absl flags parsed
into fresh FlagValues, the command that reproduces a run and the commit it ran, compiler options."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from collections.abc import Sequence

from absl import app, flags

from dense6d_jax import overrides


def compiler_options(items: Sequence[str]) -> tuple[tuple[str, object], ...]:
  """``--compiler_option`` values ``["key=value", ...]`` -> ((key, value), ...), values as Python literals
  (``dense6d_jax.overrides.parse``); a malformed item raises ValueError naming the flag and the item."""
  try:
    return tuple(overrides.parse(list(items)).items())
  except ValueError as e:
    raise ValueError(f"--compiler_option: {e}") from None


def git_commit() -> str:
  """The short hash of the checkout's HEAD (the code a record was made with), or "unknown" outside git. Call
  it when the run starts: a commit made while it runs is not the code it ran. ``$DENSE6D_COMMIT``, where set,
  names it instead: for a copied tree whose ``.git`` is not the code that was copied (an export, a job's
  snapshot)."""
  if os.environ.get("DENSE6D_COMMIT"):
    return os.environ["DENSE6D_COMMIT"]
  try:
    return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                          check=True).stdout.strip()
  except (OSError, subprocess.CalledProcessError):
    return "unknown"


def command_line(module: str, fl: dict, repeatable: Sequence[str] = ()) -> str:
  """The command that reproduces an absl run: ``python -m module`` and every flag given (``fl``: name ->
  flag holder), a repeatable flag once per value, a list flag comma-joined, each item shell-quoted."""
  parts = []
  for name in fl:
    if fl[name].present:
      v = fl[name].value
      parts += [f"--{name}={x}" for x in v] if name in repeatable else [
          f"--{name}={','.join(v) if isinstance(v, list) else v}"]
  return " ".join([f"python -m {module}", *map(shlex.quote, parts)])


def parse_flags(define_flags, prog: str, argv: Sequence[str]) -> dict:
  """The flag holders of an absl entry point, ``define_flags(flag_values)``, parsed from ``argv`` (the flags,
  without the program name) into fresh ``FlagValues``: how tests and other code call its ``main`` without
  absl's process-wide FLAGS. A bad, missing or unexpected argument raises ValueError naming it."""
  fv = flags.FlagValues()
  fl = define_flags(fv)
  try:
    rest = fv([prog, *argv])
  except flags.Error as e:
    raise ValueError(str(e)) from None
  if len(rest) > 1:
    raise ValueError(f"unexpected arguments {rest[1:]}")
  return fl


def run_main(define_flags, prog: str, run, argv: Sequence[str] | None = None) -> int:
  """An entry point's ``main``: the flags in ``argv`` (without the program name; default ``sys.argv[1:]``)
  parsed by ``parse_flags``, then ``run(flag holders)``; a bad flag -> exit status 1 with the reason on
  stderr."""
  try:
    fl = parse_flags(define_flags, prog, sys.argv[1:] if argv is None else list(argv))
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  return run(fl)


def app_main(define_flags, run) -> None:
  """``python -m`` an entry point: its flags defined on absl's FLAGS, parsed by ``app.run``, then
  ``sys.exit(run(flag holders))``; a stray positional argument is a usage error."""
  fl = define_flags()

  def _main(argv):
    if len(argv) > 1:
      raise app.UsageError(f"unexpected arguments {argv[1:]}")
    sys.exit(run(fl))

  app.run(_main)
