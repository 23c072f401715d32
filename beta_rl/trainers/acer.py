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
import warnings
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import torch
import torch.multiprocessing as mp
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch.func import functional_call, grad
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.objectives import SoftUpdate

from beta_rl import checks
from beta_rl.arguments import ALGORITHMS
from beta_rl.checkpoint import rng_state, safe_load, set_rng_state
from beta_rl.models import RunningNorm
from beta_rl.objectives.acer import OUT_KEYS, ACERLoss
from beta_rl.policies import action_bounds, param_keys
from beta_rl.trainers import common
from beta_rl.trainers.common import mlp_actor_critic, task_specs
from beta_rl.trainers.common import num_workers as num_workers_of
from beta_rl.trainers.loop import Algorithm, Metrics, own_args
from beta_rl.workers import worker_signals

__all__ = [
    "ACER",
    "METRICS",
    "ACERUpdate",
    "AverageUpdate",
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


def build(observation_spec, action_spec, *, hidden: Sequence[int], **policy: Any):
    """Actor, V and A networks (:func:`~beta_rl.trainers.common.mlp_actor_critic` with the
    ``policy`` settings ``dist``, ``dist_options``, ``model``, ``model_options``, then the
    advantage MLP of the stochastic dueling network) and their shared observation norm."""
    nets, actor, value = mlp_actor_critic(observation_spec, action_spec, hidden=hidden, **policy)
    low, high = action_bounds(action_spec, policy["dist"])
    advantage = TensorDictModule(
        nets.advantage(low, high, list(hidden)),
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


def make_loss(actor, value, advantage, **args: Any) -> ACERLoss:
    """The ACER loss with :class:`ACER`'s arguments of the same names (``gamma``, ``lmbda``,
    ``truncation``, ``delta``, ``entropy_coeff``, ``sdn_samples``, ``use_opc``)."""
    names = ("gamma", "lmbda", "truncation", "delta", "entropy_coeff")
    return ACERLoss(
        actor,
        value,
        advantage,
        num_samples=int(args["sdn_samples"]),
        use_opc=bool(args["use_opc"]),
        **{key: float(args[key]) for key in names},
    )


#: The diagnostics of one update (:class:`ACERUpdate`): the loss's, without
#: ``loss_objective`` (not the objective's value), then the two gradient norms.
METRICS = (*(k for k in OUT_KEYS if k != "loss_objective"), "grad_norm_actor", "grad_norm_critic")


class ACERUpdate:
    """One ACER gradient step on a batch of segments: :class:`ACERLoss`, the gradient of
    ``loss_objective + loss_critic``, ``clip_grad_norm_`` of the actor's and of the critics'
    gradients apart (the critic's grows with the returns' scale and, clipped together, would
    shrink the policy's step with it), the finiteness check, the optimizer's step and the
    average policy network's ``SoftUpdate``.

    With ``compile=True`` (and a loss whose terms have closed forms, ``loss.closed_form``; for
    other distributions the flag is ignored) the loss and its gradient are one
    ``torch.compile``'d graph: ``torch.func.grad`` over ``functional_call`` of the loss's
    :attr:`~beta_rl.objectives.acer.ACERLoss.functional_module`, so the backward pass is traced
    into it and no autograd graph runs. Random draws keep eager's generator (inductor's
    ``fallback_random``), so it computes what the eager update computes. The first call
    compiles, and each new batch shape compiles again; if the first compile fails (e.g. no C++
    compiler), a warning says so and the eager update runs.

    Args:
        loss: the loss.
        optimizer: over ``loss.trained_parameters()`` (the actor's, then the critics').
        average: the ``SoftUpdate`` of ``loss``'s target actor.
        max_grad_norm: the bound of each of the two gradient norms.
        check: called with the losses and gradient norms (tensors) when one of them is not
            finite, before the step; it should raise (the trainer's ``check_finite``). It
            raises ``FloatingPointError`` if it does not.
        compile: see above.
    """

    def __init__(
        self,
        loss: ACERLoss,
        optimizer: torch.optim.Optimizer,
        average: SoftUpdate,
        *,
        max_grad_norm: float,
        check: Callable[[dict[str, torch.Tensor]], None] | None = None,
        compile: bool = False,
    ) -> None:
        self.loss, self.optimizer, self.average = loss, optimizer, average
        self.max_grad_norm = float(max_grad_norm)
        self.check = check
        self.actor_params, self.critic_params = loss.trained_parameters()
        self.compiled = bool(compile) and loss.closed_form
        self._compile_ran = False
        if self.compiled:
            self._names = loss.trained_names()
            self._gradient = torch.compile(
                self._loss_and_gradient, dynamic=False, options={"fallback_random": True}
            )

    def _loss_and_gradient(self, params: dict[str, torch.Tensor], tensors: tuple):
        """The loss's outputs (detached) and the gradient of ``loss_objective + loss_critic``
        with respect to ``params`` (the trained tensors by name), as one function."""

        def total(values: dict[str, torch.Tensor]):
            out = functional_call(self.loss.functional_module, values, tensors)
            return out["loss_objective"] + out["loss_critic"], out

        grads, out = grad(total, has_aux=True)(params)
        grads = [grads[n] for n in self._names]
        na = len(self.actor_params)
        # the first half of clip_grad_norm_, in the graph: the actor's and the critics' norms
        norms = [torch.nn.utils.get_total_norm(part) for part in (grads[:na], grads[na:])]
        return grads, norms, {k: v.detach() for k, v in out.items()}

    def _losses_and_grads(self, batch) -> tuple[dict[str, torch.Tensor], list | None]:
        """The loss's outputs, their gradient left in each trained tensor's ``.grad``, and (when
        compiled) the actor's and the critics' gradient norms; else None."""
        params = self.actor_params + self.critic_params
        if self.compiled:
            self.loss.average_policy  # noqa: B018  (built outside the traced function)
            named = {n: p.detach() for n, p in zip(self._names, params, strict=True)}
            try:
                grads, norms, out = self._gradient(named, self.loss.tensors(batch))
            except Exception as err:  # noqa: BLE001  (the compiler, not the maths)
                if self._compile_ran:
                    raise
                first = str(err).splitlines()[0] if str(err) else ""
                warnings.warn(
                    f"ACER: algo.compile=true failed ({type(err).__name__}: {first}); using the "
                    "eager update",
                    RuntimeWarning,
                    stacklevel=3,
                )
                self.compiled = False
                return self._losses_and_grads(batch)
            self._compile_ran = True
            for p, g in zip(params, grads, strict=True):
                p.grad = g
            return out, norms
        out = self.loss.core(*self.loss.tensors(batch))  # forward without the output TensorDict
        self.optimizer.zero_grad(set_to_none=True)
        (out["loss_objective"] + out["loss_critic"]).backward()
        return out, None

    def __call__(self, batch) -> dict[str, float]:
        """One update; returns :data:`METRICS` as floats."""
        out, norms = self._losses_and_grads(batch)
        bound = self.max_grad_norm
        if norms is None:
            clip = torch.nn.utils.clip_grad_norm_
            actor_norm = clip(self.actor_params, bound, foreach=True)
            critic_norm = clip(self.critic_params, bound, foreach=True)
        else:  # the compiled graph computed the norms: clip_grad_norm_'s second half
            actor_norm, critic_norm = norms
            torch.nn.utils.clip_grads_with_norm_(self.actor_params, bound, actor_norm, foreach=True)
            torch.nn.utils.clip_grads_with_norm_(
                self.critic_params, bound, critic_norm, foreach=True
            )
        values = torch.stack(
            [out["loss_objective"].detach(), out["loss_critic"].detach(), actor_norm, critic_norm]
        )
        if not bool(torch.isfinite(values).all()):
            names = ("loss_objective", "loss_critic", "grad_norm_actor", "grad_norm_critic")
            named = dict(zip(names, values, strict=True))
            if self.check is not None:
                self.check(named)
            raise FloatingPointError(f"ACER update: a non-finite value in {named}")
        self.optimizer.step()
        self.average.step()
        metrics = torch.stack([out[k].detach() for k in METRICS[:-2]] + [actor_norm, critic_norm])
        return dict(zip(METRICS, metrics.tolist(), strict=True))


class AverageUpdate(SoftUpdate):
    """TorchRL's ``SoftUpdate`` of the average policy network, φ_avg ← α·φ_avg + (1 − α)·φ
    (α = ``eps``), stepping its (source, target) tensor pairs one ``lerp_`` each: its own
    ``step`` goes through TensorDict operations that cost more than the arithmetic of a few
    small layers. The pairs are the ones ``SoftUpdate`` selected (the trained tensors; the
    buffers are :meth:`ACERLoss.sync_average_buffers`'), the very tensors of the loss."""

    @torch.no_grad()
    def step(self) -> None:
        pairs = self.__dict__.get("_pairs")
        if pairs is None:
            pairs = []
            for key, source in self._sources.items(True, True):
                key = key if isinstance(key, tuple) else (key,)
                target = self._targets.get((f"target_{key[0]}", *key[1:]))
                if target.requires_grad:
                    raise RuntimeError("the target parameter is part of a graph.")
                pairs.append((source, target))
            self.__dict__["_pairs"] = pairs
        weight = 1.0 - self.eps
        for source, target in pairs:
            target.lerp_(source, weight)


def make_optimizer(loss: ACERLoss, lr: float) -> torch.optim.Adam:
    """One Adam for the whole network (policy, V and A), hence one ``algo.lr``: the fused
    implementation (one kernel for every tensor), or the multi-tensor one where the device
    has no fused Adam."""
    actor, critic = loss.trained_parameters()
    try:
        return torch.optim.Adam(actor + critic, lr=lr, fused=True)
    except RuntimeError:
        return torch.optim.Adam(actor + critic, lr=lr, foreach=True)


def share_optimizer_state(optimizer: torch.optim.Optimizer) -> None:
    """Give every parameter its Adam state now (zero moments and step count, as Adam's first
    step would) and move it to shared memory, for Hogwild learners forked from this process:
    they all update the same moments and step counts in place, and this process's optimizer
    (and its ``state_dict``, which checkpoints save) holds them."""
    for group in optimizer.param_groups:
        for p in group["params"]:
            state = optimizer.state[p]
            if not state:
                state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
                state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            for value in state.values():
                if isinstance(value, torch.Tensor):
                    value.share_memory_()


def to_bytes(value: Any) -> bytes:
    """``torch.save`` into bytes (tensors, plain containers and numbers only)."""
    buf = io.BytesIO()
    torch.save(value, buf)
    return buf.getvalue()


def from_bytes(data: bytes) -> Any:
    """What :func:`to_bytes` wrote, loaded with ``weights_only=True``
    (:func:`~beta_rl.checkpoint.safe_load`: a learner state of an earlier checkpoint, with numpy's
    legacy RNG array, loads too; anything carrying code is refused)."""
    return safe_load(data, "resume (a learner's state)")


class ACER(Algorithm):
    """One on-policy update per ``algo.segments_per_update`` segments of the batch, each followed
    by Poisson(``replay_ratio``) updates on segments sampled from replay."""

    counters: ClassVar[tuple[str, ...]] = ("updates",)
    # One intra-op thread: a one-segment update through 64-unit layers gains nothing from more,
    # and extra threads compete with the collector workers for the cores (benchmarks/RESULTS.md).
    threads: ClassVar[int | None] = 1

    name: ClassVar[str] = "acer"
    ARGS: ClassVar[dict[str, checks.Check]] = ALGORITHMS["acer"].checks

    def __init__(
        self,
        env,
        *,
        num_workers: int | str = "auto",
        segment_length: int = 50,
        segments_per_update: int = 1,
        buffer_frames: int = 100000,
        replay_start_frames: int = 10000,
        replay_ratio: float = 4.0,
        lr: float = 3e-4,
        gamma: float = 0.995,
        lmbda: float = 1.0,
        truncation: float = 10.0,
        delta: float = 1.0,
        sdn_samples: int = 5,
        average_decay: float = 0.995,
        entropy_coeff: float = 0.001,
        use_opc: bool = True,
        max_grad_norm: float = 40.0,
        hidden: Sequence[int] = (64, 64),
        compile: bool = False,
        learners: int = 1,
        checkpoint_replay_mb: float = 256.0,
        **common: Any,
    ) -> None:
        args = self.check_args(**own_args(locals()))
        super().__init__(env, args, **common)
        device = self.device
        self.learners = args["learners"]
        # learners > 1: each learner process steps its own env.envs copies
        self.workers = 1 if self.learners > 1 else num_workers_of(args["num_workers"])
        n_envs = self.workers * self.env.envs
        self.seg_len = args["segment_length"]
        self.frames_per_batch = n_envs * self.seg_len
        self.per_update = min(args["segments_per_update"], n_envs)
        self.replay_ratio = args["replay_ratio"]
        # replay_start_frames and buffer_frames count the frames of all learners: with N > 1
        # each learner's own replay starts at, and holds, 1/N of them (as one learner would)
        self.replay_start = math.ceil(args["replay_start_frames"] / self.learners)
        self.max_grad_norm = args["max_grad_norm"]
        self.replay_mb = args["checkpoint_replay_mb"]
        observation_spec, self.action_spec = task_specs(env)
        self.actor, value, advantage, self.norm = build(
            observation_spec,
            self.action_spec,
            hidden=args["hidden"],
            **self.policy,
        )
        for module in (self.actor, value, advantage):  # before the loss, which holds their tensors
            module.to(device)
        self.loss = make_loss(self.actor, value, advantage, **args)
        self.optim = make_optimizer(self.loss, args["lr"])
        self.optimizers = {"optim": self.optim}
        self.step = ACERUpdate(
            self.loss,
            self.optim,
            AverageUpdate(self.loss, eps=args["average_decay"]),
            max_grad_norm=self.max_grad_norm,
            check=self.check_finite,  # names this iteration and the last checkpoint
            compile=args["compile"],
        )
        capacity = max(n_envs, args["buffer_frames"] // (self.seg_len * self.learners))
        self.buffer = ReplayBuffer(
            storage=LazyTensorStorage(capacity, device=device), batch_size=self.per_update
        )
        self.updates = 0
        self._replay_noted = False  # the buffer outgrew checkpoint_replay_mb (said once)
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
        (:class:`ACERUpdate`)."""
        return {f"acer/{k}": v for k, v in self.step(segments).items()}

    def learn_batch(self, batch) -> list[Metrics]:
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
        infos = self.learn_batch(batch)
        self.collector.update_policy_weights_()
        return infos

    def replay_state(self) -> dict | None:
        """The replay buffer's state while it fits ``checkpoint.replay_mb``, else None."""
        limit = self.replay_mb * 2**20
        size = replay_bytes(self.buffer)
        if 0 < size <= limit:
            return self.buffer.state_dict()
        if size > limit > 0 and not self._replay_noted:
            self._replay_noted = True
            print(
                f"beta-rl: the replay buffer ({size / 2**20:.0f} MB) exceeds "
                f"checkpoint.replay_mb={self.replay_mb:g}: checkpoints from now on "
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
        for signum in worker_signals():  # the main process decides the stop
            signal.signal(signum, signal.SIG_IGN)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, worker_signals())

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
            self.step.check = check
            self.buffer = ReplayBuffer(
                storage=LazyTensorStorage(self.buffer.storage.max_size, device=self.device),
                batch_size=self.per_update,
            )
            self.updates, batches = 0, 0
            torch.manual_seed(seed + 7919 * (index + 1))
            if state is not None:
                saved = from_bytes(state)
                if saved["replay"] is not None:
                    self.buffer.load_state_dict(saved["replay"])
                set_rng_state(saved["rng"])
                self.updates, batches = saved["updates"], saved["batches"]
            collector = common.make_collector(
                self.env,
                self.actor,
                workers=1,
                envs_per_worker=self.env.envs,
                frames_per_batch=self.frames_per_batch,
                total_frames=-1,
                seed=seed + 100 * index,
            )
            stream = iter(collector)
            keep = [
                "action",
                *param_keys(self.dist),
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
                    saved = {
                        "replay": self.replay_state(),
                        "rng": rng_state(),
                        "updates": self.updates,
                        "batches": batches,
                    }
                    send(("state", index, to_bytes(saved)))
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
                infos = self.learn_batch(batch)
                batches += 1
                # as bytes of plain tensors, as the states: no tensor (and no file descriptor)
                # crosses the queue, and what arrives loads with weights_only=True
                small = batch.reshape(-1, batch.shape[-1]).select(*keep)
                payload = {"data": small.to_dict(), "batch_size": list(small.batch_size)}
                send(("batch", index, to_bytes(payload), (infos, self.updates - before)))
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
        share_optimizer_state(algo.optim)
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
                payload = from_bytes(message[2])
                yield TensorDict(payload["data"], batch_size=payload["batch_size"])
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
