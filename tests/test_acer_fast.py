"""ACERFastUpdate against the reference: ACERLoss.forward + backward, and the trainer's update
(Adam, clipping apart, SoftUpdate, sync_average_buffers) on fixed batches (issue 19, item 1)."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn
from torchrl.objectives import SoftUpdate

from beta_rl.objectives.acer_fast import METRICS, ACERFastUpdate
from tests.test_acer import segments, tiny_loss

DISTS = ["beta", "gaussian", "tanh_normal", "truncated_normal"]
RTOL = 1e-5


def moved_loss(dist: str, seed: int, **kwargs):
    """A tiny ACER loss whose policy has moved away from the one that acted (ρ ≠ 1, the
    average network apart from the policy, observation statistics not the identity)."""
    loss, actor = tiny_loss(dist, seed=seed, **kwargs)
    batch = segments(actor, batch=3, steps=7, seed=seed + 1, obs_loc=0.5, obs_scale=2.0)
    torch.manual_seed(seed + 2)
    with torch.no_grad():
        for p in loss.actor_network_params.values(True, True):
            if p.requires_grad:
                p.add_(0.2 * torch.randn_like(p))
        norm = loss.actor_network.module[0].module[0][0]
        norm.update(batch["observation"])
        loss.sync_average_buffers()
    return loss, batch


def trained(loss) -> list[torch.Tensor]:
    return [p for p in loss.parameters() if p.requires_grad]


def relative_errors(ours, ref) -> list[float]:
    """max |a − b| / max |b| per tensor. A gradient that is 0 in exact arithmetic (the output
    bias of A, which the SDN's baseline cancels: the reference gives rounding noise of 1e-8
    there) has no relative error: it counts as 0 when it is below 1e-6 of the largest gradient
    in both paths, else as 1 (a failure)."""
    scale = max(b.abs().max().item() for b in ref)
    errors = []
    for a, b in zip(ours, ref, strict=True):
        size = b.abs().max().item()
        if size < 1e-5 * scale:
            errors.append(0.0 if max(size, a.abs().max().item()) < 1e-6 * scale else 1.0)
        else:
            errors.append(((a - b).abs().max() / size).item())
    return errors


def reference_update(loss, optim, average, max_grad_norm: float) -> dict[str, float]:
    """The trainer's ``update`` (beta_rl/trainers/acer.py), line for line."""
    actor_params = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    critic_params = [
        p
        for params in (loss.value_network_params, loss.advantage_network_params)
        for p in params.values(True, True)
        if p.requires_grad
    ]

    def update(batch):
        out = loss(batch)
        optim.zero_grad(set_to_none=True)
        (out["loss_objective"] + out["loss_critic"]).backward()
        actor_norm = nn.utils.clip_grad_norm_(actor_params, max_grad_norm)
        critic_norm = nn.utils.clip_grad_norm_(critic_params, max_grad_norm)
        optim.step()
        average.step()
        loss.sync_average_buffers()
        logged = [k for k in loss.out_keys if k != "loss_objective"]
        return {
            **{k: out[k].item() for k in logged},
            "grad_norm_actor": actor_norm.item(),
            "grad_norm_critic": critic_norm.item(),
        }

    return update


def make_optim(loss):
    actor = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    critic = [
        p
        for params in (loss.value_network_params, loss.advantage_network_params)
        for p in params.values(True, True)
        if p.requires_grad
    ]
    return torch.optim.Adam(actor + critic, lr=1e-2)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("dist", DISTS)
def test_losses_and_gradients_match_the_reference(dist, seed):
    loss, batch = moved_loss(dist, seed)
    fast = ACERFastUpdate(loss, make_optim(loss))
    assert fast.fused
    assert (fast.kernel is not None) == (dist in ("beta", "gaussian"))
    params = trained(loss)
    torch.manual_seed(100 + seed)
    ref = loss(batch)
    ref_grads = torch.autograd.grad(ref["loss_objective"] + ref["loss_critic"], params)
    torch.manual_seed(100 + seed)
    ours = fast.losses(batch)
    our_grads = torch.autograd.grad(ours["loss_objective"] + ours["loss_critic"], params)
    for key in loss.out_keys:
        torch.testing.assert_close(ours[key], ref[key], rtol=RTOL, atol=1e-7, msg=key)
    assert abs(ref["rho"].item() - 1.0) > 1e-3  # the ratios are exercised
    assert max(relative_errors(our_grads, ref_grads)) < RTOL
    assert all(g.abs().sum() > 0 for g in our_grads[:4])  # the actor learns


