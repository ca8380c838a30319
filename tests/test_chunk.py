"""tools.chunk: a work directory through pack/unpack, resumed on the other side == uninterrupted
training; corrupted or truncated parts and too-big packs are refused with a clear error.

Trains the `test` preset on the synthetic dataset of test_train (real orbax checkpoints, no simulator).
"""

import dataclasses
import json
import os
import shutil
import tarfile

import jax
import numpy as np
import pytest

from dense6d_jax.train import checkpoint as ckpt_lib, fingerprint, loop, metrics_log
from tools import chunk
from test_train import quiet, synthetic_config, synthetic_dataset


@pytest.fixture(scope="module")
def chunked(tmp_path_factory):
  """(config, the straight run's workdir, a workdir stopped twice on its time budget at epoch 2 of 3, with
  checkpoints 1 and 2)."""
  root = tmp_path_factory.mktemp("chunk")
  cfg = synthetic_config(synthetic_dataset(root / "ds"), epochs=3, ckpt_every=1, max_to_keep=3)
  loop.train_and_evaluate(cfg, root / "straight", log=quiet)
  work = root / "gpu" / "rp_dense"
  tiny = dataclasses.replace(cfg, max_train_seconds=1e-3)  # over budget after every epoch
  for want in (1, 2):
    s = loop.train_and_evaluate(tiny, work, log=quiet)
    assert (s["complete"], s["epoch"]) == (False, want)
  assert ckpt_lib.Checkpointer(work).all_epochs() == [1, 2]
  return cfg, root / "straight", work


def test_round_trip_then_resume_equals_uninterrupted(chunked, tmp_path):
  cfg, straight, work = chunked
  out = tmp_path / "OUT" / "ckpt_rp_dense"
  assert chunk.main(["pack", f"--workdir={work}", f"--out={out}"]) == 0
  files = sorted(p.name for p in out.iterdir())
  assert files == ["rp_dense.manifest.json", "rp_dense.tar.part000"]
  manifest = json.loads((out / "rp_dense.manifest.json").read_text())
  assert (manifest["epoch"], manifest["complete"], manifest["epochs"]) == (2, False, 3)
  members = manifest["members"]
  assert {"config.json", "metrics.jsonl", "summary.json", fingerprint.DATASET_FILE} <= set(members)
  assert all(m.startswith("checkpoints/2/") for m in members if m.startswith("checkpoints/"))  # latest only

  # "The next call": a fresh machine with nothing but the carried files.
  fresh = tmp_path / "next" / "runs" / "rp_dense"
  assert chunk.main(["unpack", f"--src={out}", f"--workdir={fresh}"]) == 0
  assert ckpt_lib.Checkpointer(fresh).all_epochs() == [2]
  assert not [p for p in fresh.parent.iterdir() if p.name.startswith(".")]  # no temporary left behind
  logs = []
  done = loop.train_and_evaluate(cfg, fresh, log=logs.append)
  assert any("resumed from the checkpoint of epoch 2" in line for line in logs)
  assert done["complete"] is True and done["epoch"] == 3
  _, _, a, _ = ckpt_lib.load_state(straight)
  _, _, b, _ = ckpt_lib.load_state(fresh)
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-6, atol=1e-7)
  assert [r["epoch"] for r in metrics_log.MetricsLog(fresh).read() if r["kind"] == "train"] == [1, 2, 3]

  # A workdir already at a newer epoch is not replaced; one at the same epoch is (idempotent).
  with pytest.raises(chunk.ChunkError, match=r"holds the checkpoint of epoch 3, newer than the packed epoch 2"):
    chunk.unpack(out, fresh)
  assert ckpt_lib.Checkpointer(fresh).all_epochs()[-1] == 3
  chunk.unpack(out, work)
  assert ckpt_lib.Checkpointer(work).all_epochs() == [2]


