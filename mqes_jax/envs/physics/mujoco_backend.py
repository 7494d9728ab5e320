"""MuJoCo C on the host's cores, called from inside the compiled loop (``physics = "mujoco"``).

Each simulation's whole physics state is its ``mjSTATE_INTEGRATION`` row (time, qpos, qvel, act,
warm start, controls, ...), carried in the loop's state bit for bit as float64, viewed as uint32
words (the program itself stays float32). A call of ``step`` loads every row of the batch into a
``mujoco.batch.Batch``, steps them on a persistent thread pool, and returns the new rows and the
fields the task reads. Everything is a pure function of its inputs, so checkpoints, resume,
``vmap`` over members and ``mqes_action`` work as with any JAX environment, and a rollout equals
Gymnasium's own environment's.

Under ``vmap`` the callback receives the whole batch (``vmap_method="broadcast_all"``): one host
call per loop iteration steps every member's environments. A run sharded over devices runs its
program per device (``runner.over_devices``), so each device calls with its own members, at the
same time as the others, each call on a ``Batch`` (and threads) of its own; under jax.distributed
each process steps its own members on its own host.

Gymnasium calls ``mj_rnePostConstraint`` after every ``mj_step`` (Ant and the Humanoids read
``cfrc_ext``). ``Batch.step`` does not, and computing it from a sensor would use the kinematics of
the step's first Runge-Kutta stage rather than the ones ``mj_step`` leaves. So for such tasks the
batch keeps one MjData per simulation (``persistent=True``), and each is copied out after the
step and passed to ``mj_rnePostConstraint``, exactly as Gymnasium does. After a reset the fields
are zero, as Gymnasium's are (``mj_resetData`` clears them and ``mj_forward`` does not set them).

A simulation that MuJoCo flags as unstable (bad qpos, qvel or qacc, or an error) is reported in
``unstable``; the task ends its episode, and the loop resets it.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import mujoco
import mujoco.batch
import numpy as np

from mqes_jax.envs.physics import POST_CONSTRAINT_FIELDS, Readout, field_shapes, take_during_step

_INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION
_INSTABILITY_WARNINGS = [int(mujoco.mjtWarning.mjWARN_BADQPOS),
                         int(mujoco.mjtWarning.mjWARN_BADQVEL),
                         int(mujoco.mjtWarning.mjWARN_BADQACC)]


def _split64(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  hi = x.astype(np.float32)
  return hi, (x - hi.astype(np.float64)).astype(np.float32)


class _Slot:
  """One ``mujoco.batch.Batch`` with what its calls reuse: live views of the fields they read and
  write (bound once; a derived field is copied out only by calls after it is bound), and an MjData
  per simulation for ``mj_rnePostConstraint``."""

  def __init__(self, batch, names):
    self.batch = batch
    self.views = {name: batch.bind(name) for name in names}
    self.warning = batch.warning  # a live view; index it per call (fancy indexing copies)
    self.datas: list = []


class _HostBatches:
  """The host side: ``mujoco.batch.Batch``es per batch size and kind (reset or step), made on
  first use and kept, so that their thread pools persist between calls.

  A Batch must not be called from two threads at once, and the devices of a sharded run call at
  once (one call per device's shard of the members), so each call takes an idle Batch of its size
  and gives it back after: as many are made as calls run at the same time. Any Batch gives the
  same result, since a call loads every row it steps."""

  def __init__(self, model, readouts, frame_skip, threads):
    self.model = model
    self.readouts = readouts
    self.frame_skip = frame_skip
    self.threads = threads or os.cpu_count() or 1
    self.post_constraint = [n for n in readouts if n in POST_CONSTRAINT_FIELDS]
    self.shapes = field_shapes(model, readouts)
    self._idle: dict = {}
    self._lock = threading.Lock()  # guards the idle lists and counters; the Batches run unlocked
    self.step_seconds_by_size: dict[int, float] = {}
    """Wall seconds spent in ``step`` calls so far, all devices' summed, by the calls' number of
    simulations, which tells a loop's training steps (members x num_envs a call) from its
    evaluations' (members x eval_episodes)."""
    self._post_constraint_s = 0.0
    self.simulations_stepped = 0
    self._tickets = itertools.count()
    self._started: dict = {}  # ticket -> Future of a step started by ``step_begin``
    self._pool: ThreadPoolExecutor | None = None

  @property
  def host_seconds(self) -> dict[str, float]:
    """Wall seconds spent in ``step`` calls so far, and of them in the post-constraint pass
    (benchmarks read them)."""
    return {"step": sum(self.step_seconds_by_size.values()), "post_constraint": self._post_constraint_s}

  @contextlib.contextmanager
  def _slot(self, n: int, persistent: bool):
    key = (n, persistent)
    with self._lock:
      idle = self._idle.setdefault(key, [])
      slot = idle.pop() if idle else None
    if slot is None:
      slot = self._new_slot(n, persistent)
    try:
      yield slot
    finally:
      with self._lock:
        self._idle[key].append(slot)

  def _new_slot(self, n: int, persistent: bool) -> _Slot:
    # no more threads than simulations: idle threads only add synchronisation
    batch = mujoco.batch.Batch(self.model, nsim=n, nthread=min(self.threads, n),
                               persistent=persistent)
    names = [name for name in (*self.readouts, "qpos", "qvel", "ctrl")
             if name not in self.post_constraint]
    return _Slot(batch, names)

  def _read(self, slot, n, post):
    his, los = [], []
    for name in self.readouts:
      if name in self.post_constraint:
        x = post[name] if post is not None else np.zeros((n,) + self.shapes[name])
      else:
        x = slot.views[name]
      hi, lo = _split64(np.asarray(x, np.float64).reshape(n, -1))
      his.append(hi)
      los.append(lo)
    return np.concatenate(his, axis=1), np.concatenate(los, axis=1)

  def reset(self, qpos_offset, qvel_offset):
    lead = qpos_offset.shape[:-1]
    qpos_offset = np.asarray(qpos_offset, np.float64).reshape(-1, self.model.nq)
    qvel_offset = np.asarray(qvel_offset, np.float64).reshape(-1, self.model.nv)
    n = qpos_offset.shape[0]
    with self._slot(n, persistent=False) as slot:
      batch = slot.batch
      batch.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)
      slot.views["qpos"][:] = self.model.qpos0 + qpos_offset
      slot.views["qvel"][:] = qvel_offset  # Gymnasium's init_qvel is zero
      batch.forward()
      rows = np.array(batch.state)
      hi, lo = self._read(slot, n, None)
    words = rows.view(np.uint32)
    return (words.reshape(lead + words.shape[1:]), hi.reshape(lead + hi.shape[1:]),
            lo.reshape(lead + lo.shape[1:]))

  def step(self, words, ctrl):
    t0 = time.perf_counter()
    lead = words.shape[:-1]
    rows = np.ascontiguousarray(words.reshape(-1, words.shape[-1])).view(np.float64)
    ctrl = np.asarray(ctrl, np.float64).reshape(-1, self.model.nu)
    n = rows.shape[0]
    with self._slot(n, persistent=bool(self.post_constraint)) as slot:
      batch = slot.batch
      batch.state[:] = rows
      slot.views["ctrl"][:] = ctrl
      warnings_before = slot.warning[:, _INSTABILITY_WARNINGS, 1]  # a copy (fancy indexing)
      unstable = np.zeros(n, bool)
      try:
        batch.step(nstep=self.frame_skip)
      except mujoco.batch.SimulationError as e:
        unstable[np.asarray(e.ids, int)] = True
      unstable |= np.any(slot.warning[:, _INSTABILITY_WARNINGS, 1] > warnings_before, axis=1)
      t_post = time.perf_counter()
      post = self._post_constraint(slot, n) if self.post_constraint else None
      post_s = time.perf_counter() - t_post
      rows = np.array(batch.state)
      hi, lo = self._read(slot, n, post)
    words = rows.view(np.uint32)
    with self._lock:
      self.simulations_stepped += n
      self.step_seconds_by_size[n] = self.step_seconds_by_size.get(n, 0.0) + time.perf_counter() - t0
      self._post_constraint_s += post_s
    return (words.reshape(lead + words.shape[1:]), hi.reshape(lead + hi.shape[1:]),
            lo.reshape(lead + lo.shape[1:]), unstable.reshape(lead).astype(np.float32))

  _MOST_STARTED = 64
  """Steps started and not yet waited for, at most: a ticket XLA never passes on (a duplicated
  start) is dropped past this many."""

  def step_begin(self, words, ctrl):
    """Starts ``step(words, ctrl)`` on a host thread and returns at once: its ticket, one per
    simulation (int32, the batch's shape), for ``step_end``."""
    words, ctrl = np.array(words), np.array(ctrl)  # the callback's buffers live only during it
    with self._lock:
      if self._pool is None:  # a thread per concurrent call (the devices of a sharded run)
        self._pool = ThreadPoolExecutor(max_workers=8, thread_name_prefix="mujoco-step")
      ticket = next(self._tickets) % 2**31
      self._started[ticket] = self._pool.submit(self.step, words, ctrl)
      while len(self._started) > self._MOST_STARTED:
        self._started.pop(next(iter(self._started)))
    return np.full(words.shape[:-1], ticket, np.int32)

  def step_end(self, ticket, words, ctrl, after):
    """The result of the step that ``step_begin`` started (``after``: device work it waited for,
    unused). A ticket no start holds (XLA may run a pure call twice) steps here, the same step."""
    with self._lock:
      started = self._started.pop(int(np.ravel(ticket)[0]), None)
    return started.result() if started is not None else self.step(words, ctrl)

  def _post_constraint(self, slot, n):
    """``mj_rnePostConstraint`` on each simulation's MjData, as Gymnasium calls it after
    ``mj_step``. Serial: ``get_data``'s copy (~6 us, several times the call itself) holds the GIL,
    so Python threads only contend for it (on 16 cores they made the pass about twice as slow as
    one thread)."""
    batch = slot.batch
    while len(slot.datas) < n:
      slot.datas.append(mujoco.MjData(self.model))
    out = {name: np.empty((n,) + self.shapes[name]) for name in self.post_constraint}
    for i in range(n):
      data = batch.get_data(i, slot.datas[i])
      mujoco.mj_rnePostConstraint(self.model, data)
      for name in self.post_constraint:
        out[name][i] = getattr(data, name)
    return out


