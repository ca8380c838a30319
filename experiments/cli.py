"""Command-line helpers shared by the entry points (experiments/, benchmarks/, tools/): absl flags parsed
into fresh FlagValues, ``--help``, the command that reproduces a run and the commit it ran, compiler options.

Every entry point answers ``--help`` (or ``-h``) with the top of its module docstring (the summary and its
first ``python -m`` lines) and one entry per flag, and ``--helpfull`` with the whole docstring: on stdout,
exit status 0, before the entry point's work starts (absl's own ``--help`` exits 1 and knows no ``-h``)."""

from __future__ import annotations

import inspect
import os
import re
import shlex
import sys
import textwrap
from collections.abc import Sequence

from absl import app, flags

from dense6d_jax import hardware, overrides


def compiler_options(items: Sequence[str]) -> tuple[tuple[str, object], ...]:
  """``--compiler_option`` values ``["key=value", ...]`` -> ((key, value), ...), values as Python literals
  (``dense6d_jax.overrides.parse``); a malformed item raises ValueError naming the flag and the item."""
  try:
    return tuple(overrides.parse(list(items)).items())
  except ValueError as e:
    raise ValueError(f"--compiler_option: {e}") from None


def git_commit() -> str:
  """The code's commit, for records (`dense6d_jax.hardware.code_commit`: ``$DENSE6D_COMMIT`` or git's HEAD)."""
  return hardware.code_commit()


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


_HELP = ("-h", "-?", "--help", "-help", "--helpshort", "-helpshort")
_HELP_FULL = ("--helpfull", "-helpfull")


def help_asked(argv: Sequence[str]) -> str | None:
  """"full" where the flags in ``argv`` (without the program name) ask for ``--helpfull``, "short" for
  ``--help`` or ``-h`` (absl's other spellings too), else None; nothing after ``--`` is a flag."""
  asked = None
  for a in argv:
    if a == "--":
      break
    if a in _HELP_FULL:
      return "full"
    if a in _HELP:
      asked = "short"
  return asked


def _default(flag: flags.Flag) -> str | None:
  d = flag.default
  if d is None or (isinstance(d, (str, list, tuple)) and not d):
    return None
  if isinstance(d, bool):
    return str(d).lower()
  return ",".join(map(str, d)) if isinstance(d, (list, tuple)) else str(d)


def usage(doc: str | None, flag_list: Sequence[flags.Flag], full: bool = False, width: int = 120) -> str:
  """An entry point's help text: its module docstring ``doc`` (whole with ``full``, else the summary paragraph
  and the first paragraphs of ``python -m`` lines, one run of them), then each flag of ``flag_list`` on a line
  of its own (wrapped at ``width``): its name, help and default."""
  paragraphs = re.split(r"\n[ \t]*\n", inspect.cleandoc(doc or "").strip())
  if not full:
    examples = [i for i, p in enumerate(paragraphs) if i and "python -m" in p][:1]
    while examples and examples[-1] + 1 < len(paragraphs) and "python -m" in paragraphs[examples[-1] + 1]:
      examples.append(examples[-1] + 1)
    paragraphs = paragraphs[:1] + [paragraphs[i] for i in examples]
  lines = ["\n\n".join(paragraphs), "", "flags:"]
  for f in flag_list:
    default = _default(f)
    text = " ".join(f.help.split())
    if isinstance(f, flags.MultiFlag):  # absl's own note on a multi flag, said shorter
      text = text.removesuffix("; repeat this option to specify a list of values")
      text += "" if "repeatable" in text else " (repeatable)"
    text = f"--{'[no]' if f.boolean else ''}{f.name}: {text}"
    text += f" (default: {default})" if default is not None else ""
    lines += textwrap.wrap(text, width, initial_indent="  ", subsequent_indent="      ", break_long_words=False,
                           break_on_hyphens=False)
  lines.append("  --help, -h: this help; --helpfull: with the whole module docstring")
  return "\n".join(lines)


def _module_doc(obj) -> str | None:
  """The docstring of the module that defines ``obj`` (``__main__``'s when it is run with ``python -m``)."""
  return getattr(sys.modules.get(obj.__module__), "__doc__", None)


def _parse(define_flags, prog: str, argv: Sequence[str]) -> dict | str:
  """``parse_flags``'s flag holders, or the help text where ``argv`` asks for it."""
  fv = flags.FlagValues()
  fl = define_flags(fv)
  asked = help_asked(argv)
  if asked:
    return usage(_module_doc(define_flags), [fv[h.name] for h in fl.values()], full=asked == "full")
  try:
    rest = fv([prog, *argv])
  except flags.Error as e:
    raise ValueError(str(e)) from None
  if len(rest) > 1:
    raise ValueError(f"unexpected arguments {rest[1:]}")
  return fl


def parse_flags(define_flags, prog: str, argv: Sequence[str]) -> dict:
  """The flag holders of an absl entry point, ``define_flags(flag_values)``, parsed from ``argv`` (the flags,
  without the program name) into fresh ``FlagValues``: how tests and other code call its ``main`` without
  absl's process-wide FLAGS. A bad, missing or unexpected argument raises ValueError naming it; ``--help``,
  ``-h`` or ``--helpfull`` prints the entry point's help and raises SystemExit(0), as argparse does."""
  fl = _parse(define_flags, prog, argv)
  if isinstance(fl, str):
    print(fl)
    raise SystemExit(0)
  return fl


def run_main(define_flags, prog: str, run, argv: Sequence[str] | None = None) -> int:
  """An entry point's ``main``: the flags in ``argv`` (without the program name; default ``sys.argv[1:]``)
  parsed by ``parse_flags``, then ``run(flag holders)``; a bad flag -> exit status 1 with the reason on
  stderr; ``--help``, ``-h`` or ``--helpfull`` -> its help on stdout, exit status 0, ``run`` not called."""
  try:
    fl = _parse(define_flags, prog, sys.argv[1:] if argv is None else list(argv))
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  if isinstance(fl, str):
    print(fl)
    return 0
  return run(fl)


def _exit_if_help(doc: str | None, flag_list: Sequence[flags.Flag], argv: Sequence[str]) -> None:
  asked = help_asked(argv[1:])
  if asked:
    print(usage(doc, flag_list, full=asked == "full"))
    sys.exit(0)


def app_run(main, argv: Sequence[str] | None = None) -> None:
  """absl's ``app.run(main, argv)`` for an entry point whose flags are defined on absl's FLAGS by the module
  that defines ``main``; ``--help``, ``-h`` or ``--helpfull`` print that module's help (its docstring, its
  flags) on stdout and exit 0 before absl parses anything."""
  argv = sys.argv if argv is None else list(argv)
  module = main.__module__
  # absl files a flag under its defining module's name, and under sys.argv[0] for the __main__ module.
  fl = flags.FLAGS.get_flags_for_module(sys.argv[0] if module == "__main__" else module)
  _exit_if_help(_module_doc(main), fl, argv)
  app.run(main, argv=argv)


def app_main(define_flags, run) -> None:
  """``python -m`` an entry point: its flags defined on absl's FLAGS, parsed by ``app.run``, then
  ``sys.exit(run(flag holders))``; a stray positional argument is a usage error; ``--help``, ``-h`` or
  ``--helpfull`` print its help on stdout and exit 0."""
  fl = define_flags()
  _exit_if_help(_module_doc(define_flags), [flags.FLAGS[h.name] for h in fl.values()], sys.argv)

  def _main(argv):
    if len(argv) > 1:
      raise app.UsageError(f"unexpected arguments {argv[1:]}")
    sys.exit(run(fl))

  app.run(_main)