def test_corrupted_or_truncated_part_is_refused(chunked, tmp_path, capsys):
  _, _, work = chunked
  out = tmp_path / "out"
  chunk.pack(work, out, name="w", part_bytes=256 * 1024)  # several parts
  parts = sorted(out.glob("w.tar.part*"))
  assert len(parts) >= 2 and all(p.stat().st_size <= 256 * 1024 for p in parts)
  data = bytearray(parts[1].read_bytes())
  data[100] ^= 0xFF
  parts[1].write_bytes(bytes(data))
  target = tmp_path / "runs" / "w"
  assert chunk.main(["unpack", f"--src={out}", f"--workdir={target}"]) == 1
  assert f"part {parts[1]} fails its sha256 check (corrupted)" in capsys.readouterr().err
  assert not (tmp_path / "runs").exists()  # verified before anything was extracted
  parts[1].write_bytes(bytes(data[:-10]))
  with pytest.raises(chunk.ChunkError, match=r"is \d+ bytes, the manifest says \d+: truncated"):
    chunk.unpack(out, target)
  parts[1].unlink()
  with pytest.raises(chunk.ChunkError, match="is missing"):
    chunk.unpack(out, target)


def test_too_big_a_pack_is_refused_saying_how_big(chunked, tmp_path, capsys):
  _, _, work = chunked
  with pytest.raises(chunk.ChunkError, match=r"MiB stream = \d+ part\(s\) of <= 0.0625 MiB \+ a manifest = "
                                             r"\d+ files; the limit is 8 files"):
    chunk.pack(work, tmp_path / "a", part_bytes=64 * 1024)
  assert not (tmp_path / "a").exists()  # refused before anything was written
  assert chunk.main(["pack", f"--workdir={work}", f"--out={tmp_path}/b", "--max_mib=0.1"]) == 1
  err = capsys.readouterr().err
  assert "the limit is 8 files and 0.1 MiB in all" in err and "MiB stream" in err
  with pytest.raises(chunk.ChunkError, match="holds no checkpoint"):
    chunk.pack(tmp_path, tmp_path / "c")


def test_chunk_log_needs_a_commit_and_a_card():
  head = "== gpu_chunk preset=paper flow seeds=1 first_seed=0 budget=9s tag=flow workdir=/tmp/t1/flow "
  assert chunk.chunk_log(head + "2026-12-25T12:19:34Z\nNVIDIA H200, 143771 MiB\n") is None  # no commit
  assert chunk.chunk_log(head + "commit=unknown 2026-12-25T12:19:34Z\nNVIDIA H200\n") is None
  assert chunk.chunk_log(head + "commit=1d3a9c8 2026-12-25T12:19:34Z\n") is None  # no card line
  assert chunk.chunk_log(head + "commit=1d3a9c8 2026-12-25T12:19:34Z\nNVIDIA H200, 143771 MiB\n")[0] == (
      "chunk_h200_1d3a9c8_2026-12-25.log")


def test_record_keeps_the_small_files_and_refuses_an_older_epoch(chunked, tmp_path, capsys):
  cfg, straight, work = chunked
  out = tmp_path / "OUT" / "ckpt_rp_dense"
  assert chunk.main(["pack", f"--workdir={work}", f"--out={out}"]) == 0
  dest = tmp_path / "results" / "runs"
  assert chunk.main(["record", f"--src={out}", f"--dest={dest}"]) == 0
  assert "recorded epoch 2 (complete: False)" in capsys.readouterr().out
  rec = dest / "rp_dense"
  names = sorted(p.name for p in rec.iterdir())
  assert names == sorted(["config.json", fingerprint.DATASET_FILE, "metrics.jsonl", chunk.RECORD_MANIFEST, "summary.json"])
  for f in ("config.json", "summary.json", "metrics.jsonl"):
    assert (rec / f).read_bytes() == (work / f).read_bytes()
  assert json.loads((rec / chunk.RECORD_MANIFEST).read_text()) == json.loads(
      (out / "rp_dense.manifest.json").read_text())
  assert ckpt_lib.read_config(rec) == ckpt_lib.read_config(work)  # what --assemble reads
  assert not [p for p in dest.iterdir() if p.name.startswith(".")]

  # A later record of the run keeps the chunk logs committed beside the earlier one.
  (rec / "chunk_h100_abc1234_2026-12-25.log").write_text("epoch 1/2\n")
  assert chunk.main(["record", f"--src={out}", f"--dest={dest}"]) == 0
  assert (rec / "chunk_h100_abc1234_2026-12-25.log").read_text() == "epoch 1/2\n"
  assert sorted(p.name for p in rec.iterdir()) == sorted([*names, "chunk_h100_abc1234_2026-12-25.log"])

  # A newer record is not replaced by an older pack.
  newer = json.loads((rec / chunk.RECORD_MANIFEST).read_text())
  (rec / chunk.RECORD_MANIFEST).write_text(json.dumps({**newer, "epoch": 3}))
  assert chunk.main(["record", f"--src={out}", f"--dest={dest}"]) == 1
  assert "records epoch 3, newer than the pack's 2" in capsys.readouterr().err