@pytest.mark.parametrize("dist", ["beta", "gaussian"])
def test_kernels_match_the_autograd_path(dist):
    # The closed-form ∇φ of log π, H and KL against the distribution objects + autograd.grad.
    loss, batch = (
        moved_loss(dist, 3, sigma="softplus") if dist == "gaussian" else moved_loss(dist, 3)
    )
    kernel = ACERFastUpdate(loss, make_optim(loss))
    generic = ACERFastUpdate(loss, make_optim(loss), use_kernels=False)
    assert kernel.kernel is not None and generic.kernel is None
    params = trained(loss)
    results = []
    for fast in (kernel, generic):
        torch.manual_seed(7)
        out = fast.losses(batch)
        grads = torch.autograd.grad(out["loss_objective"] + out["loss_critic"], params)
        results.append((out, grads))
    (a, ga), (b, gb) = results
    for key in loss.out_keys:
        torch.testing.assert_close(a[key], b[key], rtol=RTOL, atol=1e-7, msg=key)
    assert max(relative_errors(ga, gb)) < RTOL


@pytest.mark.parametrize("dist", DISTS)
def test_updates_give_the_reference_parameters(dist):
    check_updates(dist, compile=False)


@pytest.mark.slow
@pytest.mark.parametrize("dist", ["beta", "gaussian"])
def test_compiled_updates_give_the_reference_parameters(dist):
    # compile=True: the loss, its gradient (torch.func.grad) and the clipping as one compiled
    # graph (20–70 s to compile on 2 shared cores); the same draws (eager's RNG).
    check_updates(dist, compile=True)


@pytest.mark.slow
@pytest.mark.parametrize("dist", ["beta", "gaussian"])
def test_the_compiled_losses_and_gradient_match_the_reference(dist):
    # The compiled graph's own outputs (no clipping at this bound): the losses and every
    # parameter's gradient against ACERLoss.forward + backward, over two seeds' draws.
    loss, batch = moved_loss(dist, 9)
    fast = ACERFastUpdate(loss, make_optim(loss), max_grad_norm=1e9, compile=True)
    assert fast.compiled
    params = trained(loss)
    for seed in (0, 1):
        torch.manual_seed(seed)
        ref = loss(batch)
        ref_grads = torch.autograd.grad(ref["loss_objective"] + ref["loss_critic"], params)
        torch.manual_seed(seed)
        flat, actor_norm, critic_norm, ours = fast._step(fast._tensors(batch))
        for key in loss.out_keys:
            torch.testing.assert_close(ours[key], ref[key], rtol=RTOL, atol=1e-7, msg=key)
        sizes = [p.numel() for p in params]
        our_grads = [g.view_as(p) for g, p in zip(flat.split(sizes), params, strict=True)]
        assert max(relative_errors(our_grads, ref_grads)) < RTOL
        na = len(fast.actor_params)
        norms = [torch.linalg.vector_norm(torch.cat([g.reshape(-1) for g in part]))
                 for part in (ref_grads[:na], ref_grads[na:])]  # fmt: skip
        torch.testing.assert_close(torch.stack([actor_norm, critic_norm]), torch.stack(norms))


