"""experiments/unpack_table3.py: a device call's returned files laid into the results tree.

The returned files are made here as experiments/gpu_table3.sh makes them (a program's small files
as ./<process>/..., pieces by byte ranges, logs under ./logs/<machine>/), from a real finished
program of the tree: unpacked, it must report exactly as the program it came from.
"""

import io
import lzma
import shutil
import tarfile
from pathlib import Path

import pytest

from experiments import unpack_table3
from mqes_jax.report import report

REPO = Path(__file__).resolve().parents[1]
PUSHER_MQES = REPO / "results/table3/table3_gym/gym_pusher-mqes_g_mqes_q"
RUN = "gym_pusher-mqes_g_mqes_q/gym_pusher/mqes_g+mqes_q"


def _tgz(files: dict[str, bytes]) -> bytes:
  buffer = io.BytesIO()
  with tarfile.open(fileobj=buffer, mode="w:gz") as archive:
    for name, data in files.items():
      info = tarfile.TarInfo(name)
      info.size = len(data)
      archive.addfile(info, io.BytesIO(data))
  return buffer.getvalue()


def _returned(tmp_path: Path) -> tuple[Path, bytes]:
  """A call's files: the Pusher program finished (in three pieces), a program not finished, the
  logs and the compilation cache. Returns the folder and the program's metrics.csv."""
  src = PUSHER_MQES / "gym_pusher/mqes_g+mqes_q"
  metrics = lzma.decompress((src / "metrics.csv.xz").read_bytes())
  program = _tgz({f"./{RUN}/config.json": (src / "config.json").read_bytes(),
                  f"./{RUN}/metrics.csv": metrics,
                  f"./{RUN}/summary.json": (src / "summary.json").read_bytes(),
                  "./gym_pusher-mqes_g_mqes_q/report/results.md": b"# the sweep's own report\n"})
  files_at = tmp_path / "files"
  files_at.mkdir()
  third = len(program) // 3 + 1
  for i in range(3):
    (files_at / f"table3-gym_pusher-mqes_g_mqes_q.tgz.{i}").write_bytes(program[i * third:(i + 1) * third])
  (files_at / "table3-gym_ant_gym_sparse_ant-mqes_g.tgz").write_bytes(_tgz({
      "./gym_ant_gym_sparse_ant-mqes_g/gym_ant+gym_sparse_ant/mqes_g/config.json": b"{}\n",
      "./gym_ant_gym_sparse_ant-mqes_g/gym_ant+gym_sparse_ant/mqes_g/metrics.csv": b"seed,epoch\n"}))
  (files_at / "table3-logs.tgz").write_bytes(_tgz({"./logs/20261226-0900-H200/card.txt": b"call 1\n"}))
  (files_at / "jax_cache.tgz").write_bytes(_tgz({
      "./xla_gpu_per_fusion_autotune_cache_dir/entry": b"autotune",
      "./jit__digests-0123-cache": b"digest", "./jit_chunk-4567-cache": b"a program's own"}))
  return files_at, metrics


def test_a_finished_program_is_unpacked_whole_and_reports_as_its_source(tmp_path, capsys):
  files_at, metrics = _returned(tmp_path)
  tree, cache = tmp_path / "tree", tmp_path / "cache"
  assert unpack_table3.main([str(files_at), "--into", str(tree), "--cache", str(cache),
                             "--no-report"]) == 0
  out = capsys.readouterr().out
  assert "table3-gym_pusher-mqes_g_mqes_q.tgz: unpacked" in out
  assert "table3-gym_ant_gym_sparse_ant-mqes_g.tgz: unfinished" in out
  run = tree / RUN
  assert lzma.decompress((run / "metrics.csv.xz").read_bytes()) == metrics
  assert sorted(p.name for p in run.iterdir()) == ["config.json", "metrics.csv.xz", "summary.json"]
  assert not (tree / "gym_pusher-mqes_g_mqes_q/report").exists()  # the tree's report covers it
  assert not (tree / "gym_ant_gym_sparse_ant-mqes_g").exists()  # never stitched: left out
  assert (tree / "logs/20261226-0900-H200/card.txt").read_bytes() == b"call 1\n"
  assert sorted(p.name for p in cache.iterdir()) == ["jit__digests-0123-cache",
                                                     "xla_gpu_per_fusion_autotune_cache_dir"]
  ours = report(tree / "gym_pusher-mqes_g_mqes_q", out_dir=tmp_path / "ours", plots=False)
  source = tmp_path / "source"
  shutil.copytree(PUSHER_MQES, source)
  theirs = report(source, out_dir=tmp_path / "theirs", plots=False)
  for name in ("cells_csv", "scores_csv", "orderings_csv"):
    assert Path(ours[name]).read_text().replace(str(tree / "gym_pusher-mqes_g_mqes_q"), "X") == \
        Path(theirs[name]).read_text().replace(str(source), "X")


def test_unpacking_again_keeps_the_tree_and_other_files_there_are_refused(tmp_path, capsys):
  files_at, _ = _returned(tmp_path)
  tree = tmp_path / "tree"
  args = [str(files_at), "--into", str(tree), "--cache", str(tmp_path / "cache"), "--no-report"]
  assert unpack_table3.main(args) == 0
  kept = (tree / RUN / "metrics.csv.xz").read_bytes()
  capsys.readouterr()
  assert unpack_table3.main(args) == 0
  assert "table3-gym_pusher-mqes_g_mqes_q.tgz: already here" in capsys.readouterr().out
  assert (tree / RUN / "metrics.csv.xz").read_bytes() == kept
  (tree / RUN / "summary.json").write_text("{}\n")  # another run's folder at that place
  assert unpack_table3.main(args) == 1
  out = capsys.readouterr().out
  assert "table3-gym_pusher-mqes_g_mqes_q.tgz: refused" in out and RUN in out
  assert (tree / RUN / "summary.json").read_text() == "{}\n"


def test_missing_pieces_are_named(tmp_path):
  files_at, _ = _returned(tmp_path)
  (files_at / "table3-gym_pusher-mqes_g_mqes_q.tgz.1").unlink()
  with pytest.raises(ValueError, match=r"pieces of table3-gym_pusher-mqes_g_mqes_q.tgz are \[0, 2\]"):
    unpack_table3.program_archives(files_at)
