"""ACER (thesis §4.2, off-policy; Wang et al. 2016, Algorithm 3 for continuous actions): per
collected batch of segments, store them → one on-policy update → Poisson(r) off-policy updates
from replay → observation statistics → weights to the collector workers.

Every collected batch is one trajectory segment of ``algo.segment_length`` steps per copy of the
task. The paper ran 4 asynchronous workers that each learned on their own segments (A3C-style);
here the workers only act and the learner updates on the batch of all their segments,
synchronously (the batched equivalent that TorchRL's collectors support, as for SAC and A2C).

The replay buffer (TorchRL ``ReplayBuffer`` over a ``LazyTensorStorage`` of segments) holds the
behaviour policy's statistics and log-probs with each step, so importance ratios are computed
from them. Checkpoints also hold the buffer while it is at most ``checkpoint.replay_mb``
megabytes (0: never), so a resumed run replays the same data; a larger buffer is left out (said
once), and the resumed run refills it before replaying again (``algo.replay_start_frames``).
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import queue
import signal
import sys
import time
import traceback
from collections import deque
from typing import Any, ClassVar

import torch
import torch.multiprocessing as mp
from omegaconf import DictConfig
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.objectives import SoftUpdate

from beta_rl.checkpoint import rng_state, set_rng_state
from beta_rl.envs import make_env
from beta_rl.errors import ConfigError
from beta_rl.models import RunningNorm
from beta_rl.objectives.acer import ACERLoss
from beta_rl.objectives.acer_fast import ACERFastUpdate, trained_parameters
from beta_rl.policies import action_bounds, param_keys
from beta_rl.trainers import checks, common
from beta_rl.trainers.common import mlp_actor_critic, num_workers
from beta_rl.trainers.loop import Algorithm, Metrics

__all__ = [
    "ACER",
    "HogwildLearners",
    "build",
    "make_loss",
    "replay_bytes",
    "update_observation_statistics",
]


def replay_bytes(buffer: ReplayBuffer) -> int:
    """Bytes a checkpoint of ``buffer`` takes: its storage is allocated whole at the first write,
    so this is the capacity times one segment's size (0 while empty)."""
    if len(buffer) == 0:
        return 0
    return int(buffer.storage[0:1].bytes()) * buffer.storage.max_size


def build(cfg: DictConfig, observation_spec, action_spec):
    """Actor, V and A networks (:func:`~beta_rl.trainers.common.mlp_actor_critic`, then the
    advantage MLP of the stochastic dueling network) and their shared observation norm."""
    nets, actor, value = mlp_actor_critic(cfg, observation_spec, action_spec)
    low, high = action_bounds(action_spec, cfg.dist.name)
    advantage = TensorDictModule(
        nets.advantage(low, high, list(cfg.algo.hidden)),
        in_keys=[*nets.in_keys, "action"],
        out_keys=["advantage"],
    )
    return actor, value, advantage, nets.norm


def update_observation_statistics(
    norm: RunningNorm, loss: ACERLoss, observation: torch.Tensor
) -> None:
    """Merge a batch into the running observation statistics and give the average policy network
    the new ones at once: it keeps its own copy, and a stale one would make the next batch's first
    update compute k = ∇φ KL(π_avg‖π) against another policy."""
    norm.update(observation)
    loss.sync_average_buffers()


def make_loss(cfg: DictConfig, actor, value, advantage) -> ACERLoss:
    """The ACER loss with the options of ``cfg.algo``."""
    algo = cfg.algo
    names = ("gamma", "lmbda", "truncation", "delta", "entropy_coeff")
    return ACERLoss(
        actor,
        value,
        advantage,
        num_samples=int(algo.sdn_samples),
        use_opc=bool(algo.use_opc),
        **{key: float(algo[key]) for key in names},
    )


