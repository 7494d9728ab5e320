"""benchmarks/peers.py's arithmetic and settings (the peers themselves are not needed)."""

import numpy as np
import pytest

from benchmarks import peers
from mqes_jax.config import TrainConfig


def _row(trainer, task, seeds, sps):
  return {"trainer": trainer, "task": task, "seeds": seeds, "env_steps_per_s": sps}


def test_speed_ratios_per_seed_and_in_aggregate():
  rows = [_row("ours", "gym_hopper", 1, 120.0), _row("ours", "gym_hopper", 16, 320.0),
          _row("sbx", "gym_hopper", 1, 80.0), _row("sb3", "gym_hopper", 1, 40.0)]
  r = peers.speed_ratios(rows)
  assert r["ratio_vs_sbx_1_seed"] == {"gym_hopper": pytest.approx(1.5)}
  assert r["ratio_vs_sb3_1_seed"] == {"gym_hopper": pytest.approx(3.0)}
  assert r["ratio_vs_sbx_16_seeds"]["gym_hopper"] == {
      "seeds": 16, "aggregate": pytest.approx(4.0), "per_seed": pytest.approx(0.25)}
  assert r["ratio_vs_sb3_16_seeds"]["gym_hopper"]["aggregate"] == pytest.approx(8.0)


def test_final_score_is_the_mean_of_each_seeds_last_evaluations():
  steps = list(range(1000, 31_000, 1000))
  curves = {"sbx": {0: (steps, [0.0] * 20 + [10.0] * 10), 1: (steps, [5.0] * 20 + [30.0] * 10)}}
  s = peers.final_scores(curves)["sbx"]
  assert s["per_seed"] == {0: 10.0, 1: 30.0}
  assert s["final_score"] == pytest.approx(20.0)
  # two seeds resampled: the bootstrap means can only be 10, 20 or 30
  assert s["ci95"] == [pytest.approx(10.0), pytest.approx(30.0)]
  assert s["steps"] == 30_000 and s["evaluations_per_seed"] == 30


def test_read_curves_round_trips_the_learning_csv(tmp_path):
  (tmp_path / "learning").mkdir()
  rows = [{"trainer": "sb3", "seed": 3, "env_steps": s, "eval_return": float(s) / 7, "wall_s": 0.5}
          for s in (2000, 1000)]
  (tmp_path / "learning" / "sb3-seed3.csv").write_text(peers.learning_csv(rows))
  steps, returns = peers.read_curves(tmp_path)["sb3"][3]
  assert steps == [1000, 2000]
  np.testing.assert_allclose(returns, [1000 / 7, 2000 / 7])


def test_peer_settings_are_ours():
  c = TrainConfig()
  s = peers.peer_settings(steps=50_000, warmup=10_000)
  assert (s["learning_rate"], s["gamma"], s["tau"]) == (c.learning.learning_rate, c.learning.gamma,
                                                         c.learning.tau)
  assert s["batch_size"] == c.batch_size and s["policy_kwargs"]["net_arch"] == list(c.hidden_sizes)
  assert (s["train_freq"], s["gradient_steps"], s["learning_starts"]) == (1, 1, 10_000)
  assert peers.paper_warmup_steps() == 10_000  # Table 1


def test_seeds_short_of_the_longest_curve_are_left_out():
  curves = {"ours": {0: ([1000, 2000], [1.0, 2.0])},
            "sbx": {0: ([1000, 2000], [3.0, 4.0]), 1: ([1000], [5.0])}}
  kept, cut = peers.complete_curves(curves)
  assert set(kept["sbx"]) == {0} and set(kept["ours"]) == {0}
  assert cut == {"sbx": [1]}


def test_a_seed_another_process_is_learning_is_skipped(tmp_path, monkeypatch):
  import subprocess
  import sys
  import types

  made = []
  monkeypatch.setattr(peers, "make_peer", lambda *a, **k: made.append(a) or 1 / 0)
  monkeypatch.setattr(peers, "make_gym_env", lambda task: None)
  ns = types.SimpleNamespace(steps=1000, task="gym_hopper", warmup=100, eval_every=100,
                             eval_episodes=1)
  holder = subprocess.Popen([sys.executable, "-c", (
      "import fcntl, sys, time; f = open(sys.argv[1], 'w'); fcntl.flock(f, fcntl.LOCK_EX); "
      "print('held', flush=True); time.sleep(60)"), str(tmp_path / ".sbx-seed3.lock")],
      stdout=subprocess.PIPE, text=True)
  try:
    assert holder.stdout.readline().strip() == "held"
    peers.learn_peer("sbx", 3, ns, tmp_path)  # another process holds seed 3: not started here
    assert made == [] and not (tmp_path / "sbx-seed3.csv").exists()
  finally:
    holder.kill()
    holder.wait()
  with pytest.raises(ZeroDivisionError):  # released: this process takes the seed
    peers.learn_peer("sbx", 3, ns, tmp_path)
  assert len(made) == 1
  assert not (tmp_path / ".sbx-seed3.lock").exists()  # let go when done (here: on its error)


def test_the_report_takes_its_speed_rows_from_another_folder_when_told(tmp_path):
  import json

  learning, speed = tmp_path / "learn", tmp_path / "speed"
  (learning / "learning").mkdir(parents=True)
  speed.mkdir()
  for trainer, level in (("ours", 10.0), ("sbx", 20.0)):
    rows = [{"trainer": trainer, "seed": 0, "env_steps": 1000 * k, "eval_return": level,
             "wall_s": 1.0} for k in range(1, 11)]
    (learning / "learning" / f"{trainer}-seed0.csv").write_text(peers.learning_csv(rows))
  rows = [_row("ours", "gym_hopper", 1, 120.0), _row("sbx", "gym_hopper", 1, 80.0)]
  (speed / "speed.json").write_text(json.dumps({"rows": rows, **peers.speed_ratios(rows)}))
  ns = peers.parser().parse_args(["report", str(learning), "--speed-from", str(speed)])
  assert peers.run_report(ns) == 0
  out = json.loads((learning / "peers.json").read_text())
  assert out["ratio_vs_sbx_1_seed"] == {"gym_hopper": pytest.approx(1.5)}
  assert out["speed_from"] == str(speed / "speed.json")
  assert out["final_score"]["sbx"]["final_score"] == pytest.approx(20.0)
  ns = peers.parser().parse_args(["report", str(learning), "--speed-from", str(tmp_path)])
  assert peers.run_report(ns) == 2  # no speed.json there: said, not silently left out
