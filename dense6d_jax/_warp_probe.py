"""MJX's probe of its optional Warp backend, kept off the console where Warp is simply not installed.

Importing ``mujoco.mjx`` imports ``mujoco.mjx.warp``, which tries ``import warp`` and, where that fails,
``print``s "Failed to import warp: No module named 'warp'" and "Failed to import mujoco_warp: No module named
'warp'" to stdout (a print: no logging or warnings filter reaches it). ``install`` puts a finder on
``sys.meta_path`` that runs that one module's import with stdout captured and writes back every line of it but
those two: anything else it prints (Warp installed but failing to load, say) still reaches stdout.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import io
import re
import sys

MODULE = "mujoco.mjx.warp"
_ABSENT = re.compile(r"Failed to import (warp|mujoco_warp): No module named 'warp'")


def without_absent_warp(text: str) -> str:
  """``text`` less its lines that say only that the ``warp`` package is not installed."""
  return "".join(line for line in text.splitlines(keepends=True) if not _ABSENT.fullmatch(line.rstrip("\r\n")))


class _QuietLoader(importlib.abc.Loader):
  """The module's own loader, its ``exec_module`` run with stdout captured and filtered."""

  def __init__(self, loader):
    self._loader = loader

  def __getattr__(self, name):  # get_filename, get_resource_reader, ...: the wrapped loader's
    return getattr(self._loader, name)

  def create_module(self, spec):
    return self._loader.create_module(spec)

  def exec_module(self, module):
    out = io.StringIO()
    try:
      with contextlib.redirect_stdout(out):
        self._loader.exec_module(module)
    finally:
      sys.stdout.write(without_absent_warp(out.getvalue()))


class _Finder(importlib.abc.MetaPathFinder):
  """Finds ``MODULE`` as the finders after it on ``sys.meta_path`` do, with its loader wrapped; every other
  name is left to them."""

  def find_spec(self, name, path, target=None):
    if name != MODULE:
      return None
    for finder in sys.meta_path:
      spec = None if finder is self or not hasattr(finder, "find_spec") else finder.find_spec(name, path, target)
      if spec is not None:
        break
    else:
      return None
    if hasattr(spec.loader, "exec_module"):
      spec.loader = _QuietLoader(spec.loader)
    return spec


def install() -> None:
  """Filters the probe's messages from the import of ``mujoco.mjx`` that follows (once per process)."""
  if not any(isinstance(f, _Finder) for f in sys.meta_path):
    sys.meta_path.insert(0, _Finder())
