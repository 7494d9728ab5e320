"""gym_version = "v2": each difference from v5 pinned by a hand-computed case, and v2 equal to v5
wherever docs/gym_tasks.md says they agree (v5 is itself tested against Gymnasium)."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mqes_jax.config import TrainConfig
from mqes_jax.envs import make_task
from mqes_jax.envs.gym_tasks import PUSHER_V2_OBJECT_DENSITY, SPECS, gym_spec, gymnasium_xml
from mqes_jax.envs.physics import Readout
from mqes_jax.envs.sparse import PAPER_THRESHOLDS, load_thresholds, threshold
from mqes_jax.report.loading import _task_of

EPISODE = 100


def _info(name, version):
  task = make_task(name, EPISODE, physics="mujoco", physics_threads=1, gym_version=version)
  return task, task.env.info


def _readout(**fields):
  """A Readout of float32 fields (lo = 0), as the backend hands the task functions."""
  hi = {k: jnp.asarray(v, jnp.float32) for k, v in fields.items()}
  return Readout(hi=hi, lo={k: jnp.zeros_like(v) for k, v in hi.items()})


def test_v2_walkers_keep_the_alive_bonus_on_the_terminal_step():
  for name, nq in (("gym_hopper", 6), ("gym_walker2d", 9)):
    _, m = _info(name, "v2")
    qpos0, qpos1 = np.zeros(nq), np.zeros(nq)
    qpos0[1] = qpos1[1] = 0.5  # z below both walkers' healthy range: the step that ends the episode
    qpos1[0] = m.dt  # forward velocity exactly 1
    before, after = _readout(qpos=qpos0, qvel=np.zeros(nq)), _readout(qpos=qpos1, qvel=np.zeros(nq))
    ctrl = jnp.full(nq - 3, 0.5)
    ctrl_cost = 1e-3 * 0.25 * (nq - 3)
    v2, _ = gym_spec(name, "v2").reward(before, after, ctrl, m)
    v5, _ = gym_spec(name, "v5").reward(before, after, ctrl, m)
    np.testing.assert_allclose(float(v2), 1.0 + 1.0 - ctrl_cost, rtol=1e-6)
    np.testing.assert_allclose(float(v5), 1.0 + 0.0 - ctrl_cost, rtol=1e-6)
    assert bool(gym_spec(name, "v2").terminated(after, m))


def test_v2_ant_has_no_contact_cost_and_the_alive_bonus_when_it_falls():
  task, m = _info("gym_ant", "v2")
  spec = gym_spec("gym_ant", "v2")
  assert "cfrc_ext" not in spec.readouts  # nothing computes contact forces: no post-constraint pass
  xpos0, xpos1 = np.zeros((m.nbody, 3)), np.zeros((m.nbody, 3))
  xpos1[1, 0] = 2 * m.dt  # torso x velocity 2
  qpos = np.zeros(m.nq)
  qpos[2] = 0.1  # below the healthy range
  before = _readout(qpos=qpos, qvel=np.zeros(m.nv), xpos=xpos0)
  after = _readout(qpos=qpos, qvel=np.zeros(m.nv), xpos=xpos1)
  ctrl = jnp.full(8, 0.5)
  reward, _ = spec.reward(before, after, ctrl, m)
  np.testing.assert_allclose(float(reward), 2.0 + 1.0 - 0.5 * 8 * 0.25, rtol=1e-6)
  obs = spec.observe(after, m)
  assert obs.shape == (task.obs_size,) == (105,)  # v5's size: v2's extra entries were zeros too
  np.testing.assert_array_equal(obs[27:], 0.0)


def test_v2_humanoids_read_contact_forces_as_zero():
  _, m = _info("gym_humanoid", "v2")
  spec = gym_spec("gym_humanoid", "v2")
  assert "cfrc_ext" not in spec.readouts
  fields = {n: np.zeros((m.nbody, 3)) for n in ("xipos",)}
  qpos = np.zeros(m.nq)
  qpos[2] = 0.5  # fallen: v5 gives no alive bonus here, v2 gives 5
  r = dict(qpos=qpos, qvel=np.zeros(m.nv), cinert=np.zeros((m.nbody, 10)),
           cvel=np.zeros((m.nbody, 6)), qfrc_actuator=np.zeros(m.nv), **fields)
  before, after = _readout(**r), _readout(**r)
  ctrl = jnp.full(17, 0.2)
  reward, _ = spec.reward(before, after, ctrl, m)
  np.testing.assert_allclose(float(reward), 5.0 - 0.1 * 17 * 0.04, rtol=1e-6)
  obs = spec.observe(after, m)
  assert obs.shape == (348,)
  np.testing.assert_array_equal(obs[-(m.nbody - 1) * 6:], 0.0)
  standup = gym_spec("gym_humanoidstandup", "v2")
  assert "cfrc_ext" not in standup.readouts
  qpos[2] = 0.3
  value, _ = standup.reward(_readout(**r), _readout(**r), ctrl, m)  # no impact cost
  np.testing.assert_allclose(float(value), 0.3 / m.timestep - 0.1 * 17 * 0.04 + 1.0, rtol=1e-6)


def test_v2_pusher_measures_its_distances_before_the_step():
  _, m = _info("gym_pusher", "v2")
  ids = m.body_ids
  xpos0, xpos1 = np.zeros((m.nbody, 3)), np.zeros((m.nbody, 3))
  xpos0[ids["object"]] = [0.3, 0.0, 0.0]  # 0.3 from the goal (origin), 0.4 from the arm's tip
  xpos0[ids["tips_arm"]] = [0.3, 0.4, 0.0]
  xpos1[ids["object"]] = [0.1, 0.0, 0.0]  # after the step: elsewhere
  before = _readout(qpos=np.zeros(m.nq), qvel=np.zeros(m.nv), xpos=xpos0)
  after = _readout(qpos=np.zeros(m.nq), qvel=np.zeros(m.nv), xpos=xpos1)
  ctrl = jnp.full(7, 1.0)
  v2, _ = gym_spec("gym_pusher", "v2").reward(before, after, ctrl, m)
  v5, _ = gym_spec("gym_pusher", "v5").reward(before, after, ctrl, m)
  np.testing.assert_allclose(float(v2), -0.3 - 0.5 * 0.4 - 0.1 * 7, rtol=1e-6)
  np.testing.assert_allclose(float(v5), -0.1 - 0.5 * 0.1 - 0.1 * 7, rtol=1e-6)


def test_v2_loads_the_models_v5_changed():
  walker = {v: make_task("gym_walker2d", physics="mujoco", gym_version=v).env.model for v in ("v2", "v5")}
  foot = lambda model, name: model.geom_friction[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name), 0]
  assert (foot(walker["v2"], "foot_geom"), foot(walker["v2"], "foot_left_geom")) == (0.9, 1.9)
  assert (foot(walker["v5"], "foot_geom"), foot(walker["v5"], "foot_left_geom")) == (1.9, 1.9)
  pusher = {v: make_task("gym_pusher", physics="mujoco", gym_version=v).env.model for v in ("v2", "v5")}
  obj = lambda model: model.body_mass[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "object")]
  sphere, cylinder = 4 / 3 * np.pi * 0.05**3, np.pi * 0.05**2 * 0.1  # the object's geoms' volumes
  assert obj(pusher["v2"]) == pytest.approx(1e-5 * sphere + PUSHER_V2_OBJECT_DENSITY * cylinder)
  assert obj(pusher["v5"]) == pytest.approx(0.01 * cylinder)  # v5: denser, the sphere disabled


def _replayed_object_error(model, episode, frame_skip):
  """The largest distance between the object's x, y replayed on ``model`` and as recorded."""
  data = mujoco.MjData(model)
  mujoco.mj_resetData(model, data)
  data.qpos[-4:-2] = episode["start"]
  mujoco.mj_forward(model, data)
  path = [data.xpos[model.body("object").id][:2].copy()]
  for ctrl in episode["controls"]:
    data.ctrl[:] = ctrl
    for _ in range(frame_skip):
      mujoco.mj_step(model, data)
    path.append(data.xpos[model.body("object").id][:2].copy())
  return float(np.max(np.linalg.norm(np.array(path) - np.array(episode["object_xy"]), axis=1)))