def test_compilation_cache_round_trip_and_size_limit(tmp_path, capsys):
  cache = tmp_path / "jax_cache"
  (cache / "sub").mkdir(parents=True)
  blobs = {"a-cache": b"x" * 12000, "b-cache": bytes(range(256)) * 40, "sub/c-atime": b"1"}
  for t, (name, data) in enumerate(blobs.items()):  # a-cache oldest, sub/c-atime newest
    (cache / name).write_bytes(data)
    os.utime(cache / name, (1e9 + t, 1e9 + t))
  tar = tmp_path / "OUT" / "jax_cache.tar"
  assert chunk.main(["cache-save", f"--cache={cache}", f"--out={tar}"]) == 0
  assert "saved the compilation cache" in capsys.readouterr().out and tar.is_file()
  fresh = tmp_path / "fresh_cache"
  (fresh).mkdir()
  (fresh / "a-cache").write_bytes(b"kept")  # an entry already there is not replaced
  assert chunk.main(["cache-load", f"--src={tar}", f"--cache={fresh}"]) == 0
  assert "loaded 2 compilation cache file(s)" in capsys.readouterr().out
  assert (fresh / "a-cache").read_bytes() == b"kept"
  assert all((fresh / n).read_bytes() == d for n, d in blobs.items() if n != "a-cache")
  # Over the limit: nothing written, and it says how big the cache is.
  big = tmp_path / "OUT" / "big.tar"
  assert chunk.main(["cache-save", f"--cache={cache}", f"--out={big}", "--max_mib=0.001"]) == 0
  assert "not saved: 3 file(s)" in capsys.readouterr().out and not big.exists()
  # Over the limit but room for some: the newest that fit are kept, the oldest dropped; the tar is no
  # bigger than the limit (GNU headers, no per-file pax records) and reads back.
  some = tmp_path / "OUT" / "some.tar"
  assert chunk.main(["cache-save", f"--cache={cache}", f"--out={some}", f"--max_mib={20480 / 2**20}"]) == 0
  assert "(2 files, the 1 oldest dropped to fit)" in capsys.readouterr().out
  assert some.stat().st_size <= 20480
  with tarfile.open(some) as t:
    assert sorted(m.name for m in t) == ["b-cache", "sub/c-atime"]
    assert t.extractfile("b-cache").read() == blobs["b-cache"]
  assert chunk.cache_save(cache, tmp_path / "OUT" / "all.tar", 1 << 20)["bytes"] == 30720  # the size model
  assert not [p for p in tar.parent.iterdir() if p.name.startswith(".")]


