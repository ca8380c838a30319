"""Which `fps_chunk` the paper queue trains with, from the timed `fpschunk` part's logs (tools/gpu_lease.sh).

  python -m tools.fps_pick TIMED_OUT_DIR [--margin=0.03]

Prints `--set fps_chunk=25` when 25 updates per FPS launch ran faster than 1 by more than the margin in both
of the 1-seed runs of fps_chunk=1 (before and after), else nothing. The option computes the same indices (the
epoch is bit-identical on a CPU, tests/test_protocol.py), so this picks a speed only. The median epoch's updates/s of each
log is used, the first epoch left out (it may include the first launch's transfers). A log is read from the
directory, or from its logs.tgz, where tools/gpu_common.sh's `pack_out` moves the part logs when the part ends.
"""
import pathlib
import re
import statistics
import sys
import tarfile

_UPS = re.compile(r"^.*epoch \d+/\d+ \| loss [^|]+\| ([0-9.]+) updates/s", re.M)


def _read(log: pathlib.Path) -> str | None:
  if log.is_file():
    return log.read_text(errors="replace")
  packed = log.parent / "logs.tgz"
  if packed.is_file():
    with tarfile.open(packed) as tar:
      for member in tar.getmembers():
        if pathlib.PurePath(member.name).name == log.name and member.isfile():
          return tar.extractfile(member).read().decode(errors="replace")
  return None


def median_ups(log: pathlib.Path) -> float | None:
  text = _read(log)
  if text is None:
    return None
  ups = [float(u) for u in _UPS.findall(text)][1:]
  return statistics.median(ups) if ups else None


def pick(out: pathlib.Path, margin: float = 0.03) -> str:
  base = [median_ups(out / f) for f in ("fps_chunk1_s1.log", "fps_chunk1_s1_again.log")]
  fast = median_ups(out / "fps_chunk25_s1.log")
  base = [b for b in base if b is not None]
  if fast is None or not base or fast <= max(base) * (1 + margin):
    return ""
  return "--set fps_chunk=25"


def main(argv: list[str]) -> int:
  if len(argv) < 2:
    print(__doc__, file=sys.stderr)
    return 2
  margin = 0.03
  for a in argv[2:]:
    if a.startswith("--margin="):
      margin = float(a.split("=", 1)[1])
  print(pick(pathlib.Path(argv[1]), margin))
  return 0


if __name__ == "__main__":
  sys.exit(main(sys.argv))