def test_v2_pusher_pushes_its_object_as_mujoco_2_did():
  """MuJoCo 2.3.7's pushes of v2's object (tests/reference/pusher_mujoco2.py), replayed control by
  control on our v2 model: the object follows them to millimetres. v2's XML as it is (the arm
  passes through the object on MuJoCo >= 3) and v5's model do not."""
  record = json.loads((Path(__file__).parent / "reference" / "pusher_mujoco2.json").read_text())
  assert record["mujoco"] == "2.3.7"
  moved = [np.linalg.norm(np.subtract(e["object_xy"][-1], e["object_xy"][0])) for e in record["episodes"]]
  assert sum(m > 0.03 for m in moved) >= 6  # the reference pushes the object in most episodes

  def median_error(model):
    return np.median([_replayed_object_error(model, e, record["frame_skip"]) for e in record["episodes"]])

  ours = make_task("gym_pusher", physics="mujoco", gym_version="v2").env.model
  xml_as_is = mujoco.MjModel.from_xml_path(gymnasium_xml("pusher.xml"))
  v5 = make_task("gym_pusher", physics="mujoco", gym_version="v5").env.model
  assert median_error(ours) < 0.006
  assert median_error(xml_as_is) > 0.02 and median_error(v5) > 0.01


def _rollouts(name, steps=120, seed=0):
  """Both versions stepped with the same keys and actions (auto-reset included)."""
  out = {}
  for version in ("v2", "v5"):
    task = make_task(name, EPISODE, physics="mujoco", physics_threads=1, gym_version=version)
    step = jax.jit(task.step)
    state = jax.jit(task.reset)(jax.random.key(seed))
    rng = np.random.default_rng(seed)
    records = []
    for t in range(steps):
      action = jnp.asarray(rng.uniform(-1, 1, task.action_size), jnp.float32)
      state, transition, _ = step(state, action, jax.random.key(t))
      records.append((np.asarray(transition.next_obs), float(transition.reward),
                      bool(transition.terminated)))
    out[version] = records
  return out