def test_after_trims_the_cache_to_fit_the_carry_or_leaves_it_out(tmp_path, monkeypatch, capsys):
  cache = tmp_path / "cache"
  cache.mkdir()
  for t in range(4):  # four 5000-byte entries, entry-3 the newest
    (cache / f"entry-{t}").write_bytes(bytes([t]) * 5000)
    os.utime(cache / f"entry-{t}", (1e9 + t, 1e9 + t))
  files = tmp_path / "reply"
  assert chunk.cache_save(cache, files / "jax_cache.tar", 1 << 20)["files"] == 4
  carry = tmp_path / "repo" / "carry"
  carry.mkdir(parents=True)
  (carry / "site.tar.xz").write_bytes(b"s" * 4000)
  monkeypatch.setattr(chunk, "CARRY_MARGIN", 0)
  monkeypatch.setattr(chunk, "MAX_BYTES", 4000 + 20480)  # room for a 20480-byte tar: three entries
  r = chunk.after(files, carry=carry, records=tmp_path / "rec", repo=tmp_path / "repo")
  assert r["next_carry"] == ["carry/site.tar.xz", "carry/jax_cache.tar"]
  assert r["cache_trimmed"]["files"] == 3 and r["cache_trimmed"]["dropped"] == 1
  assert r["next_total_bytes"] <= chunk.MAX_BYTES
  with tarfile.open(carry / "jax_cache.tar") as t:
    assert sorted(m.name for m in t) == ["entry-1", "entry-2", "entry-3"]
    assert t.extractfile("entry-3").read() == bytes([3]) * 5000
  monkeypatch.setattr(chunk, "MAX_BYTES", 4000 + 5000)  # not even one entry fits: left out
  r = chunk.after(files, carry=carry, records=tmp_path / "rec", repo=tmp_path / "repo")
  assert r["next_carry"] == ["carry/site.tar.xz"] and not r["cache_trimmed"]["saved"]


def test_after_brings_a_calls_files_into_carry_records_and_lists_the_next_carry(chunked, tmp_path, capsys):
  import os
  import stat
  cfg, straight, work = chunked
  files = tmp_path / "reply"  # a device reply's files_at folder: read-only, like the real one
  assert chunk.main(["pack", f"--workdir={work}", f"--out={files}/ckpt_rp_dense"]) == 0
  cache_dir = tmp_path / "cache"
  cache_dir.mkdir()
  (cache_dir / "entry-1").write_bytes(b"x" * 100)
  assert chunk.cache_save(cache_dir, files / "jax_cache.tar", 1 << 20)["saved"]
  (files / "queue.log").write_text("== gpu_queue: done\n")
  chunk_text = ("== gpu_chunk preset=paper rp_dense seeds=1 first_seed=0 budget=474s tag=rp_dense "
                "workdir=/tmp/t1/rp_dense commit=abc1234 2026-12-25T12:19:34Z\n"
                "NVIDIA H100 80GB HBM3, 81559 MiB, 580.178.04\nI1225 12:20:00 absl line\nepoch 1/2 | loss 0.8\n")
  import io
  import tarfile
  with tarfile.open(files / "lease.tgz", "w:gz") as tar:
    info = tarfile.TarInfo("t1_rp_dense.log")
    info.size = len(chunk_text.encode())
    tar.addfile(info, io.BytesIO(chunk_text.encode()))
  for p in [files, *files.rglob("*")]:
    p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
  repo = tmp_path / "repo"
  carry, records, logs = repo / "carry", repo / "results" / "runs", repo / "results" / "gpu" / "call1"
  carry.mkdir(parents=True)
  (carry / "site.tar.xz").write_bytes(b"site")
  argv = ["after", f"--files={files}", f"--carry={carry}", f"--records={records}", f"--logs={logs}"]
  cwd = os.getcwd()
  os.chdir(repo)  # the next-carry paths are relative to the repository root
  try:
    assert chunk.main(argv) == 0
  finally:
    os.chdir(cwd)
  out = capsys.readouterr().out
  assert "ckpt_rp_dense: epoch 2 (complete: False)" in out
  assert 'next carry: ["carry/site.tar.xz", "carry/ckpt_rp_dense", "carry/jax_cache.tar"]' in out
  assert "python -m tools.chunk stash carry/ckpt_rp_dense carry/jax_cache.tar" in out
  assert chunk.verify(carry / "ckpt_rp_dense")["epoch"] == 2
  assert os.access(carry / "ckpt_rp_dense", os.W_OK)  # ours to replace next time
  assert json.loads((records / "rp_dense" / chunk.RECORD_MANIFEST).read_text())["epoch"] == 2
  # the chunk's log from lease.tgz, named by card, commit and date, absl's lines left out
  assert (records / "rp_dense" / "chunk_h100_abc1234_2026-12-25.log").read_text() == "".join(
      ln for ln in chunk_text.splitlines(keepends=True) if not ln.startswith("I1"))
  assert "its log " in out
  assert (carry / "jax_cache.tar").read_bytes() == (files / "jax_cache.tar").read_bytes()
  assert (logs / "queue.log").read_text() == "== gpu_queue: done\n"
  assert not [p for p in carry.iterdir() if p.name.startswith(".")]

  # Again with the same reply: replaced in place. A pack older than the carried one is refused.
  assert chunk.after(files, carry=carry, records=records, repo=repo)["packs"][0]["epoch"] == 2
  m = next((carry / "ckpt_rp_dense").glob("*.manifest.json"))
  m.write_text(json.dumps({**json.loads(m.read_text()), "epoch": 3}))
  with pytest.raises(chunk.ChunkError, match="holds epoch 3, newer than the returned pack's 2"):
    chunk.after(files, carry=carry, records=records, repo=repo)

  # A corrupted part is refused before anything in carry changes.
  bad = tmp_path / "bad"
  shutil.copytree(files, bad)
  for p in [bad, *bad.rglob("*")]:
    p.chmod(p.stat().st_mode | stat.S_IWUSR)
  part = sorted((bad / "ckpt_rp_dense").glob("*.part*"))[0]
  part.write_bytes(part.read_bytes()[:-10])
  before = {p.name: p.read_bytes() for p in (carry / "ckpt_rp_dense").iterdir()}
  assert chunk.main(["after", f"--files={bad}", f"--carry={carry}", f"--records={records}"]) == 1
  assert "truncated or corrupted" in capsys.readouterr().err
  assert {p.name: p.read_bytes() for p in (carry / "ckpt_rp_dense").iterdir()} == before


