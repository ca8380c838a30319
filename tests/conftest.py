"""Shared test fixtures."""

import jax
import pytest

from dense6d_jax.models import _fused_mlp

# Errors that mean "this jax cannot target CUDA on this machine" (a skip), not a lowering bug.
_NO_CUDA = ("Unknown backend", "platform", "No supported GPU", "not supported for platform")


@pytest.fixture
def lower_for_cuda_or_skip():
  """``fn(*args) -> jax.export.Exported``: ``_fused_mlp.lower_for_cuda`` (the Pallas -> Triton lowering for
  an H100, on the CPU), skipping the test where this jax cannot target CUDA."""
  def lower(fn, *args):
    try:
      return _fused_mlp.lower_for_cuda(fn, *args)
    except Exception as e:  # noqa: BLE001 - only "this jax cannot target CUDA here" is a skip
      msg = str(e)
      if any(s in msg for s in _NO_CUDA):
        pytest.skip(f"jax {jax.__version__} cannot lower for cuda on this machine: {msg[:200]}")
      raise
  return lower