def check_updates(dist: str, compile: bool) -> None:
    """Three updates of the fast path give the reference's diagnostics, parameters, average
    network and Adam state."""
    loss_ref, batch = moved_loss(dist, 4)
    loss_fast, _ = moved_loss(dist, 4)  # the same networks, built again from the same seeds
    optim_ref, optim_fast = make_optim(loss_ref), make_optim(loss_fast)
    update = reference_update(loss_ref, optim_ref, SoftUpdate(loss_ref, eps=0.9), 0.5)
    SoftUpdate(loss_fast, eps=0.9)  # as the trainer builds it: init_ copies nothing new here
    fast = ACERFastUpdate(
        loss_fast, optim_fast, average_decay=0.9, max_grad_norm=0.5, compile=compile
    )
    assert fast.compiled == compile
    for step in range(3):  # the clipping bound is small enough to be active
        torch.manual_seed(step)
        ref = update(batch)
        torch.manual_seed(step)
        ours = fast(batch)
        assert list(ours) == list(METRICS) and set(ours) == set(ref)
        for key, value in ref.items():
            assert ours[key] == pytest.approx(value, rel=1e-4, abs=1e-6), key
    assert ref["grad_norm_actor"] > 0.5 or ref["grad_norm_critic"] > 0.5
    # A's output bias has a gradient of 0 in exact arithmetic (the SDN's baseline cancels it
    # from every output): Adam scales each path's rounding noise there (1e-8) up to steps of
    # about lr, in random directions, so that parameter is left out; it changes no output.
    scale = max(p.grad.abs().max().item() for p in trained(loss_ref))
    null = {
        n
        for n, p in loss_ref.named_parameters()
        if p.requires_grad and p.grad.abs().max() < 1e-6 * scale
    }
    assert null == {"advantage_network_params.module.net.2.bias"}
    ref_state = loss_ref.state_dict()
    for key, value in loss_fast.state_dict().items():  # parameters, average network, buffers
        if key not in null:
            torch.testing.assert_close(value, ref_state[key], rtol=RTOL, atol=1e-6, msg=key)
    # The optimizer's state is Adam's (a checkpoint of it resumes either path).
    named = [(n, p) for n, p in loss_ref.named_parameters() if p.requires_grad]
    for (name, p_ref), p_fast in zip(named, trained(loss_fast), strict=True):
        s_ref, s_fast = optim_ref.state[p_ref], optim_fast.state[p_fast]
        if name in null:
            continue
        assert float(s_fast["step"]) == float(s_ref["step"]) == 3
        torch.testing.assert_close(s_fast["exp_avg"], s_ref["exp_avg"], rtol=1e-4, atol=1e-7)
        torch.testing.assert_close(s_fast["exp_avg_sq"], s_ref["exp_avg_sq"], rtol=1e-4, atol=1e-9)


def test_optimizer_state_loaded_from_a_checkpoint_is_used():
    loss, batch = moved_loss("beta", 5)
    optim = make_optim(loss)
    fast = ACERFastUpdate(loss, optim)
    fast(batch)
    saved = copy.deepcopy(optim.state_dict())
    fast(batch)
    optim.load_state_dict(saved)  # new state tensors: the fast path must adopt them
    p0 = trained(loss)[0]
    assert float(optim.state[p0]["step"]) == 1
    fast(batch)
    assert float(optim.state[p0]["step"]) == 2
    assert optim.state[p0]["exp_avg"] is fast._m_views[0]


@pytest.mark.parametrize(
    "compile", [False, pytest.param(True, marks=pytest.mark.slow)], ids=["eager", "compiled"]
)
def test_a_non_finite_loss_stops_before_the_step(compile):
    loss, batch = moved_loss("beta", 6)
    calls = []
    fast = ACERFastUpdate(loss, make_optim(loss), check=calls.append, compile=compile)
    assert fast.compiled == compile
    batch["next", "reward"][0, 0] = float("nan")
    before = [p.clone() for p in trained(loss)]
    with pytest.raises(FloatingPointError):
        fast(batch)
    assert calls and not torch.isfinite(calls[0]["loss_critic"])
    assert all(torch.equal(a, b) for a, b in zip(before, trained(loss), strict=True))


def test_a_compile_that_cannot_work_falls_back_to_the_eager_update():
    # E.g. no C++ compiler for inductor's CPU code: the first call warns and the eager fast
    # path computes the same update.
    loss_a, batch = moved_loss("beta", 10)
    loss_b, _ = moved_loss("beta", 10)
    compiled = ACERFastUpdate(loss_a, make_optim(loss_a), compile=True)
    eager = ACERFastUpdate(loss_b, make_optim(loss_b))
    assert compiled.compiled

    def broken(tensors):
        raise RuntimeError("InvalidCxxCompiler: no working C++ compiler found")

    compiled._step = broken
    torch.manual_seed(0)
    with pytest.warns(RuntimeWarning, match="algo.compile=true failed .*InvalidCxxCompiler"):
        ours = compiled(batch)
    torch.manual_seed(0)
    assert ours == eager(batch) and not compiled.compiled