def test_cache_save_keeps_the_entries_last_used_not_only_the_last_compiled(tmp_path):
  """An entry JAX hit (atime past its mtime) outranks newer compiles that were never used again; the tar
  records the time of last use, our own read leaves every atime as it was, and cache_load restores it."""
  cache = tmp_path / "cache"
  cache.mkdir()
  times = {"rollout-cache": (1e9 + 10, 1e9), "old-run-cache": (1e9 + 5, 1e9 + 5), "epoch-cache": (1e9 + 8, 1e9 + 8)}
  for name, (atime, mtime) in times.items():  # (atime, mtime): the rollout compiled first, hit since
    (cache / name).write_bytes(name.encode() * 1000)
    os.utime(cache / name, (atime, mtime))
  out = tmp_path / "OUT" / "jax_cache.tar"
  entry = chunk._tar_entry_bytes("rollout-cache", len(b"rollout-cache" * 1000))
  r = chunk.cache_save(cache, out, chunk._tar_total_bytes(2 * entry))
  assert r["saved"] and r["files"] == 2 and r["dropped"] == 1
  with tarfile.open(out) as t:
    assert {m.name: m.mtime for m in t} == {"rollout-cache": 1e9 + 10, "epoch-cache": 1e9 + 8}
  for name, (atime, mtime) in times.items():  # reading them for the tar changed no atime
    assert (cache / name).stat().st_atime == atime and (cache / name).stat().st_mtime == mtime
  fresh = tmp_path / "fresh"
  assert chunk.cache_load(out, fresh) == 2
  st = (fresh / "rollout-cache").stat()
  assert st.st_mtime == st.st_atime == 1e9 + 10 and (fresh / "rollout-cache").read_bytes() == b"rollout-cache" * 1000


