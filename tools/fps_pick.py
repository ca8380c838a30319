"""Which `fps_chunk` the paper queue trains with, from the timed `fpschunk` part's logs (tools/gpu_lease.sh).

  python -m tools.fps_pick TIMED_OUT_DIR [--margin=0.03]

Prints `--set fps_chunk=25` when 25 updates per FPS launch ran faster than 1 by more than the margin in both
of the 1-seed runs of fps_chunk=1 (before and after), else nothing. The option changes no number (the epoch
is bit-identical, tests/test_protocol.py), so this picks a speed only. The median epoch's updates/s of each
log is used, the first epoch left out (it may include the first launch's transfers).
"""
import pathlib
import re
import statistics
import sys

_UPS = re.compile(r"^.*epoch \d+/\d+ \| loss [^|]+\| ([0-9.]+) updates/s", re.M)


def median_ups(log: pathlib.Path) -> float | None:
  if not log.is_file():
    return None
  ups = [float(u) for u in _UPS.findall(log.read_text(errors="replace"))][1:]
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