def test_v2_ant_equals_v5_outside_the_contact_forces():
  runs = _rollouts("gym_ant")
  contact = slice(27, None)
  touched = 0
  for (obs2, r2, term2), (obs5, r5, term5) in zip(runs["v2"], runs["v5"]):
    np.testing.assert_array_equal(obs2[:27], obs5[:27])  # the physics is the same, bit for bit
    np.testing.assert_array_equal(obs2[contact], 0.0)
    assert term2 == term5
    # v5's contact cost, from the clipped forces it observes; v2 has none (and its alive bonus
    # also on a terminal step)
    cost = 5e-4 * float(np.sum(np.square(obs5[contact].astype(np.float64))))
    np.testing.assert_allclose(r2 - r5, cost + float(term5), atol=2e-5)
    touched += cost > 0
  assert touched > 10  # the rollout really has contacts


def test_v2_halfcheetah_equals_v5_and_hopper_differs_only_on_terminal_steps():
  runs = _rollouts("gym_halfcheetah", steps=60)
  for a, b in zip(runs["v2"], runs["v5"]):
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1:] == b[1:]
  runs = _rollouts("gym_hopper", steps=150)
  ends = 0
  for (obs2, r2, term2), (obs5, r5, term5) in zip(runs["v2"], runs["v5"]):
    np.testing.assert_array_equal(obs2, obs5)
    assert term2 == term5
    assert r2 - r5 == pytest.approx(1.0 if term5 else 0.0, abs=1e-6)
    ends += term5
  assert ends >= 1  # random actions make the hopper fall within 150 steps


def test_sparse_thresholds_paper_for_gym_tasks_calibrated_for_brax():
  assert threshold("gym_humanoidstandup") == PAPER_THRESHOLDS["gym_humanoidstandup"] == 0.18
  assert threshold("gym_hopper", "calibrated") == load_thresholds()["gym_hopper"]["threshold"]
  assert threshold("hopper") == load_thresholds()["hopper"]["threshold"]
  assert threshold("hopper", "paper") == 0.605
  task = make_task("gym_sparse_humanoidstandup", physics="mujoco", gym_version="v2")
  assert task.env.threshold == 0.18
  with pytest.raises(ValueError, match="sparse_thresholds 'mine'.*paper, calibrated"):
    threshold("gym_hopper", "mine")


def test_the_version_and_thresholds_are_recorded_and_labelled():
  config = TrainConfig(task="gym_sparse_hopper", gym_version="v2").validate()
  assert config.to_dict()["gym_version"] == "v2"
  assert TrainConfig.from_dict(config.to_dict()) == config
  label = _task_of({"task": "gym_sparse_hopper", "gym_version": "v2", "sparse_thresholds": None})
  assert label == "gym_sparse_hopper [physics=mujoco, gym_version=v2, sparse_thresholds=paper]"
  # a run recorded before these settings existed: v5, calibrated thresholds
  assert _task_of({"task": "gym_sparse_hopper"}) == (
      "gym_sparse_hopper [physics=mujoco, gym_version=v5, sparse_thresholds=calibrated]")
  with pytest.raises(ValueError, match="gym_version must be one of 'v5', 'v2', got 'v3'"):
    TrainConfig(gym_version="v3").validate()
  with pytest.raises(ValueError, match="gym_version='v2' applies to the gym_\\* tasks only, got task 'hopper'"):
    TrainConfig(task="hopper", gym_version="v2").validate()


def test_every_task_has_a_v2_definition():
  for name in SPECS:
    v2 = gym_spec(name, "v2")
    assert v2.gym_id.endswith("-v2") and "cfrc_ext" not in v2.readouts


def test_older_run_folders_resume_only_with_the_thresholds_they_used(tmp_path):
  import json

  from mqes_jax.runner import _run_record, folder_conflict

  def older_record(config):  # config.json as written before gym_version and sparse_thresholds
    record = _run_record(config, None)
    for name in ("gym_version", "sparse_thresholds", "eval_final_epochs"):
      record.pop(name)
    return record | {"gym_model": "v5"}

  for task, resumes_by_default in (("gym_hopper", True), ("gym_sparse_hopper", False)):
    folder = tmp_path / task
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps(older_record(TrainConfig(task=task))))
    why = folder_conflict(TrainConfig(task=task), folder)
    if resumes_by_default:
      assert why is None, why
    else:  # it ran the calibrated threshold; today's default would be the paper's
      assert 'sparse_thresholds: "calibrated" -> "paper"' in why
      assert folder_conflict(TrainConfig(task=task, sparse_thresholds="calibrated"), folder) is None
  assert _run_record(TrainConfig(task="gym_sparse_hopper"), None)["sparse_thresholds"] == "paper"
  assert _run_record(TrainConfig(task="sparse_hopper"), None)["sparse_thresholds"] == "calibrated"
