"""Every entry point in experiments/ and benchmarks/ answers ``--help`` and ``-h`` with its own docstring and
flags on stdout, exit status 0, and none prints MJX's "Failed to import warp" probe.

The entry points are found in the source (each module there with an ``if __name__ == "__main__":`` block), and
so are the flags each defines (every ``flags.DEFINE_*("name", ...)`` in it, or in a function it imports from
another module of experiments/ or benchmarks/ and calls), apart from the code that prints the help.

``python -m NAME ARGS`` is, in a fresh interpreter, ``runpy``'s run of NAME as ``__main__`` with ``sys.argv``
set to ARGS. Starting an interpreter per entry point costs seconds of imports each, so this file, run as a
script, is one fresh interpreter that imports the third-party libraries once and then forks a child per entry
point and help flag that does that run, its file descriptors 1 and 2 on files of their own: the exit status,
stdout and stderr are the child's. mujoco.mjx and the project's own modules are imported in each child, as
under ``python -m``, so MJX's warp probe runs there. Two commands also run as real ``python -m`` processes.
"""

from __future__ import annotations

import ast
import importlib.machinery
import importlib.util
import inspect
import io
import json
import os
import re
import runpy
import signal
import subprocess
import sys
import tempfile
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("experiments", "benchmarks")
HELP_ARGS = (("--help",), ("-h",))
# Importable only where their optional dependencies are installed.
NEEDS = {"benchmarks.torch_pointnet2": ("torch", "torch_geometric")}
# Imported once before the forks: the heavy third-party libraries the entry points load. Not mujoco.mjx,
# whose import runs the warp probe, nor anything of the project.
PRELOAD = ("numpy", "scipy.spatial", "networkx", "trimesh", "mujoco", "jax", "jax.numpy", "flax.linen", "optax",
           "orbax.checkpoint", "absl.app", "absl.flags", "matplotlib", "gymnasium")
PROBE = "mujoco.mjx.warp"  # the module whose import prints "Failed to import warp"
# Words of the probe's lines ("warps", in a help text, is none).
WARP = re.compile(r"(?i)failed to import|\bwarp\b|mujoco_warp")
CHILD_TIMEOUT_S = 120  # a help run that reaches the real work is killed (and fails its test)


# --- the driver: this file run as a script --------------------------------------------------------------------


def _as_main(name: str, args: list[str]) -> int:
  """``python -m name *args`` in this (forked) process: its exit status, as the interpreter would set it."""
  sys.argv = ["-m", *args]  # runpy replaces "-m" with the module's path, as python -m does
  try:
    runpy.run_module(name, run_name="__main__", alter_sys=True)
    return 0
  except SystemExit as e:
    if e.code is None or isinstance(e.code, int):
      return e.code or 0
    print(e.code, file=sys.stderr)
    return 1
  except BaseException:  # pylint: disable=broad-except
    traceback.print_exc()
    return 1


def _fork_run(name: str, args: list[str]) -> dict:
  """``_as_main`` in a forked child: its exit status, stdout, stderr, and whether it imported ``PROBE``."""
  with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err, tempfile.TemporaryFile() as probed:
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the child: never returns
      code = 1
      try:
        os.dup2(out.fileno(), 1)
        os.dup2(err.fileno(), 2)
        signal.alarm(CHILD_TIMEOUT_S)
        code = _as_main(name, args)
        sys.stdout.flush()
        sys.stderr.flush()
        os.write(probed.fileno(), b"1" if PROBE in sys.modules else b"0")
      finally:
        os._exit(code)  # pylint: disable=protected-access
    _, status = os.waitpid(pid, 0)
    files = []
    for f in (out, err, probed):
      f.seek(0)
      files.append(f.read().decode(errors="replace"))
  return {"name": name, "args": args, "code": os.waitstatus_to_exitcode(status), "out": files[0], "err": files[1],
          "probed": files[2] == "1"}


