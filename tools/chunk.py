r"""Carry a training work directory between device calls as a few small files (issue #6, chunked training).

  python -m tools.chunk pack --workdir=runs/table1_paper/rp_dense --out=$OUT/ckpt_rp_dense
  python -m tools.chunk unpack --src=carry/ckpt_rp_dense --workdir=runs/table1_paper/rp_dense

`pack` writes the work directory's latest checkpoint (`checkpoints/<epoch>/`, only that one: orbax keeps
several) and its top-level files (config.json, metrics.jsonl, summary.json, dataset.json, eval_*.json) as one
tar stream cut into parts of at most 15 MiB, `<name>.tar.part000, ...`, flat in `--out`, plus
`<name>.manifest.json` (epoch, part sizes and sha256s, the sha256 of the whole stream). `<name>` is the work
directory's base name. It refuses, saying how big the stream is, when that would take more than `--max_files`
files (parts + manifest; default 8) or `--max_mib` MiB (default 64): the limits on what comes back from a
device call.

`unpack` checks every part and the whole stream against the manifest, extracts into a temporary directory
beside `--workdir` and renames it into place (nothing half-written), refusing to replace a work directory
that already holds a newer epoch.

  python -m tools.chunk record --src=carry/ckpt_rp_dense --dest=results/runs/table1_paper

`record` verifies a pack the same way and keeps its small files only (config.json, metrics.jsonl,
summary.json, dataset.json, eval_*.json; no checkpoint) plus its manifest as `pack.manifest.json`, in
`<dest>/<name>/`, atomically, refusing to replace a record of a newer epoch. Committed, these records are
the run's lasting trace in the repository: `python -m experiments.table1 --assemble --workdir=<dest>`
tabulates them, and `tools/gpu_queue.sh` / `gpu_chunk.sh` read a complete one as "this run is done"
(so a finished run is never restarted from scratch on a machine that lacks its pack).

  python -m tools.chunk cache-save --cache=.jax_cache --out=$OUT/jax_cache.tar [--max_mib=12]
  python -m tools.chunk cache-load --src=carry/jax_cache.tar --cache=.jax_cache

JAX's persistent compilation cache (`JAX_COMPILATION_CACHE_DIR`) carried to the next machine: a fresh one
otherwise recompiles the demo rollout, the epoch and the evaluation (~2.5 min on an H200). `cache-save`
writes the cache's files as one tar (atomically); over --max_mib it keeps the most recently used entries
that fit (last compiled or hit: an entry's atime counts; those of earlier runs go first), and writes
nothing when none fits; `cache-load` extracts it into the cache directory (made if missing; entries
already there are kept). JAX keys each entry by the program, the jax version, the device kind and the flags, so on
another card the entries are simply not used.
  python -m tools.chunk after --files=F --logs=results/logs/<job>

`after` does all of it for one device call's reply (F: its files_at folder) in a second or two, since the
machine stays warm only ~30 s: verifies every returned pack before using any, copies each into
`carry/ckpt_<tag>/` and records it, puts `jax_cache.tar` into `carry/`, copies the logs, and prints the next
call's carry list with its size against the 64 MiB limit (unfinished packs only). When the list would
exceed 64 MiB (less 1 MiB of margin), `carry/jax_cache.tar` is trimmed to its most recently used entries
that fit, or left out.

  python -m tools.chunk stash carry/ckpt_flow carry/jax_cache.tar
  python -m tools.chunk restore [ckpt_flow jax_cache.tar]

`carry/` is untracked, and a new checkout of the repository has only what was committed, so the packs of
earlier jobs are gone from it. `stash` keeps carry items in git history without leaving them in
the working tree (which travels with every device call): one commit adds them under `ckpt_store/`, the
next removes them and updates `results/ckpt_store.json` (name -> that commit, epoch, size, sha256).
`restore` reads them back from that commit into `carry/`, checked against the sha256 and, for a pack,
its manifest. Stash the packs and the cache after the last GPU job of a working checkout.
Exit status 0, or 1 with the reason on stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import functools
import hashlib
import io
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile
import uuid
from pathlib import Path

from dense6d_jax.atomic import write_text as write_text_atomic
from dense6d_jax.data.dataset import replace_dir

MiB = 1 << 20
PART_BYTES = 15 * MiB
MAX_FILES = 8
MAX_BYTES = 64 * MiB
CARRY_MARGIN = 1 * MiB  # kept free in a call's carry (the working tree changes a little between calls)
FORMAT = "dense6d_jax.chunk"
_MANIFEST_RESERVE = 16 * 1024  # bytes counted for the manifest when checking the total
_NAME_OK = re.compile(r"^[A-Za-z0-9._-]+$")


class ChunkError(ValueError):
  """Packing or unpacking a work directory failed (too big, corrupted, newer epoch in place, ...)."""


# -------------------------------------------------------------------------------------------- helpers

def checkpoint_epochs(workdir: str | os.PathLike) -> list[int]:
  """Epochs of the complete checkpoints in `workdir/checkpoints` (orbax renames a checkpoint's temporary
  directory to `<epoch>` only once it is complete)."""
  d = Path(workdir) / "checkpoints"
  if not d.is_dir():
    return []
  return sorted(int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit())


def _members(workdir: Path) -> tuple[int, list[Path]]:
  """(latest epoch, files to pack relative to `workdir`, sorted)."""
  if not workdir.is_dir():
    raise ChunkError(f"work directory {workdir} does not exist")
  epochs = checkpoint_epochs(workdir)
  if not epochs:
    raise ChunkError(f"work directory {workdir} holds no checkpoint to pack")
  epoch = epochs[-1]
  files = [p.relative_to(workdir) for p in sorted(workdir.iterdir())
           if p.is_file() and not p.name.startswith(".") and not p.name.endswith(".tmp")]
  ck = workdir / "checkpoints" / str(epoch)
  files += [p.relative_to(workdir) for p in sorted(ck.rglob("*")) if p.is_file()]
  return epoch, files


class _PartWriter:
  """A write-only stream cut into parts of `part_bytes`; hashes the whole and each part. `open_part(i)`
  returns a binary file for part i (None: count and hash only)."""

  def __init__(self, part_bytes: int, open_part=None):
    self.part_bytes, self.open_part = part_bytes, open_part
    self.size, self.sha = 0, hashlib.sha256()
    self.parts: list[dict] = []  # {"bytes", "sha256"} as they are written
    self._file, self._hash, self._n = None, None, part_bytes

  def write(self, data) -> int:
    data = memoryview(data).cast("B")
    n = len(data)
    self.sha.update(data)
    self.size += n
    while len(data):
      if self._n == self.part_bytes:
        self._next()
      k = min(len(data), self.part_bytes - self._n)
      if self._file is not None:
        self._file.write(data[:k])
      self._hash.update(data[:k])
      self._n += k
      data = data[k:]
    return n

  def _next(self) -> None:
    self._finish()
    self._file = self.open_part(len(self.parts)) if self.open_part else None
    self._hash, self._n = hashlib.sha256(), 0
    self.parts.append({})

  def _finish(self) -> None:
    if self._hash is not None:
      self.parts[-1].update(bytes=self._n, sha256=self._hash.hexdigest())
      if self._file is not None:
        self._file.close()
    self._file, self._hash = None, None

  def close(self) -> None:
    self._finish()


def _write_tar(workdir: Path, files: list[Path], sink) -> None:
  def clean(info: tarfile.TarInfo) -> tarfile.TarInfo:
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info
  with tarfile.open(fileobj=sink, mode="w|", format=tarfile.PAX_FORMAT) as tar:
    for rel in files:
      tar.add(workdir / rel, arcname=rel.as_posix(), recursive=False, filter=clean)


def _part_name(name: str, i: int) -> str:
  return f"{name}.tar.part{i:03d}"


# ----------------------------------------------------------------------------------------------- pack

def pack(workdir: str | os.PathLike, out: str | os.PathLike, *, name: str | None = None,
         part_bytes: int = PART_BYTES, max_files: int = MAX_FILES, max_bytes: int = MAX_BYTES) -> dict:
  """Packs `workdir`'s latest checkpoint and top-level files into `out`; returns the manifest.

  Raises:
    ChunkError: no checkpoint, a bad name, or the stream would need more than `max_files` files (parts +
      manifest) or `max_bytes` bytes in all (the message says how big it is).
  """
  workdir, out = Path(workdir), Path(out)
  name = name or workdir.resolve().name
  if not _NAME_OK.match(name):
    raise ChunkError(f"name {name!r} may hold only letters, digits, '.', '_' and '-' (pass --name)")
  epoch, files = _members(workdir)
  counter = _PartWriter(part_bytes)  # first pass: the exact stream size, before anything is written
  _write_tar(workdir, files, counter)
  counter.close()
  n_files, total = len(counter.parts) + 1, counter.size + _MANIFEST_RESERVE
  if n_files > max_files or total > max_bytes:
    raise ChunkError(
        f"packing {workdir} (checkpoint of epoch {epoch}, {len(files)} files) gives a {counter.size / MiB:.1f} "
        f"MiB stream = {len(counter.parts)} part(s) of <= {part_bytes / MiB:.4g} MiB + a manifest = {n_files} files; "
        f"the limit is {max_files} files and {max_bytes / MiB:.4g} MiB in all (what a device call can return). "
        "Train fewer seeds per work directory (a paper-scale seed's checkpoint is ~15 MiB)")
  out.mkdir(parents=True, exist_ok=True)
  tag = uuid.uuid4().hex[:8]
  tmp = lambda i: out / f".{_part_name(name, i)}.{tag}.tmp"
  writer = _PartWriter(part_bytes, lambda i: open(tmp(i), "wb"))
  try:
    _write_tar(workdir, files, writer)
    writer.close()
    if writer.sha.hexdigest() != counter.sha.hexdigest():
      raise ChunkError(f"{workdir} changed while it was being packed; pack it again once training has stopped")
    for i in range(len(writer.parts)):
      os.replace(tmp(i), out / _part_name(name, i))
  finally:
    writer.close()
    for i in range(len(writer.parts)):
      if tmp(i).exists():
        tmp(i).unlink()
  keep = {_part_name(name, i) for i in range(len(writer.parts))}
  for stale in out.glob(f"{name}.tar.part*"):  # parts of an earlier, longer pack of the same name
    if stale.name not in keep:
      stale.unlink()
  summary = {}
  if (workdir / "summary.json").is_file():
    try:
      summary = json.loads((workdir / "summary.json").read_text())
    except json.JSONDecodeError:
      summary = {}
  manifest = {
      "format": FORMAT, "version": 1, "name": name, "workdir": str(workdir), "epoch": epoch,
      "complete": summary.get("complete") if summary.get("epoch") == epoch else None,
      "epochs": summary.get("epochs"), "bytes": writer.size, "sha256": writer.sha.hexdigest(),
      "parts": [{"file": _part_name(name, i), **p} for i, p in enumerate(writer.parts)],
      "members": [f.as_posix() for f in files],
      "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
  }
  write_text_atomic(out / f"{name}.manifest.json", json.dumps(manifest, indent=1) + "\n")
  return manifest


# --------------------------------------------------------------------------------------------- unpack

class _PartReader(io.RawIOBase):
  """The parts read back as one stream."""

  def __init__(self, paths: list[Path]):
    self._paths, self._i, self._f = list(paths), 0, None

  def readable(self) -> bool:
    return True

  def readinto(self, b) -> int:
    while self._i < len(self._paths):
      if self._f is None:
        self._f = open(self._paths[self._i], "rb")
      n = self._f.readinto(b)
      if n:
        return n
      self._f.close()
      self._f, self._i = None, self._i + 1
    return 0

  def close(self) -> None:
    if self._f is not None:
      self._f.close()
    super().close()


def find_manifest(src: Path, name: str | None = None) -> Path:
  if name:
    m = src / f"{name}.manifest.json"
    if not m.is_file():
      raise ChunkError(f"{src} holds no manifest {m.name}")
    return m
  found = sorted(src.glob("*.manifest.json")) if src.is_dir() else []
  if len(found) != 1:
    raise ChunkError(f"{src} holds {len(found)} manifests ({', '.join(p.name for p in found) or 'none'}); "
                     "expected exactly one (pass --name)" if src.is_dir() else f"{src} is not a directory")
  return found[0]


def verify(src: str | os.PathLike, name: str | None = None) -> dict:
  """The manifest in `src`, after checking every part's size and sha256 and the whole stream's sha256."""
  src = Path(src)
  mpath = find_manifest(src, name)
  try:
    manifest = json.loads(mpath.read_text())
  except json.JSONDecodeError as e:
    raise ChunkError(f"{mpath} cannot be parsed: {e}") from None
  if manifest.get("format") != FORMAT:
    raise ChunkError(f"{mpath} is not a {FORMAT} manifest")
  whole = hashlib.sha256()
  for part in manifest["parts"]:
    p = src / part["file"]
    if not p.is_file():
      raise ChunkError(f"part {p} is missing (the manifest lists {len(manifest['parts'])} parts)")
    data = p.read_bytes()
    if len(data) != part["bytes"]:
      raise ChunkError(f"part {p} is {len(data)} bytes, the manifest says {part['bytes']}: truncated or "
                       "corrupted; fetch the files again")
    if hashlib.sha256(data).hexdigest() != part["sha256"]:
      raise ChunkError(f"part {p} fails its sha256 check (corrupted); fetch the files again")
    whole.update(data)
  if whole.hexdigest() != manifest["sha256"]:
    raise ChunkError(f"the stream of {mpath.name}'s parts fails its sha256 check (parts mixed from different "
                     "packs?); fetch the files again")
  return manifest


def unpack(src: str | os.PathLike, workdir: str | os.PathLike, *, name: str | None = None) -> dict:
  """Verifies and extracts a pack from `src` into `workdir` (atomically); returns the manifest.

  Raises:
    ChunkError: a missing, truncated or corrupted part, or `workdir` already holds a newer epoch.
  """
  src, workdir = Path(src), Path(workdir)
  manifest = verify(src, name)
  epoch = int(manifest["epoch"])
  have = checkpoint_epochs(workdir)
  if have and have[-1] > epoch:
    raise ChunkError(f"work directory {workdir} holds the checkpoint of epoch {have[-1]}, newer than the packed "
                     f"epoch {epoch}: not replaced (move it away, or unpack into another --workdir)")
  workdir.parent.mkdir(parents=True, exist_ok=True)
  tmp = workdir.parent / f".{workdir.name}.unpack-{uuid.uuid4().hex[:8]}"
  tmp.mkdir()
  try:
    reader = _PartReader([src / p["file"] for p in manifest["parts"]])
    with tarfile.open(fileobj=io.BufferedReader(reader, 1 << 20), mode="r|") as tar:
      tar.extractall(tmp, filter="data")  # refuses absolute paths, '..', links out of tmp
    if checkpoint_epochs(tmp) != [epoch]:
      raise ChunkError(f"the pack in {src} holds checkpoints {checkpoint_epochs(tmp)}, its manifest says epoch "
                       f"{epoch}")
    replace_dir(tmp, workdir)
  finally:
    if tmp.exists():
      shutil.rmtree(tmp, ignore_errors=True)
  return manifest


RECORD_MANIFEST = "pack.manifest.json"


def record(src: str | os.PathLike, dest: str | os.PathLike, *, name: str | None = None) -> Path:
  """Verifies the pack in `src` and writes its top-level files + manifest to `dest/<name>/` (atomically),
  keeping the `*.log` files an earlier record there holds (the chunks' logs).

  Raises:
    ChunkError: a bad pack, or `dest/<name>` already records a newer epoch.
  """
  src, dest = Path(src), Path(dest)
  manifest = verify(src, name)
  stem = manifest.get("name") or Path(manifest["workdir"]).name
  if not _NAME_OK.match(stem):
    raise ChunkError(f"the pack's name {stem!r} is not a plain file name")
  target = dest / stem
  old = target / RECORD_MANIFEST
  old_epoch = int(json.loads(old.read_text()).get("epoch", -1)) if old.is_file() else -1
  if old_epoch > int(manifest["epoch"]):
    raise ChunkError(f"{target} records epoch {old_epoch}, newer than the pack's {manifest['epoch']}: "
                     "not replaced")
  dest.mkdir(parents=True, exist_ok=True)
  tmp = dest / f".{stem}.record-{uuid.uuid4().hex[:8]}"
  tmp.mkdir()
  try:
    reader = _PartReader([src / p["file"] for p in manifest["parts"]])
    with tarfile.open(fileobj=io.BufferedReader(reader, 1 << 20), mode="r|") as tar:
      for member in tar:
        if member.isfile() and "/" not in member.name.strip("./") and member.name.endswith((".json", ".jsonl")):
          tar.extract(member, tmp, filter="data")
    if not (tmp / "config.json").is_file():
      raise ChunkError(f"the pack in {src} holds no config.json")
    write_text_atomic(tmp / RECORD_MANIFEST, json.dumps(manifest, indent=1) + "\n")
    # The chunk logs committed beside an earlier record of this run (`chunk_<card>_<commit>_<date>.log`) are
    # its history: the new record keeps them.
    for log in (sorted(target.glob("*.log")) if target.is_dir() else []):
      shutil.copy2(log, tmp / log.name)
    replace_dir(tmp, target)
  finally:
    if tmp.exists():
      shutil.rmtree(tmp, ignore_errors=True)
  return target


def _tar_entry_bytes(name: str, size: int) -> int:
  """Bytes one regular file takes in a GNU-format tar: its header, a long-name record when the name needs
  one, and the data padded to 512."""
  long_name = 0 if len(name.encode()) < 100 else 512 + -(-(len(name.encode()) + 1) // 512) * 512
  return 512 + long_name + -(-size // 512) * 512


def _tar_total_bytes(entry_bytes: int) -> int:
  """A tar's size from its entries' bytes: two zero blocks at the end, padded to tarfile's 10240 record."""
  return -(-(entry_bytes + 1024) // tarfile.RECORDSIZE) * tarfile.RECORDSIZE


def _write_newest(entries: list[tuple[str, float, int, object]], out: Path, max_bytes: int) -> dict:
  """Writes the newest `entries` (arcname, time of last use, size, open_fn) that fit in `max_bytes` as one
  GNU tar at `out` (atomically; the time is each entry's mtime there, as an integer, so no per-file pax
  records), dropping the oldest first. Returns {"saved", "files", "bytes", "dropped"}; nothing is written
  when no entry fits."""
  entries = sorted(entries, key=lambda e: (-e[1], e[0]))  # newest first; ties by name, deterministic
  keep, used = [], 0
  for e in entries:
    b = _tar_entry_bytes(e[0], e[2])
    if _tar_total_bytes(used + b) > max_bytes:
      break
    keep.append(e)
    used += b
  if not keep:
    return {"saved": False, "files": len(entries), "bytes": sum(e[2] for e in entries), "dropped": len(entries)}
  out.parent.mkdir(parents=True, exist_ok=True)
  tmp = out.parent / f".{out.name}.{uuid.uuid4().hex[:8]}"
  try:
    with tarfile.open(tmp, "w", format=tarfile.GNU_FORMAT) as tar:
      for name, mtime, size, open_fn in keep:
        info = tarfile.TarInfo(name)
        info.size, info.mtime, info.mode = size, int(mtime), 0o644
        with open_fn() as f:
          tar.addfile(info, f)
    if tmp.stat().st_size > max_bytes:  # the size model above is exact for regular files; never trust it blindly
      raise ChunkError(f"the cache tar came out at {tmp.stat().st_size} bytes, over its {max_bytes} limit")
    os.replace(tmp, out)
  finally:
    if tmp.exists():
      tmp.unlink()
  return {"saved": True, "files": len(keep), "bytes": out.stat().st_size, "dropped": len(entries) - len(keep)}


def cache_save(cache: str | os.PathLike, out: str | os.PathLike, max_bytes: int) -> dict:
  """Tars the files of the compilation cache `cache` into `out` (atomically). When they would exceed
  `max_bytes`, the most recently used that fit are written and the rest dropped; nothing is written when
  there are none or not even one fits. Returns {"saved", "files", "bytes", "dropped"} (bytes: of the tar
  when saved, else of the cache's files).

  "Used" is the later of an entry's mtime (when it was compiled, or the time the carried tar recorded, which
  `cache_load` restores as both mtime and atime) and its atime: JAX's cache (without its LRU eviction, the
  default) never touches an entry it hits, but reading it moves the file's atime past its mtime on the usual
  relatime/strictatime mounts. Ranking by mtime alone would drop first exactly the entries every call
  hits (the demo rollout, compiled once and loaded ever after) in favour of new compiles. The tar records
  that time as the entry's mtime, so `cache_trim` and the next machine keep the ranking; our own reads here restore each
  file's atime, so a second save on a warm machine still sees only JAX's hits. On a noatime mount this falls
  back to mtime order."""
  cache, out = Path(cache), Path(out)
  files = sorted(f for f in cache.rglob("*") if f.is_file()) if cache.is_dir() else []
  stats = {f: f.stat() for f in files}

  @contextlib.contextmanager
  def read(f, st):
    try:
      with open(f, "rb") as fh:
        yield fh
    finally:
      try:  # undo our own read's atime update
        os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
      except OSError:
        pass

  entries = [(str(f.relative_to(cache)), max(st.st_mtime, st.st_atime), st.st_size,
              functools.partial(read, f, st)) for f, st in stats.items()]
  if not entries:
    return {"saved": False, "files": 0, "bytes": 0, "dropped": 0}
  return _write_newest(entries, out, max_bytes)


def cache_trim(src: str | os.PathLike, out: str | os.PathLike, max_bytes: int) -> dict:
  """Rewrites the cache tar `src` as `out` (may be the same path) holding its most recently used entries
  (the tar's mtimes, as `cache_save` wrote them) that fit in `max_bytes`. Returns the same dict."""
  src, out = Path(src), Path(out)
  with tarfile.open(src, "r") as tar:
    members = [m for m in tar if m.isfile()]
    data = {m.name: tar.extractfile(m).read() for m in members}
  entries = [(m.name, m.mtime, m.size, (lambda b=data[m.name]: io.BytesIO(b))) for m in members]
  if not entries:
    return {"saved": False, "files": 0, "bytes": 0, "dropped": 0}
  return _write_newest(entries, out, max_bytes)


def cache_load(src: str | os.PathLike, cache: str | os.PathLike) -> int:
  """Extracts the tar `src` into the cache directory `cache`, keeping entries already there; returns the
  number of files added."""
  src, cache = Path(src), Path(cache)
  cache.mkdir(parents=True, exist_ok=True)
  added = 0
  with tarfile.open(src, "r") as tar:
    for member in tar:
      if member.isfile() and not (cache / member.name).exists():
        tar.extract(member, cache, filter="data")
        added += 1
  return added


def _tracked_bytes(repo: Path) -> int | None:
  """Bytes of the files git tracks in `repo` (they travel with every device call), or None without git."""
  try:
    names = subprocess.run(["git", "ls-files", "-z"], cwd=repo, capture_output=True, check=True).stdout
  except (OSError, subprocess.CalledProcessError):
    return None
  return sum((repo / n).stat().st_size for n in names.decode().split("\0") if n and (repo / n).is_file())


def _path_bytes(p: Path) -> int:
  return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else p.stat().st_size


_CHUNK_HEAD = re.compile(r"^== gpu_chunk .* commit=([0-9a-f]{7,40}) (\d{4}-\d{2}-\d{2})T", re.M)
_CARD = re.compile(r"^NVIDIA ([A-Z]+\d+[A-Z]?)\b", re.M)  # H100, H200, A100, L40S


def chunk_log(text: str) -> tuple[str, str] | None:
  """A queue's chunk log (`tools/gpu_chunk.sh`'s output) as committed beside its record: (file name, text)
  with the name `chunk_<card>_<commit>_<date>.log` from the log's first `== gpu_chunk` header and the card's
  `nvidia-smi` line, and the text without absl's I/W lines; None when the log names no commit or card."""
  head, card = _CHUNK_HEAD.search(text), _CARD.search(text)
  if not head or not card:
    return None
  kept = "".join(ln for ln in text.splitlines(keepends=True) if not ln.startswith(("I1", "W1")))
  return f"chunk_{card.group(1).lower()}_{head.group(1)[:7]}_{head.group(2)}.log", kept


def _lease_member(tgz: Path, name: str) -> str | None:
  """The text of member `name` of a lease's tarball, or None (no tarball, no such member)."""
  if not tgz.is_file():
    return None
  with tarfile.open(tgz, "r:gz") as tar:
    try:
      f = tar.extractfile(name)
    except KeyError:
      return None
    return f.read().decode(errors="replace") if f is not None else None


def after(files_at: str | os.PathLike, *, carry: str | os.PathLike = "carry",
          records: str | os.PathLike = "results/runs/table1_paper", logs: str | os.PathLike | None = None,
          repo: str | os.PathLike = ".") -> dict:
  """Everything to do with a device call's returned files, in one step (the machine stays warm ~30 s):
  verifies every returned pack `files_at/ckpt_<tag>/` (all before any is used) and copies it into
  `carry/ckpt_<tag>/` (atomically; refused when carry holds a newer epoch), records it under `records`,
  writes each pack's chunk log from `lease.tgz` (`t1_<tag>.log`) beside its record (`chunk_log`), puts a
  readable `jax_cache.tar` at `carry/jax_cache.tar`, copies the call's top-level logs into `logs`,
  and returns what the next call should carry: the pre-installed MuJoCo (`carry/site.tar.xz`, else
  `.whl`), every unfinished pack in carry, the cache, with their sizes (+ the tracked files) against the
  64 MiB a call carries. Paths in the result are relative to `repo`.
  """
  files_at, carry, repo = Path(files_at), Path(carry), Path(repo)
  if not files_at.is_dir():
    raise ChunkError(f"{files_at} is not a directory (pass the reply's files_at folder)")
  packs = sorted(d for d in files_at.glob("ckpt_*") if d.is_dir())
  manifests = {d.name: verify(d) for d in packs}  # every pack checked before anything is replaced
  carry.mkdir(parents=True, exist_ok=True)
  out: dict = {"packs": [], "cache": None, "logs": []}
  for d in packs:
    m, target = manifests[d.name], carry / d.name
    have = [json.loads(f.read_text()).get("epoch", -1) for f in target.glob("*.manifest.json")] if target.is_dir() else []
    if have and max(have) > int(m["epoch"]):
      raise ChunkError(f"{target} holds epoch {max(have)}, newer than the returned pack's {m['epoch']}: not "
                       "replaced (are these the files of an older call?)")
    tmp = carry / f".{d.name}.after-{uuid.uuid4().hex[:8]}"
    try:
      shutil.copytree(d, tmp)
      for f in [tmp, *tmp.iterdir()]:
        f.chmod(f.stat().st_mode | 0o200)  # the reply's files and folder are read-only; ours must not be
      replace_dir(tmp, target)
    finally:
      if tmp.exists():
        shutil.rmtree(tmp, ignore_errors=True)
    rec = record(target, records)
    out["packs"].append({"tag": d.name, "epoch": int(m["epoch"]), "complete": bool(m.get("complete")),
                         "record": str(rec)})
    # gpu_lease.sh's lease.tgz holds the chunk's log as t1_<tag>.log: it goes beside the record.
    log = _lease_member(files_at / "lease.tgz", f"t1_{d.name.removeprefix('ckpt_')}.log")
    named = chunk_log(log) if log is not None else None
    if named:
      write_text_atomic(rec / named[0], named[1])
      out["packs"][-1]["chunk_log"] = str(rec / named[0])
  cache = files_at / "jax_cache.tar"
  if cache.is_file():
    with tarfile.open(cache, "r") as tar:
      n = sum(1 for t in tar if t.isfile())  # readable to the end, or TarError
    tmp = carry / f".jax_cache.tar.{uuid.uuid4().hex[:8]}"
    shutil.copyfile(cache, tmp)
    os.replace(tmp, carry / "jax_cache.tar")
    out["cache"] = {"files": n, "bytes": cache.stat().st_size}
  if logs is not None:
    logs = Path(logs)
    for f in sorted(files_at.iterdir()):
      if f.is_file() and f.suffix in (".log", ".txt", ".json", ".tgz", ".md") and f.name != "jax_cache.tar":
        logs.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(f, logs / f.name)
        out["logs"].append(str(logs / f.name))
  nxt = []
  site = carry / "site.tar.xz"
  nxt.append(site if site.is_file() else repo / ".whl")
  for d in sorted(carry.glob("ckpt_*")):
    ms = sorted(d.glob("*.manifest.json"))
    if d.is_dir() and ms and not json.loads(ms[0].read_text()).get("complete"):
      nxt.append(d)
  if (carry / "jax_cache.tar").is_file():
    nxt.append(carry / "jax_cache.tar")
  nxt = [p for p in nxt if p.exists()]
  tracked = _tracked_bytes(repo)
  cache_path = carry / "jax_cache.tar"
  if cache_path in nxt:  # the cache is the one optional item: trimmed (oldest entries out) to fit, or left out
    room = MAX_BYTES - CARRY_MARGIN - (tracked or 0) - sum(_path_bytes(p) for p in nxt if p != cache_path)
    if _path_bytes(cache_path) > room:
      t = cache_trim(cache_path, cache_path, room) if room > 0 else {"saved": False, "files": 0, "dropped": 0}
      if not t["saved"]:
        nxt.remove(cache_path)
      out["cache_trimmed"] = {"room_bytes": max(room, 0), **t}
  rel = lambda p: os.path.relpath(p, repo)
  out["next_carry"] = [rel(p) for p in nxt]
  out["next_carry_bytes"] = {rel(p): _path_bytes(p) for p in nxt}
  out["tracked_bytes"] = tracked
  out["next_total_bytes"] = sum(out["next_carry_bytes"].values()) + (out["tracked_bytes"] or 0)
  return out


# ------------------------------------------------------------------- durable copies in git history

STORE = "ckpt_store"  # where `stash` puts the files in the one commit that holds them
STORE_INDEX = "results/ckpt_store.json"  # tracked: name -> the commit holding it


def _git(repo: Path, *args: str, binary: bool = False):
  """git's stdout (str, or bytes with `binary`); ChunkError with git's message when it fails."""
  try:
    r = subprocess.run(["git", *args], cwd=repo, capture_output=True)
  except OSError as e:
    raise ChunkError(f"git cannot be run: {e}") from None
  if r.returncode:
    msg = (r.stderr or r.stdout).decode(errors="replace").strip()
    raise ChunkError(f"`git {' '.join(args)}` failed in {repo}: {msg}")
  return r.stdout if binary else r.stdout.decode()


def _tree_sha256(p: Path) -> str:
  """sha256 over a file, or over a folder's files (their relative names and bytes, in sorted order)."""
  digest = hashlib.sha256()
  for f in sorted(f for f in ([p] if p.is_file() else p.rglob("*")) if f.is_file()):
    digest.update(f.relative_to(p.parent).as_posix().encode() + b"\0" + f.read_bytes())
  return digest.hexdigest()


def stash(paths: list[str | os.PathLike], *, repo: str | os.PathLike = ".") -> dict:
  """Keeps carry/ items (packs `ckpt_<tag>/`, `jax_cache.tar`) in git history, out of the working tree.

  The carry folder is untracked, so a new checkout of the repository does not have it (a new checkout lost the
  packs that way), and a tracked pack would travel with every device call (64 MiB in all). So two commits:
  the first adds the items under `ckpt_store/<name>` (a pack is verified first); the second removes them
  again and writes `results/ckpt_store.json` naming, for each, the first commit, its epoch, size and
  sha256. `restore` brings them back from there. Both commits name only these paths (`git commit --
  <paths>`), so anything else staged stays staged. Returns the index entries written.
  """
  repo = Path(repo).resolve()
  items = []
  for p in map(Path, paths):
    p = p.resolve()
    if not p.exists():
      raise ChunkError(f"{p} does not exist")
    if not _NAME_OK.match(p.name):
      raise ChunkError(f"{p.name!r} is not a plain file name")
    m = verify(p) if p.is_dir() else None
    items.append((p, m))
  if not items:
    raise ChunkError("nothing to stash")
  store = repo / STORE
  if store.exists() and _git(repo, "ls-files", STORE).strip():
    raise ChunkError(f"{store} is tracked already (an earlier stash half-done?): commit or remove it first")
  shutil.rmtree(store, ignore_errors=True)
  store.mkdir()
  names = []
  for p, _ in items:
    (shutil.copytree if p.is_dir() else shutil.copyfile)(p, store / p.name)
    names.append(f"{STORE}/{p.name}")
  _git(repo, "add", "-f", "--", *names)
  _git(repo, "commit", "-q", "-m", f"ckpt_store: {', '.join(p.name for p, _ in items)} (durable copy; "
       "the next commit takes it out of the working tree)", "--", *names)
  commit = _git(repo, "rev-parse", "HEAD").strip()
  index_path = repo / STORE_INDEX
  index = json.loads(index_path.read_text()) if index_path.is_file() else {}
  now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
  for p, m in items:
    index[p.name] = {"commit": commit, "stored": now, "bytes": _path_bytes(p), "sha256": _tree_sha256(p),
                     **({"epoch": int(m["epoch"]), "complete": bool(m.get("complete"))} if m else {})}
  _git(repo, "rm", "-r", "-q", "--", *names)
  shutil.rmtree(store, ignore_errors=True)
  write_text_atomic(index_path, json.dumps(index, indent=1, sort_keys=True) + "\n")
  _git(repo, "add", "--", STORE_INDEX)
  _git(repo, "commit", "-q", "-m", f"ckpt_store: {', '.join(p.name for p, _ in items)} out of the working tree "
       f"(kept in {commit[:12]}; {STORE_INDEX} says where)", "--", *names, STORE_INDEX)
  return {p.name: index[p.name] for p, _ in items}


def restore(names: list[str] | None = None, *, carry: str | os.PathLike = "carry",
            repo: str | os.PathLike = ".") -> dict:
  """Brings stashed items back from git history into `carry/` (atomically, each verified), as named in
  `results/ckpt_store.json`; default: every unfinished pack and the compilation cache. An item already in
  carry is replaced only by a newer or equal epoch. Returns {name: index entry} of what was restored.
  """
  repo, carry = Path(repo).resolve(), Path(carry).resolve()
  index_path = repo / STORE_INDEX
  if not index_path.is_file():
    raise ChunkError(f"{index_path} does not exist: nothing was stashed in this repository")
  index = json.loads(index_path.read_text())
  if names is None:
    names = sorted(n for n, e in index.items() if not e.get("complete", False))
  unknown = [n for n in names if n not in index]
  if unknown:
    raise ChunkError(f"not in {STORE_INDEX}: {', '.join(unknown)} (stashed: {', '.join(sorted(index)) or 'none'})")
  carry.mkdir(parents=True, exist_ok=True)
  done = {}
  for n in names:
    e, target = index[n], carry / n
    if target.is_dir():
      have = [json.loads(f.read_text()).get("epoch", -1) for f in target.glob("*.manifest.json")]
      if have and max(have) > e.get("epoch", -1):
        raise ChunkError(f"{target} holds epoch {max(have)}, newer than the stashed {e.get('epoch')}: not replaced")
    tmp = carry / f".{n}.restore-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
      try:
        blob = _git(repo, "archive", "--format=tar", e["commit"], f"{STORE}/{n}", binary=True)
      except ChunkError as err:
        raise ChunkError(f"commit {e['commit'][:12]} does not hold {STORE}/{n} (a shallow clone? `git fetch "
                         f"--unshallow`): {err}") from None
      with tarfile.open(fileobj=io.BytesIO(blob), mode="r:") as tar:
        tar.extractall(tmp, filter="data")
      got = tmp / STORE / n
      if _tree_sha256(got) != e["sha256"]:
        raise ChunkError(f"{n} from commit {e['commit'][:12]} fails its sha256 check")
      if got.is_dir():
        verify(got)
        replace_dir(got, target)
      else:
        os.replace(got, target)
    finally:
      shutil.rmtree(tmp, ignore_errors=True)
    done[n] = e
  return done


# ------------------------------------------------------------------------------------------------ CLI

def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m tools.chunk", description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  sub = p.add_subparsers(dest="cmd", required=True)
  pk = sub.add_parser("pack", help="work directory -> tar parts + manifest")
  pk.add_argument("--workdir", required=True)
  pk.add_argument("--out", required=True, help="directory for the parts and the manifest (flat)")
  pk.add_argument("--name", default=None, help="file name stem (default: the work directory's base name)")
  pk.add_argument("--part_mib", type=float, default=PART_BYTES / MiB, help="largest part, MiB (default 15)")
  pk.add_argument("--max_files", type=int, default=MAX_FILES, help="most files, parts + manifest (default 8)")
  pk.add_argument("--max_mib", type=float, default=MAX_BYTES / MiB, help="most bytes in all, MiB (default 64)")
  up = sub.add_parser("unpack", help="tar parts + manifest -> work directory")
  up.add_argument("--src", required=True, help="directory holding the parts and the manifest")
  up.add_argument("--workdir", required=True)
  up.add_argument("--name", default=None, help="which manifest, when --src holds several")
  rc = sub.add_parser("record", help="a pack's small files (no checkpoint) -> <dest>/<name>/, to commit")
  rc.add_argument("--src", required=True, help="directory holding the parts and the manifest")
  rc.add_argument("--dest", required=True, help="root of the records, e.g. results/runs/table1_paper")
  rc.add_argument("--name", default=None, help="which manifest, when --src holds several")
  cs = sub.add_parser("cache-save", help="the compilation cache -> one tar (its newest entries within --max_mib)")
  cs.add_argument("--cache", required=True)
  cs.add_argument("--out", required=True)
  cs.add_argument("--max_mib", type=float, default=12.0,
                  help="largest tar, MiB: over it the oldest entries are dropped (default 12)")
  cl = sub.add_parser("cache-load", help="one tar -> the compilation cache (entries there are kept)")
  cl.add_argument("--src", required=True)
  cl.add_argument("--cache", required=True)
  af = sub.add_parser("after", help="a device call's returned files -> carry/, records, logs; the next carry")
  af.add_argument("--files", required=True, help="the reply's files_at folder")
  af.add_argument("--logs", default=None, help="copy the call's logs here, e.g. results/logs/<job>")
  af.add_argument("--carry", default="carry")
  af.add_argument("--records", default="results/runs/table1_paper")
  st = sub.add_parser("stash", help="carry/ items -> one commit of git history (and out of the working tree)")
  st.add_argument("paths", nargs="+", help="e.g. carry/ckpt_flow carry/jax_cache.tar")
  rs = sub.add_parser("restore", help="stashed items -> carry/ (default: unfinished packs and the cache)")
  rs.add_argument("names", nargs="*", help="e.g. ckpt_flow jax_cache.tar (as in results/ckpt_store.json)")
  rs.add_argument("--carry", default="carry")
  args = p.parse_args(argv)
  try:
    if args.cmd == "stash":
      for n, e in stash(args.paths).items():
        print(f"stashed {n} ({e['bytes'] / MiB:.1f} MiB{', epoch %d' % e['epoch'] if 'epoch' in e else ''}) in "
              f"commit {e['commit'][:12]}; out of the working tree; {STORE_INDEX} says where")
      return 0
    if args.cmd == "restore":
      for n, e in restore(args.names or None, carry=args.carry).items():
        print(f"restored {n} ({e['bytes'] / MiB:.1f} MiB{', epoch %d' % e['epoch'] if 'epoch' in e else ''}) "
              f"from commit {e['commit'][:12]} into {args.carry}/{n}")
      return 0
    if args.cmd == "after":
      r = after(args.files, carry=args.carry, records=args.records, logs=args.logs)
      for q in r["packs"]:
        print(f"{q['tag']}: epoch {q['epoch']} (complete: {q['complete']}) -> {args.carry}/{q['tag']}, "
              f"recorded in {q['record']}" + (f", its log {q['chunk_log']}" if "chunk_log" in q else ""))
      if r["cache"]:
        print(f"compilation cache: {r['cache']['files']} files, {r['cache']['bytes'] / MiB:.1f} MiB -> "
              f"{args.carry}/jax_cache.tar")
      t = r.get("cache_trimmed")
      if t:
        print(f"compilation cache trimmed to fit the carry ({t['room_bytes'] / MiB:.1f} MiB free): "
              + (f"kept the {t['files']} most recently used files, {t['bytes'] / MiB:.1f} MiB, dropped {t['dropped']}"
                 if t["saved"] else "nothing fits, left out of the next carry"))
      for f in r["logs"]:
        print(f"log: {f}")
      total = r["next_total_bytes"] / MiB
      sizes = ", ".join(f"{k} {v / MiB:.1f}" for k, v in r["next_carry_bytes"].items())
      print(f"next carry: {json.dumps(r['next_carry'])}  ({sizes}; + tracked files "
            f"{(r['tracked_bytes'] or 0) / MiB:.1f} = {total:.1f} MiB of {MAX_BYTES / MiB:.0f})")
      keep = [c for c in r["next_carry"] if not c.endswith(("site.tar.xz", ".whl"))]
      if keep:
        print(f"after the last GPU job of this checkout, keep these in git history (carry/ does not survive a "
              f"new checkout): python -m tools.chunk stash {' '.join(keep)}")
      if total > MAX_BYTES / MiB:
        print(f"warning: {total:.1f} MiB is over the {MAX_BYTES / MiB:.0f} MiB a call carries: leave "
              f"{args.carry}/jax_cache.tar (or a pack) out", file=sys.stderr)
      return 0
    if args.cmd == "cache-save":
      r = cache_save(args.cache, args.out, int(args.max_mib * MiB))
      if not r["saved"]:
        print(f"compilation cache {args.cache} not saved: {r['files']} file(s), {r['bytes'] / MiB:.1f} MiB "
              f"(limit {args.max_mib:g} MiB)")
      else:
        dropped = f", the {r['dropped']} oldest dropped to fit" if r["dropped"] else ""
        print(f"saved the compilation cache {args.cache} ({r['files']} files{dropped}) to {args.out}: "
              f"{r['bytes'] / MiB:.1f} MiB")
    elif args.cmd == "cache-load":
      n = cache_load(args.src, args.cache)
      print(f"loaded {n} compilation cache file(s) from {args.src} into {args.cache}")
    elif args.cmd == "record":
      t = record(args.src, args.dest, name=args.name)
      m = json.loads((t / RECORD_MANIFEST).read_text())
      print(f"recorded epoch {m['epoch']} (complete: {m['complete']}) of {m['workdir']} in {t}: "
            f"{', '.join(sorted(q.name for q in t.iterdir()))}")
    elif args.cmd == "pack":
      m = pack(args.workdir, args.out, name=args.name, part_bytes=int(args.part_mib * MiB),
               max_files=args.max_files, max_bytes=int(args.max_mib * MiB))
      print(f"packed epoch {m['epoch']} of {args.workdir} (complete: {m['complete']}) into {args.out}: "
            f"{len(m['parts'])} part(s), {m['bytes'] / MiB:.1f} MiB, sha256 {m['sha256'][:16]}...")
    else:
      m = unpack(args.src, args.workdir, name=args.name)
      print(f"unpacked epoch {m['epoch']} (sha256 {m['sha256'][:16]}... verified) into {args.workdir}")
  except (ChunkError, OSError, tarfile.TarError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  return 0


if __name__ == "__main__":
  sys.exit(main())
