"""beta-rl: the Beta policy for bounded continuous control, as a first-class TorchRL policy.

Chou, Maturana & Scherer, "Improving Stochastic Policy Gradients in Continuous Control with Deep
Reinforcement Learning using the Beta Distribution" (ICML 2017); Chou, "The Beta Policy for
Continuous Control Reinforcement Learning" (CMU thesis, 2017).

Importing the package imports only the standard library: ``ScaledBeta``, ``PPO``, ``make_env``
and the rest load their modules (torch, TorchRL, gymnasium) on first use; ``beta_rl/OffRoad-v0`` is registered
with gymnasium, and the ``${loguniform:...}`` resolver with OmegaConf, when those are imported
(at once if they already are), and the task's code is loaded when ``gymnasium.make`` builds it.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import os
import sys
from collections.abc import Callable, Iterator
from types import ModuleType
from typing import Any

from beta_rl.errors import ConfigError

__all__ = [
    "ACER",
    "PPO",
    "TRPO",
    "ActorCritic",
    "BoundedNormal",
    "ConfigError",
    "EnvFactory",
    "ScaledBeta",
    "__version__",
    "make_actor",
    "make_env",
]
__version__ = "0.1.0"

_LAZY = {
    "ACER": "beta_rl.trainers.acer",
    "ActorCritic": "beta_rl.trainers.actor_critic",
    "BoundedNormal": "beta_rl.distributions",
    "EnvFactory": "beta_rl.envs",
    "PPO": "beta_rl.trainers.ppo",
    "ScaledBeta": "beta_rl.distributions",
    "TRPO": "beta_rl.trainers.trpo",
    "make_actor": "beta_rl.policies",
    "make_env": "beta_rl.envs",
}


def __getattr__(name: str) -> Any:
    """The public objects (:data:`__all__`), each imported on first access (PEP 562): importing
    the package stays free of torch, gymnasium and the rest."""
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'beta_rl' has no attribute {name!r}")


class _ImportHooks:
    """Runs the module's code, the first time it is imported, inside ``around()`` contexts and
    calls ``callback(module)`` right after it: a meta path finder (``importlib.abc.MetaPathFinder``'s
    protocol; that module itself is not imported, it costs more than the rest of start-up here)
    that locates the module as the others would and wraps its loader's ``exec_module`` (the
    loader itself, and so the module's ``__spec__`` and resources, stay the standard ones). A
    spec looked up but never loaded (``importlib.util.find_spec``) leaves the hooks in place."""

    def __init__(self) -> None:
        self.hooks: dict[str, list[Callable[[ModuleType], None]]] = {}
        self.around: dict[str, list[Callable[[], contextlib.AbstractContextManager]]] = {}
        self._finding: set[str] = set()

    def find_spec(self, fullname: str, path=None, target=None):
        if fullname not in self.hooks and fullname not in self.around:
            return None
        if fullname in self._finding:
            return None
        self._finding.add(fullname)
        try:
            spec = importlib.util.find_spec(fullname)  # as the other finders see it
        finally:
            self._finding.discard(fullname)
        loader = getattr(spec, "loader", None)
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        exec_module = loader.exec_module

        def exec_with_hooks(module: ModuleType) -> None:
            vars(loader).pop("exec_module", None)  # the loader's own again
            with contextlib.ExitStack() as stack:
                for around in self.around.pop(fullname, []):
                    stack.enter_context(around())
                exec_module(module)
            for callback in self.hooks.pop(fullname, []):
                callback(module)

        loader.exec_module = exec_with_hooks
        return spec


_HOOKS = _ImportHooks()


def _install_hooks() -> None:
    if _HOOKS not in sys.meta_path:
        sys.meta_path.insert(0, _HOOKS)


def when_imported(name: str, callback: Callable[[ModuleType], None]) -> None:
    """Call ``callback(module)`` once module ``name`` is imported: now if it already is."""
    module = sys.modules.get(name)
    if module is not None:
        callback(module)
        return
    _HOOKS.hooks.setdefault(name, []).append(callback)
    _install_hooks()


def while_importing(name: str, around: Callable[[], contextlib.AbstractContextManager]) -> None:
    """Run module ``name``'s code inside the context ``around()`` the first time it is imported;
    nothing if it already is."""
    if name not in sys.modules:
        _HOOKS.around.setdefault(name, []).append(around)
        _install_hooks()


def _register_offroad(gym: ModuleType) -> None:
    """``gymnasium.make("beta_rl/OffRoad-v0")``: its code (:mod:`beta_rl.envs.offroad`) is
    imported by gymnasium when it builds the environment."""
    if "beta_rl/OffRoad-v0" not in gym.registry:
        gym.register(
            "beta_rl/OffRoad-v0",
            entry_point="beta_rl.envs.offroad:OffRoadGymEnv",
            max_episode_steps=100,
        )


when_imported("gymnasium", _register_offroad)


@contextlib.contextmanager
def _glfw_library() -> Iterator[None]:
    """Name glfw's own bundled library in ``PYGLFW_LIBRARY`` while glfw is imported (a user's
    own value, or ``MUJOCO_GL=glfw``, wins). MuJoCo and gymnasium's MuJoCo envs import glfw
    even when rendering through EGL, and glfw, to pick a library, starts ``python -c`` once per
    candidate to read its version: a Python start-up for every process that imports it (the
    learner, each collector worker), and a child that a Ctrl-C during start-up interrupts with
    a traceback. Set only if that library loads; the variable reaches the workers too."""
    if os.environ.get("MUJOCO_GL", "").lower() != "glfw" and not os.environ.get("PYGLFW_LIBRARY"):
        import ctypes

        for entry in sys.path:
            library = os.path.join(entry or ".", "glfw", "x11", "libglfw.so")
            if os.path.isfile(library):
                try:
                    ctypes.CDLL(library)
                except OSError:
                    continue
                os.environ["PYGLFW_LIBRARY"] = library
                break
    yield


while_importing("glfw", _glfw_library)


def _loguniform(low: float, high: float, seed: int) -> float:
    """``${loguniform:LOW,HIGH,SEED}``: a log-uniform draw in [LOW, HIGH], the same for the same
    seed (the experiment presets draw each job's learning rate this way)."""
    import math
    import random

    if not 0 < float(low) < float(high):
        raise ValueError(f"loguniform:{low},{high}: need 0 < low < high")
    u = random.Random(f"loguniform-{int(seed)}").random()
    return math.exp(math.log(float(low)) + u * (math.log(float(high)) - math.log(float(low))))


def _register_resolvers(omegaconf: ModuleType) -> None:
    if not omegaconf.OmegaConf.has_resolver("loguniform"):
        omegaconf.OmegaConf.register_new_resolver("loguniform", _loguniform)


when_imported("omegaconf", _register_resolvers)