def test_an_unknown_network_layout_falls_back_to_the_reference():
    loss, _ = moved_loss("beta", 7)
    loss.set_keys(advantage="adv")  # the advantage network no longer writes what the loss reads
    assert not ACERFastUpdate(loss, make_optim(loss)).fused
    # The fallback runs loss(batch) and optimizer.step() and still gives the reference update.
    loss_ref, batch = moved_loss("gaussian", 8)
    loss_fast, _ = moved_loss("gaussian", 8)
    optim_ref, optim_fast = make_optim(loss_ref), make_optim(loss_fast)
    update = reference_update(loss_ref, optim_ref, SoftUpdate(loss_ref, eps=0.9), 40.0)
    SoftUpdate(loss_fast, eps=0.9)
    fast = ACERFastUpdate(loss_fast, optim_fast, average_decay=0.9, fast_adam=False)
    fast.fused = False
    torch.manual_seed(0)
    ref = update(batch)
    torch.manual_seed(0)
    ours = fast(batch)
    for key, value in ref.items():
        assert ours[key] == pytest.approx(value, rel=1e-5, abs=1e-7), key
    ref_state = loss_ref.state_dict()
    for key, value in loss_fast.state_dict().items():
        torch.testing.assert_close(value, ref_state[key], rtol=RTOL, atol=1e-7, msg=key)


@pytest.mark.parametrize("dist", ["beta", "gaussian"])
def test_image_observations_match_the_reference(dist):
    # The ATV layout: a vector and a local map, each network with its own conv encoder, built
    # by the trainer's factories (V(s_{t+1}) then runs in a call of its own).
    from tensordict import TensorDict

    from beta_rl.envs import make_env
    from beta_rl.trainers.acer import build, make_loss
    from tests.conftest import compose_config

    cfg = compose_config("algo=acer", "env=atv", f"dist={dist}")
    probe = make_env(cfg.env, num_envs=1, seed=0)
    torch.manual_seed(0)
    actor, value, advantage, norm = build(cfg, probe.observation_spec, probe.action_spec_unbatched)
    probe.close()
    loss = make_loss(cfg, actor, value, advantage)
    g = torch.Generator().manual_seed(1)
    shape = (2, 5)

    def observation():
        return {
            "observation": torch.randn(*shape, 6, generator=g),
            "local_map": torch.rand(*shape, 1, 20, 20, generator=g) * 2 - 1,
        }

    with torch.no_grad():
        batch = actor(TensorDict(observation(), shape))
        norm.update(batch["observation"] * 3 + 1)
        loss.sync_average_buffers()
    ends = torch.rand(*shape, 1, generator=g)
    batch["next"] = TensorDict(
        {
            **observation(),
            "reward": torch.randn(*shape, 1, generator=g),
            "terminated": ends < 0.2,
            "done": ends < 0.4,
        },
        shape,
    )
    fast = ACERFastUpdate(loss, make_optim(loss))
    assert fast.fused and fast._split_value
    params = trained(loss)
    torch.manual_seed(3)
    ref = loss(batch)
    ref_grads = torch.autograd.grad(ref["loss_objective"] + ref["loss_critic"], params)
    torch.manual_seed(3)
    ours = fast.losses(batch)
    our_grads = torch.autograd.grad(ours["loss_objective"] + ours["loss_critic"], params)
    for key in loss.out_keys:
        torch.testing.assert_close(ours[key], ref[key], rtol=RTOL, atol=1e-7, msg=key)
    # Every tensor of the actor and V to 1e-5. A's are reached only through
    # A(s, a) − (1/n)·Σᵢ A(s, uᵢ): the gradients of its conv encoder are differences of nearly
    # equal terms, 1e-4 of its largest gradient, and the two paths round them apart (up to 1e-4
    # relative there, 1e-8 of the largest gradient); A is compared as a whole, norm-wise.
    names = [n for n, p in loss.named_parameters() if p.requires_grad]
    errors = relative_errors(our_grads, ref_grads)
    for name, error in zip(names, errors, strict=True):
        if not name.startswith("advantage"):
            assert error < RTOL, name
    pairs = [
        (a, b)
        for n, a, b in zip(names, our_grads, ref_grads, strict=True)
        if n.startswith("advantage")
    ]
    ours_a = torch.cat([a.reshape(-1) for a, _ in pairs])
    ref_a = torch.cat([b.reshape(-1) for _, b in pairs])
    assert ((ours_a - ref_a).norm() / ref_a.norm()).item() < RTOL
    assert ((ours_a - ref_a).abs().max() / ref_a.abs().max()).item() < RTOL