class ACER(Algorithm):
    """One on-policy update per ``algo.segments_per_update`` segments of the batch, each followed
    by Poisson(``replay_ratio``) updates on segments sampled from replay."""

    counters: ClassVar[tuple[str, ...]] = ("updates",)
    # One intra-op thread: a one-segment update through 64-unit layers gains nothing from more,
    # and extra threads compete with the collector workers for the cores (benchmarks/RESULTS.md).
    threads: ClassVar[int | None] = 1

    @staticmethod
    def validate(cfg: DictConfig) -> None:
        if checks.get(cfg, "dist.name") == "beta_mixture":
            raise ConfigError(
                "algo=acer with dist=beta_mixture: ACER's trust region works on the gradients of "
                "the exact KL with respect to the distribution statistics, and a Beta mixture has "
                "only a bound on its KL; allowed with dist=beta_mixture: algo=ac, algo=trpo"
            )
        checks.workers(cfg)
        checks.number(cfg, "algo.gamma", 0.0, 1.0)
        checks.number(cfg, "algo.lmbda", 0.0, 1.0, open_low=False)
        checks.number(cfg, "algo.entropy_coeff", 0.0, open_low=False)
        checks.number(cfg, "replay_ratio", 0.0, open_low=False)
        for key in ("segment_length", "segments_per_update", "buffer_frames", "sdn_samples"):
            checks.integer(cfg, f"algo.{key}", 1)
        checks.integer(cfg, "algo.replay_start_frames", 0)
        for key in ("lr", "truncation", "delta", "max_grad_norm"):
            checks.number(cfg, f"algo.{key}", 0.0)
        checks.number(cfg, "algo.average_decay", 0.0, 1.0, open_low=False)
        checks.boolean(cfg, "algo.use_opc")
        checks.boolean(cfg, "algo.compile")
        checks.integer(cfg, "algo.learners", 1)

    def __init__(self, cfg: DictConfig, device: torch.device) -> None:
        super().__init__(cfg, device)
        algo = cfg.algo
        self.learners = int(algo.get("learners", 1))
        # learners > 1: each learner process steps its own algo.envs_per_worker copies
        workers = 1 if self.learners > 1 else num_workers(algo.num_workers)
        n_envs = workers * int(algo.envs_per_worker)
        self.seg_len = int(algo.segment_length)
        self.frames_per_batch = n_envs * self.seg_len
        self.per_update = min(int(algo.segments_per_update), n_envs)
        self.replay_ratio = float(cfg.replay_ratio)
        # replay_start_frames and buffer_frames count the frames of all learners: with N > 1
        # each learner's own replay starts at, and holds, 1/N of them (as one learner would)
        self.replay_start = math.ceil(int(algo.replay_start_frames) / self.learners)
        self.max_grad_norm = float(algo.max_grad_norm)
        probe = make_env(cfg.env, num_envs=1, seed=int(cfg.seed))
        self.action_spec = probe.action_spec_unbatched
        self.actor, value, advantage, self.norm = build(
            cfg, probe.observation_spec, self.action_spec
        )
        probe.close()
        self.loss = make_loss(cfg, self.actor, value, advantage).to(device)
        # TorchRL's target updater, registered with the loss; its step is the fast update's
        # soft_update (the same lerp), so it is not called.
        self.average = SoftUpdate(self.loss, eps=float(algo.average_decay))
        self.actor_params, self.critic_params = trained_parameters(self.loss)
        # One Adam for the whole network (policy, V and A), hence one algo.lr.
        self.optim = torch.optim.Adam(self.actor_params + self.critic_params, lr=float(algo.lr))
        self.optimizers = {"optim": self.optim}
        # The update (issue 19): ACERFastUpdate computes ACERLoss.forward's losses and gradients
        # over plain tensors (tests/test_acer_fast.py: the same to 1e-5), then clipping, the NaN
        # guard (check_finite, naming this iteration), Adam, the soft update and the buffer sync.
        self.fast = ACERFastUpdate(
            self.loss,
            self.optim,
            average_decay=float(algo.average_decay),
            max_grad_norm=self.max_grad_norm,
            check=self.check_finite,
            compile=bool(algo.get("compile", False)),
        )
        capacity = max(n_envs, int(algo.buffer_frames) // (self.seg_len * self.learners))
        self.buffer = ReplayBuffer(
            storage=LazyTensorStorage(capacity, device=device), batch_size=self.per_update
        )
        self.updates = 0
        self._replay_noted = False  # the buffer outgrew checkpoint.replay_mb (said once)
        self._learner_states: list | None = None  # learners > 1: from a checkpoint, for each

    def make_collector(self, total_frames: int, seed: int):
        """``algo.learners=1``: the loop's collector. More: :class:`HogwildLearners`, which
        yields the batches the learner processes collected and learned from."""
        if self.learners == 1:
            return super().make_collector(total_frames, seed)
        self.collector = HogwildLearners(self, total_frames // self.frames_per_batch, seed)
        return self.collector

    def _step(self, segments) -> Metrics:
        """One gradient update on ``segments``, then the average policy network's
        (:class:`~beta_rl.objectives.acer_fast.ACERFastUpdate`; the policy and the critics are
        clipped apart: the critic's gradient grows with the returns' scale and, clipped
        together, would shrink the policy's step with it)."""
        return {f"acer/{k}": v for k, v in self.fast(segments).items()}

    def learn(self, batch) -> list[Metrics]:
        """Store a collected batch ``[..., time]`` of segments and learn from it: each
        on-policy update, then its Poisson(r) replays, then the observation statistics."""
        batch = batch.reshape(-1, batch.shape[-1])  # [envs, time]: one segment per copy
        data = batch.select(*self.loss.in_keys).to(self.device)
        self.buffer.extend(data)
        infos, replays = [], 0
        for chunk in data.split(self.per_update, 0):  # each on-policy update, then its replays
            infos.append(self._step(chunk))
            if self.replay_ratio > 0 and len(self.buffer) * self.seg_len >= self.replay_start:
                for _ in range(int(torch.poisson(torch.tensor(self.replay_ratio)).item())):
                    infos.append(self._step(self.buffer.sample()))
                    replays += 1
        self.updates += len(infos)
        update_observation_statistics(self.norm, self.loss, data["observation"])
        return [*infos, {"acer/replay_updates_per_batch": float(replays)}]

    def update(self, batch) -> list[Metrics]:
        if self.learners > 1:  # the learners learned from it already: their metrics
            infos, updates = self.collector.metrics
            self.updates += updates
            return infos
        infos = self.learn(batch)
        self.collector.update_policy_weights_()
        return infos

    def replay_state(self) -> dict | None:
        """The replay buffer's state while it fits ``checkpoint.replay_mb``, else None."""
        limit = float(self.cfg.checkpoint.replay_mb) * 2**20
        size = replay_bytes(self.buffer)
        if 0 < size <= limit:
            return self.buffer.state_dict()
        if size > limit > 0 and not self._replay_noted:
            self._replay_noted = True
            print(
                f"beta-rl: the replay buffer ({size / 2**20:.0f} MB) exceeds "
                f"checkpoint.replay_mb={self.cfg.checkpoint.replay_mb}: checkpoints from now on "
                "hold no replay (a resumed run refills it)",
                file=sys.stderr,
            )
        return None

    def extra_state(self) -> dict[str, Any]:
        """The replay buffer, while it fits ``checkpoint.replay_mb``; with ``algo.learners`` > 1
        every learner's replay, RNG state and counters (``learners``), and no ``replay``."""
        if self.learners > 1:
            return {"replay": None, "learners": self.collector.states()}
        return {"replay": self.replay_state()}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        if state.get("replay") is not None:
            self.buffer.load_state_dict(state["replay"])
        learners = state.get("learners")
        if self.learners > 1 and learners is not None and len(learners) == self.learners:
            self._learner_states = list(learners)

    # -- a Hogwild learner (algo.learners > 1), in its own process --------------------------------
    def learner_main(
        self, index: int, seed: int, state: bytes | None, tickets, commands, results, parent: int
    ) -> None:
        """Learner ``index``, forked from the main process: it collects with its own
        ``algo.envs_per_worker`` copies of the task (seeded ``seed + 100·index``, then
        :func:`~beta_rl.trainers.common.make_collector`'s ``+ 1000``) into its own replay
        buffer, and updates the shared model in place (Hogwild; the parameters, the average
        network, the observation statistics and Adam's moments are in shared memory). It takes
        one ticket (the frame budget of all learners, in batches) per batch, sends each batch's
        episode and policy statistics and update metrics to the main process, and answers its
        ``state`` requests (replay, RNG, counters, as bytes) between batches; it ends on
        ``stop`` or when the main process is gone."""
        for signum in common._worker_signals():  # the main process decides the stop
            signal.signal(signum, signal.SIG_IGN)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, common._worker_signals())

        def alive() -> bool:
            return os.getppid() == parent

        def send(message) -> None:
            while alive():
                try:
                    results.put(message, timeout=1.0)
                    return
                except queue.Full:
                    continue

        class NonFinite(Exception):
            pass

        def check(values: dict[str, torch.Tensor]) -> None:
            bad = [f"{k}={float(v)}" for k, v in values.items() if not torch.isfinite(v).all()]
            raise NonFinite(", ".join(bad))

        collector = None
        try:
            self.fast.check = check
            self.buffer = ReplayBuffer(
                storage=LazyTensorStorage(self.buffer.storage.max_size, device=self.device),
                batch_size=self.per_update,
            )
            self.updates, batches = 0, 0
            torch.manual_seed(seed + 7919 * (index + 1))
            if state is not None:
                saved = torch.load(io.BytesIO(state), weights_only=False)
                if saved["replay"] is not None:
                    self.buffer.load_state_dict(saved["replay"])
                set_rng_state(saved["rng"])
                self.updates, batches = saved["updates"], saved["batches"]
            collector = common.make_collector(
                self.cfg.env,
                self.actor,
                workers=1,
                envs_per_worker=int(self.cfg.algo.envs_per_worker),
                frames_per_batch=self.frames_per_batch,
                total_frames=-1,
                seed=seed + 100 * index,
            )
            stream = iter(collector)
            keep = [
                "action",
                *param_keys(self.cfg.dist.name),
                ("next", "done"),
                ("next", "episode_reward"),
                ("next", "step_count"),
            ]
            wait = 0.0  # seconds to wait for a command: 0 while tickets are left
            while alive():
                try:
                    command = commands.get(timeout=wait) if wait else commands.get_nowait()
                except queue.Empty:
                    command = None
                if command == "stop":  # (what it sent is flushed at exit: the main process
                    return  # reads the queue until its learners have ended)
                if command == "state":
                    buf = io.BytesIO()
                    torch.save(
                        {
                            "replay": self.replay_state(),
                            "rng": rng_state(),
                            "updates": self.updates,
                            "batches": batches,
                        },
                        buf,
                    )
                    send(("state", index, buf.getvalue()))
                    continue
                with tickets.get_lock():
                    granted = tickets.value > 0
                    if granted:
                        tickets.value -= 1
                wait = 0.0 if granted else 1.0  # the budget is spent: wait for the main process
                if not granted:
                    continue
                batch = next(stream)
                before = self.updates
                infos = self.learn(batch)
                batches += 1
                # as bytes, as the states: no tensor (and no file descriptor) crosses the queue
                small = io.BytesIO()
                torch.save(batch.reshape(-1, batch.shape[-1]).select(*keep).clone(), small)
                send(("batch", index, small.getvalue(), (infos, self.updates - before)))
        except NonFinite as err:
            send(("diverged", index, str(err)))
        except BaseException:
            send(("error", index, traceback.format_exc()))
        finally:
            if collector is not None:
                collector.shutdown()
            if not alive():  # nobody reads the queue: do not wait to flush it at exit
                results.cancel_join_thread()


class HogwildLearners:
    """``algo.learners`` = N learner processes (Wang et al. 2016's and the thesis' asynchronous
    setup; Hogwild, Recht et al. 2011), as the loop's collector: it yields, in arrival order,
    the batches the learners collected and already learned from (:meth:`ACER.learner_main`),
    ``batches`` of them over all learners, and holds each one's metrics in :attr:`metrics`
    for :meth:`ACER.update`. The model, the average policy network, the observation statistics
    and Adam's state are moved to shared memory before the learners are forked, so this
    process evaluates and checkpoints the very tensors they update. :meth:`states` asks every
    learner for its replay, RNG state and counters (for a checkpoint); :meth:`shutdown` stops
    them. A learner's non-finite loss or gradient (found before its step) becomes the loop's
    :class:`~beta_rl.errors.TrainingDiverged`; a learner's error or death, a ``RuntimeError``."""

    def __init__(self, algo: ACER, batches: int, seed: int) -> None:
        self.algo, self.remaining = algo, batches
        for tensor in algo.loss.state_dict(keep_vars=True).values():
            tensor.share_memory_()  # in place: every module and view of these storages follows
        algo.fast.share_adam_state()
        ctx = mp.get_context("fork")  # the learners start from this process's model at once
        self.tickets = ctx.Value("q", batches)
        self.results = ctx.Queue(maxsize=4 * algo.learners)
        self.commands = [ctx.Queue() for _ in range(algo.learners)]
        self.pending: deque = deque()
        self.metrics: tuple[list[Metrics], int] = ([], 0)
        states = algo._learner_states or [None] * algo.learners
        parent = os.getpid()
        self.processes = []
        with common._signals_blocked():
            for index in range(algo.learners):
                proc = ctx.Process(
                    target=algo.learner_main,
                    args=(index, seed, states[index], self.tickets, self.commands[index]),
                    kwargs={"results": self.results, "parent": parent},
                    daemon=True,
                    name=f"beta-rl-learner-{index}",
                )
                proc.start()
                self.processes.append(proc)

    def _next(self, pending: bool = True):
        if pending and self.pending:
            return self.pending.popleft()
        while True:
            try:
                return self.results.get(timeout=1.0)
            except queue.Empty:
                for index, proc in enumerate(self.processes):
                    if not proc.is_alive():
                        raise RuntimeError(
                            f"ACER learner {index} ended unexpectedly (exit code {proc.exitcode})"
                        ) from None

    def _raise(self, message) -> None:
        kind, index, payload = message[:3]
        if kind == "diverged":
            raise self.algo.diverged(f"{payload} (learner {index})")
        raise RuntimeError(f"ACER learner {index} failed:\n{payload}")

    def __iter__(self):
        while self.remaining > 0:
            message = self._next()
            if message[0] == "batch":
                self.remaining -= 1
                self.metrics = message[3]
                yield torch.load(io.BytesIO(message[2]), weights_only=False)
            elif message[0] != "state":
                self._raise(message)

    def states(self) -> list[bytes]:
        """Every learner's state (bytes of its replay, RNG and counters), between its batches;
        the batches that arrive meanwhile are kept for the loop."""
        for commands in self.commands:
            commands.put("state")
        got: dict[int, bytes] = {}
        while len(got) < len(self.commands):
            message = self._next(pending=False)
            if message[0] == "state":
                got[message[1]] = message[2]
            elif message[0] == "batch":
                self.pending.append(message)
            else:
                self._raise(message)
        return [got[index] for index in range(len(self.commands))]

    def shutdown(self) -> None:
        """Stop the learners, reading what they still send (a learner blocked on a full queue
        then sees its ``stop``); one still running after 30 s is killed."""
        for commands in self.commands:
            commands.put("stop")
        deadline = time.monotonic() + 30
        while any(p.is_alive() for p in self.processes) and time.monotonic() < deadline:
            with contextlib.suppress(Exception):  # what they send now is dropped
                self.results.get(timeout=0.1)
        for proc in self.processes:
            if proc.is_alive():
                proc.kill()
            proc.join()
