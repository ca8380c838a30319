"""Pallas / Triton imports across jax versions, shared by every kernel module (private).

Pallas is optional at import time: the XLA paths must work without it, so `pl`, `pltriton` and
`TritonParams` are None where this jax lacks them. `TritonParams` is the Triton compiler-params class
(`CompilerParams` in newer jax, `TritonCompilerParams` in older).
"""

from __future__ import annotations

import jax

try:
  from jax.experimental import pallas as pl
except ImportError:  # pragma: no cover
  pl = None
try:
  from jax.experimental.pallas import triton as pltriton
  TritonParams = getattr(pltriton, "CompilerParams", None) or getattr(pltriton, "TritonCompilerParams")
except (ImportError, AttributeError):  # pragma: no cover
  pltriton = TritonParams = None


def on_gpu() -> bool:
  """Is the default backend a GPU?"""
  return jax.default_backend() in ("gpu", "cuda", "rocm")


def compiler_params(num_warps: int, num_stages: int, interpret: bool) -> dict:
  """`pallas_call` keyword arguments for Triton's launch parameters ({} when interpreting)."""
  if interpret or TritonParams is None:
    return {}
  return {"compiler_params": TritonParams(num_warps=num_warps, num_stages=num_stages)}


def resolve_impl(impl: str, impls, what: str = "impl") -> str:
  """"auto" -> "pallas" on a GPU backend, else "xla"; other names in `impls` are returned, an unknown
  one raises ValueError listing them (`what` names the option)."""
  if impl not in impls:
    raise ValueError(f"{what} must be one of {impls}, got {impl!r}")
  if impl == "auto":
    return "pallas" if on_gpu() else "xla"
  return impl