def _drive(runs: list[tuple[str, list[str]]]) -> dict:
  """The preload (what it printed) and ``_fork_run`` of each of ``runs``."""
  preload = io.StringIO()
  stdout, sys.stdout = sys.stdout, preload
  try:
    for module in PRELOAD:
      try:
        __import__(module)
      except ImportError:
        pass
  finally:
    sys.stdout = stdout
  assert PROBE not in sys.modules and "dense6d_jax" not in sys.modules, "the preload ran the probe"
  return {"preload_out": preload.getvalue(), "runs": [_fork_run(name, list(args)) for name, args in runs]}


if __name__ == "__main__":
  sys.path[0] = str(ROOT)  # as python -m has it: the directory it runs in, not this file's
  print(json.dumps(_drive(json.load(sys.stdin))))
  sys.exit(0)


# --- the tests ------------------------------------------------------------------------------------------------

import pytest  # pylint: disable=g-import-not-at-top,wrong-import-position


def _is_main_block(node) -> bool:
  return (isinstance(node, ast.If) and isinstance(node.test, ast.Compare) and isinstance(node.test.left, ast.Name)
          and node.test.left.id == "__name__" and isinstance(node.test.comparators[0], ast.Constant)
          and node.test.comparators[0].value == "__main__")


MODULES = {f"{package}.{path.stem}": ast.parse(path.read_text())
           for package in PACKAGES for path in sorted((ROOT / package).glob("*.py"))}
ENTRY_POINTS = sorted(name for name, tree in MODULES.items() if any(map(_is_main_block, tree.body)))


def _defines(tree: ast.AST) -> list[str]:
  """The names of the flags ``tree`` defines: ``flags.DEFINE_*("name", ...)``."""
  return [node.args[0].value for node in ast.walk(tree)
          if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
          and node.func.attr.startswith("DEFINE_") and isinstance(node.func.value, ast.Name)
          and node.func.value.id == "flags" and node.args and isinstance(node.args[0], ast.Constant)]


def _flag_names(name: str) -> list[str]:
  """The flags entry point ``name`` defines: in its own source, and in the functions it imports from another
  module of ``PACKAGES`` and calls."""
  tree = MODULES[name]
  names = _defines(tree)
  called = {n.func.id for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
  for node in tree.body:
    if isinstance(node, ast.ImportFrom) and node.module in MODULES:
      functions = {f.name: f for f in MODULES[node.module].body if isinstance(f, ast.FunctionDef)}
      for alias in node.names:
        if alias.name in functions and (alias.asname or alias.name) in called:
          names += _defines(functions[alias.name])
  return names


def _doc(name: str) -> str:
  return inspect.cleandoc(ast.get_docstring(MODULES[name], clean=False))


def _runnable(name: str) -> bool:
  return all(importlib.util.find_spec(m) is not None for m in NEEDS.get(name, ()))


def _env() -> dict:
  return dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]))


@pytest.fixture(scope="module")
def helped() -> dict:
  """``python -m NAME ARGS`` of every runnable entry point and each of ``HELP_ARGS``, by the driver:
  "runs": {(NAME, ARGS): its run}, and "preload_out": what the driver's preload printed."""
  runs = [(name, list(args)) for name in ENTRY_POINTS if _runnable(name) for args in HELP_ARGS]
  r = subprocess.run([sys.executable, __file__], input=json.dumps(runs), capture_output=True, text=True,
                     cwd=ROOT, env=_env(), timeout=60 * 10, check=False)
  assert r.returncode == 0, r.stderr[-3000:]
  result = json.loads(r.stdout)
  return {"preload_out": result["preload_out"],
          "runs": {(run["name"], tuple(run["args"])): run for run in result["runs"]}}


def test_every_runnable_module_is_an_entry_point():
  # A module with a main() but no __main__ block would not be run by python -m, nor covered here.
  for name, tree in MODULES.items():
    has_main = any(isinstance(n, ast.FunctionDef) and n.name == "main" for n in tree.body)
    assert not has_main or name in ENTRY_POINTS, f"{name} defines main() but has no __main__ block"
  assert {"experiments.train", "experiments.pour", "benchmarks.gym_fps", "benchmarks.bench_sim"} <= set(ENTRY_POINTS)
  assert not {"experiments.cli", "experiments.__init__", "benchmarks.gpu_check"} & set(ENTRY_POINTS)


