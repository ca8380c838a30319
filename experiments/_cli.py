"""Shared command-line helpers of the entry points (private)."""

from __future__ import annotations

import ast
import shlex
from collections.abc import Sequence


def _split_top_level(text: str) -> list[str]:
  """Split on commas outside brackets, so ``a=(4,4),b=1`` gives two items."""
  items, depth, cur = [], 0, []
  for ch in text:
    depth += ch in "([{"
    depth -= ch in ")]}"
    if ch == "," and depth == 0:
      items.append("".join(cur))
      cur = []
    else:
      cur.append(ch)
  items.append("".join(cur))
  return [s.strip() for s in items if s.strip()]


def parse_overrides(spec: str | Sequence[str]) -> dict:
  """Config overrides -> dict. ``spec``: one string ``"a=1,b=(4, 4),c=x"`` (split on top-level commas) or
  a list of ``"key=value"`` items (each taken whole, so ``"water_dim_range=3,5"`` is one item). Values
  are Python literals, else bare strings. A malformed item raises ValueError naming it."""
  items = _split_top_level(spec) if isinstance(spec, str) else [s.strip() for s in spec if s.strip()]
  out = {}
  for item in items:
    key, sep, value = item.partition("=")
    if not sep or not key.strip():
      raise ValueError(f"override {item!r} is not of the form key=value")
    try:
      out[key.strip()] = ast.literal_eval(value.strip())
    except (ValueError, SyntaxError):
      out[key.strip()] = value.strip()
  return out


def compiler_options(items: Sequence[str]) -> tuple[tuple[str, object], ...]:
  """``--compiler_option`` values ``["key=value", ...]`` -> ((key, value), ...), values as Python literals
  (``parse_overrides``); a malformed item raises ValueError naming the flag and the item."""
  try:
    return tuple(parse_overrides(list(items)).items())
  except ValueError as e:
    raise ValueError(f"--compiler_option: {e}") from None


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
