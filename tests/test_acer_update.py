"""The trainer's ACER update (ACERUpdate): the loss's gradient, clipping apart, the finiteness
check, Adam and the average network's SoftUpdate; the compiled update and its eager fallback."""

from __future__ import annotations

import pytest
import torch

from beta_rl.trainers.acer import METRICS, ACERUpdate, AverageUpdate, make_optimizer
from tests.test_acer import active_loss


def make_update(dist: str = "beta", eps: float = 0.9, max_grad_norm: float = 0.05, **kwargs):
    loss, batch = active_loss(dist)
    optim = make_optimizer(loss, 1e-2)
    update = ACERUpdate(
        loss, optim, AverageUpdate(loss, eps=eps), max_grad_norm=max_grad_norm, **kwargs
    )
    return update, loss, batch


def test_one_update_clips_apart_steps_adam_and_moves_the_average_network():
    update, loss, batch = make_update()
    actor, critic = loss.trained_parameters()
    torch.manual_seed(0)
    out = loss(batch)
    grads = torch.autograd.grad(out["loss_objective"] + out["loss_critic"], actor + critic)
    norms = [torch.linalg.vector_norm(torch.cat([g.reshape(-1) for g in part])).item()
             for part in (grads[: len(actor)], grads[len(actor) :])]  # fmt: skip
    assert min(norms) > 0.05  # both clipped
    target = loss.target_actor_network_params
    trained_keys = [k for k, v in loss.actor_network_params.items(True, True) if v.requires_grad]
    buffer_keys = [k for k in target.keys(True, True) if k not in trained_keys]
    before = {k: target[k].clone() for k in target.keys(True, True)}
    torch.manual_seed(0)
    metrics = update(batch)
    assert list(metrics) == list(METRICS)
    assert metrics["grad_norm_actor"] == pytest.approx(norms[0], rel=1e-9)
    assert metrics["grad_norm_critic"] == pytest.approx(norms[1], rel=1e-9)
    assert metrics["loss_critic"] == pytest.approx(out["loss_critic"].item(), rel=1e-12)
    for part in (actor, critic):  # the gradients Adam stepped on were clipped to the bound
        norm = torch.linalg.vector_norm(torch.cat([p.grad.reshape(-1) for p in part]))
        assert norm.item() == pytest.approx(0.05, rel=1e-5)
    state = update.optimizer.state
    assert all(float(state[p]["step"]) == 1 for p in actor + critic)
    # φ_avg ← α·φ_avg + (1 − α)·φ, with α = eps = 0.9, on the trained tensors only
    for key in trained_keys:
        expected = 0.9 * before[key] + 0.1 * loss.actor_network_params[key].detach()
        torch.testing.assert_close(target[key], expected, rtol=1e-12, atol=1e-12)
        assert not torch.equal(target[key], before[key])
    assert buffer_keys and all(torch.equal(target[k], before[k]) for k in buffer_keys)


def test_a_non_finite_loss_stops_before_the_step():
    calls = []
    update, loss, batch = make_update(check=calls.append)
    batch["next", "reward"][0, 0] = float("nan")
    before = [p.detach().clone() for p in loss.parameters()]
    with pytest.raises(FloatingPointError):
        update(batch)
    assert calls and not torch.isfinite(calls[0]["loss_critic"])
    assert all(torch.equal(a, b) for a, b in zip(before, loss.parameters(), strict=True))


def test_a_compile_that_cannot_work_falls_back_to_the_eager_update():
    # E.g. no C++ compiler for inductor's CPU code: the first call warns and the eager update
    # computes the same step.
    compiled, loss_a, batch = make_update(compile=True)
    eager, loss_b, _ = make_update()
    assert compiled.compiled

    def broken(params, tensors):
        raise RuntimeError("InvalidCxxCompiler: no working C++ compiler found")

    compiled._gradient = broken
    torch.manual_seed(0)
    with pytest.warns(RuntimeWarning, match="algo.compile=true failed .*InvalidCxxCompiler"):
        ours = compiled(batch)
    torch.manual_seed(0)
    assert ours == eager(batch) and not compiled.compiled
    for a, b in zip(loss_a.parameters(), loss_b.parameters(), strict=True):
        assert torch.equal(a, b)


def test_compile_is_ignored_without_closed_forms():
    update, _, _ = make_update("tanh_normal", compile=True)
    assert not update.compiled


@pytest.mark.slow  # the compile: 10-60 s on 2 shared cores
@pytest.mark.parametrize("dist", ["beta", "gaussian"])
def test_the_compiled_update_is_the_eager_update(dist):
    compiled, loss_a, batch = make_update(dist, compile=True)
    eager, loss_b, _ = make_update(dist)
    for step in range(3):
        torch.manual_seed(step)
        ours = compiled(batch)
        torch.manual_seed(step)
        ref = eager(batch)
        assert compiled.compiled
        for key, value in ref.items():
            assert ours[key] == pytest.approx(value, rel=1e-7, abs=1e-10), key
    for (name, a), b in zip(loss_a.state_dict().items(), loss_b.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9, msg=name)