@pytest.mark.parametrize("name", ENTRY_POINTS)
def test_help(name, helped):
  if not _runnable(name):
    pytest.skip(f"{name} imports {', '.join(NEEDS[name])}, not all installed here")
  names = _flag_names(name)
  assert names, f"{name} defines no flags (or defines them in a way this test does not read)"
  first = _doc(name).splitlines()[0]
  for args in HELP_ARGS:
    run = helped["runs"][name, args]
    assert run["code"] == 0, f"{name} {args[0]}: exit status {run['code']}\n{run['err'][-3000:]}"
    out = run["out"]
    assert out.startswith(first + "\n"), f"{name} {args[0]}:\n{out[:500]}"
    for flag in names:
      assert re.search(rf"(?m)^  --(\[no\])?{re.escape(flag)}:", out), f"{name} {args[0]} lacks --{flag}:\n{out}"
    assert re.search(r"(?m)^  --help, -h:", out)
    assert not WARP.search(out + run["err"]), f"{name} {args[0]}:\n{out}\n{run['err']}"
  assert helped["runs"][name, HELP_ARGS[1]]["out"] == helped["runs"][name, HELP_ARGS[0]]["out"]


def test_the_simulator_entry_points_ran_the_probe(helped):
  # Without it the no-warp assertions above would hold vacuously.
  assert not WARP.search(helped["preload_out"])
  probed = {name for (name, _), run in helped["runs"].items() if run["probed"]}
  assert {"experiments.pour", "benchmarks.bench_sim", "benchmarks.camera"} <= probed


def _python_m(*args) -> subprocess.CompletedProcess:
  """A real ``python -m``, its stderr merged into its stdout."""
  return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                        text=True, timeout=300, env=_env(), check=False)


@pytest.mark.parametrize("args", [("experiments.pour", "--help"), ("experiments.train", "-h")])
def test_a_command_starts_with_its_own_lines(args):
  # experiments.pour imports the simulator, and with it mujoco.mjx, before it reads its flags.
  r = _python_m(*args)
  assert r.returncode == 0, r.stdout
  assert r.stdout.splitlines()[:3] == _doc(args[0]).splitlines()[:3]
  assert not WARP.search(r.stdout)


def _exec_probe(spec) -> tuple[object, str]:
  """A fresh copy of mujoco.mjx.warp run by ``spec``'s loader: (the module, what it printed)."""
  module = importlib.util.module_from_spec(spec)
  out = io.StringIO()
  stdout, sys.stdout = sys.stdout, out
  try:
    spec.loader.exec_module(module)
  finally:
    sys.stdout = stdout
  return module, out.getvalue()


def test_the_probe_messages_are_dropped_and_only_they():
  import mujoco.mjx  # pylint: disable=g-import-not-at-top,unused-import
  from dense6d_jax import _warp_probe  # pylint: disable=g-import-not-at-top
  if importlib.util.find_spec("warp") is not None:
    pytest.skip("warp is installed here: the probe prints nothing to drop")
  path = sys.modules["mujoco.mjx"].__path__
  plain = importlib.machinery.PathFinder.find_spec(PROBE, path)
  module, printed = _exec_probe(plain)  # the probe as MJX ships it
  assert not module.WARP_INSTALLED
  assert printed == ("Failed to import warp: No module named 'warp'\n"
                     "Failed to import mujoco_warp: No module named 'warp'\n")
  quiet = next(f for f in sys.meta_path if type(f).__module__ == _warp_probe.__name__)
  module, printed = _exec_probe(quiet.find_spec(PROBE, path))  # behind install()'s finder
  assert not module.WARP_INSTALLED and printed == ""
  text = ("Failed to import warp: No module named 'warp'\nFailed to import warp: CUDA driver not found\n"
          "Failed to import mujoco_warp: No module named 'warp'\nother\n")
  assert _warp_probe.without_absent_warp(text) == "Failed to import warp: CUDA driver not found\nother\n"