def test_stash_keeps_packs_in_git_history_and_restore_brings_them_back(chunked, tmp_path, capsys):
  import subprocess
  cfg, straight, work = chunked
  repo = tmp_path / "repo"
  git = lambda *a: subprocess.run(["git", *a], cwd=repo, check=True, capture_output=True, text=True).stdout
  repo.mkdir()
  git("init", "-q")
  git("config", "user.email", "t@t"), git("config", "user.name", "t")
  (repo / ".gitignore").write_text("/carry/\n")
  (repo / "README.md").write_text("x\n")
  git("add", "."), git("commit", "-q", "-m", "init")
  (repo / "staged.txt").write_text("mine\n")
  git("add", "staged.txt")  # staged but not ours to commit: stays staged
  carry = repo / "carry"
  assert chunk.main(["pack", f"--workdir={work}", f"--out={carry}/ckpt_rp_dense"]) == 0
  (carry / "jax_cache.tar").write_bytes(b"cache" * 100)
  cwd = os.getcwd()
  os.chdir(repo)
  try:
    assert chunk.main(["stash", "carry/ckpt_rp_dense", "carry/jax_cache.tar"]) == 0
  finally:
    os.chdir(cwd)
  assert "stashed ckpt_rp_dense" in capsys.readouterr().out
  index = json.loads((repo / chunk.STORE_INDEX).read_text())
  assert index["ckpt_rp_dense"]["epoch"] == 2 and index["ckpt_rp_dense"]["complete"] is False
  held = index["ckpt_rp_dense"]["commit"]
  # The pack is in that commit's tree, not in the working tree or HEAD's tree; the staged file is untouched.
  assert "ckpt_store/ckpt_rp_dense/rp_dense.manifest.json" in git("ls-tree", "-r", "--name-only", held)
  assert not [n for n in git("ls-tree", "-r", "--name-only", "HEAD").split() if n.startswith("ckpt_store/")]
  assert not (repo / "ckpt_store").exists()
  assert git("diff", "--cached", "--name-only").split() == ["staged.txt"]
  assert len(git("log", "--format=%H").split()) == 3

  before = {p.name: p.read_bytes() for p in (carry / "ckpt_rp_dense").iterdir()}
  shutil.rmtree(carry)  # a new checkout: no carry/
  got = chunk.restore(carry=carry, repo=repo)  # default: the unfinished pack and the cache
  assert sorted(got) == ["ckpt_rp_dense", "jax_cache.tar"]
  assert {p.name: p.read_bytes() for p in (carry / "ckpt_rp_dense").iterdir()} == before
  assert (carry / "jax_cache.tar").read_bytes() == b"cache" * 100
  back = tmp_path / "back"
  assert chunk.unpack(carry / "ckpt_rp_dense", back)["epoch"] == 2
  assert ckpt_lib.Checkpointer(back).all_epochs() == [2]
  assert not [p for p in carry.iterdir() if p.name.startswith(".")]

  with pytest.raises(chunk.ChunkError, match="not in results/ckpt_store.json: ckpt_flow"):
    chunk.restore(["ckpt_flow"], carry=carry, repo=repo)
  # A newer pack in carry is not replaced by the stashed one.
  m = next((carry / "ckpt_rp_dense").glob("*.manifest.json"))
  m.write_text(json.dumps({**json.loads(m.read_text()), "epoch": 3}))
  with pytest.raises(chunk.ChunkError, match="holds epoch 3, newer than the stashed 2"):
    chunk.restore(["ckpt_rp_dense"], carry=carry, repo=repo)
  # A stash that cannot verify its pack commits nothing.
  part = sorted((carry / "ckpt_rp_dense").glob("*.part*"))[0]
  part.write_bytes(part.read_bytes()[:-1])
  with pytest.raises(chunk.ChunkError, match="truncated or corrupted"):
    chunk.stash([carry / "ckpt_rp_dense"], repo=repo)
  assert len(git("log", "--format=%H").split()) == 3