class MujocoPhysics:
  """``reset`` and ``step`` of one simulation, pure and vmappable, stepped by MuJoCo C on the
  host."""

  backend = "mujoco"

  def __init__(self, model, readouts: tuple[str, ...], frame_skip: int, threads: int | None = None):
    self.model = model
    self.readouts = tuple(readouts)
    self.frame_skip = frame_skip
    self.host = _HostBatches(model, self.readouts, frame_skip, threads)
    self.shapes = self.host.shapes
    self.sizes = [int(np.prod(self.shapes[n])) for n in self.readouts]
    self.words = 2 * mujoco.mj_stateSize(model, _INTEGRATION)

  def _unpack(self, hi, lo) -> Readout:
    offsets = np.cumsum([0] + self.sizes)
    take = lambda x: {n: x[..., offsets[i]:offsets[i + 1]].reshape(x.shape[:-1] + self.shapes[n])
                      for i, n in enumerate(self.readouts)}
    return Readout(hi=take(hi), lo=take(lo))

  def reset(self, qpos_offset, qvel_offset):
    k = sum(self.sizes)
    shapes = (jax.ShapeDtypeStruct((self.words,), jnp.uint32),
              jax.ShapeDtypeStruct((k,), jnp.float32), jax.ShapeDtypeStruct((k,), jnp.float32))
    words, hi, lo = jax.pure_callback(self.host.reset, shapes,
                                      jnp.asarray(qpos_offset, jnp.float32),
                                      jnp.asarray(qvel_offset, jnp.float32),
                                      vmap_method="broadcast_all")
    return words, self._unpack(hi, lo)

  def step(self, words, ctrl):
    """One step. Inside ``physics.during_host_step`` the host's step is started, the context's
    device work traced, and the step waited for after it: the host steps while the device works
    (the optimisation barriers order the calls around that work)."""
    k = sum(self.sizes)
    shapes = (jax.ShapeDtypeStruct((self.words,), jnp.uint32),
              jax.ShapeDtypeStruct((k,), jnp.float32), jax.ShapeDtypeStruct((k,), jnp.float32),
              jax.ShapeDtypeStruct((), jnp.float32))
    ctrl = jnp.asarray(ctrl, jnp.float32)
    job = take_during_step()
    if job is None:
      words, hi, lo, unstable = jax.pure_callback(self.host.step, shapes, words, ctrl,
                                                  vmap_method="broadcast_all")
      return words, self._unpack(hi, lo), unstable
    ticket = jax.pure_callback(self.host.step_begin, jax.ShapeDtypeStruct((), jnp.int32), words,
                               ctrl, vmap_method="broadcast_all")
    ticket, args = jax.lax.optimization_barrier((ticket, job.args))
    job.result = jax.lax.optimization_barrier(job.fn(args))
    after = jnp.ravel(jax.tree.leaves(job.result)[0])[:1]  # all of the work, through the barrier
    words, hi, lo, unstable = jax.pure_callback(self.host.step_end, shapes, ticket, words, ctrl,
                                                after, vmap_method="broadcast_all")
    return words, self._unpack(hi, lo), unstable

  def qpos_qvel(self, words) -> tuple[np.ndarray, np.ndarray]:
    """Host helper (tests, rendering): float64 qpos and qvel of the state ``words``."""
    rows = np.asarray(words).reshape(-1, self.words).view(np.float64)
    qpos = np.empty((rows.shape[0], self.model.nq))
    qvel = np.empty((rows.shape[0], self.model.nv))
    data = mujoco.MjData(self.model)
    for i, row in enumerate(rows):
      mujoco.mj_setState(self.model, data, row, _INTEGRATION)
      qpos[i], qvel[i] = data.qpos, data.qvel
    return qpos, qvel
