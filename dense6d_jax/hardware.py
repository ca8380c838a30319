"""What ran a measurement: the devices, the jax version, the host CPU and the code's commit, as stored with
every result."""

from __future__ import annotations

import os
import platform
import subprocess

import jax


def cpu_model() -> str:
  """The host CPU's model name (/proc/cpuinfo), else the platform's processor or machine name."""
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        if line.startswith("model name"):
          return line.split(":", 1)[1].strip()
  except OSError:
    pass
  return platform.processor() or platform.machine()


def describe() -> dict:
  """{"backend", "devices" (device kinds), "num_devices", "cpu", "cpu_count", "jax"}."""
  devs = jax.devices()
  return {"backend": jax.default_backend(), "devices": [d.device_kind for d in devs],
          "num_devices": len(devs), "cpu": cpu_model(), "cpu_count": os.cpu_count(), "jax": jax.__version__}


def code_commit() -> str:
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
