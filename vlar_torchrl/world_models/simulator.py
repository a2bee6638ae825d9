"""The simulator itself as a world model: the oracle upper bound of every learned one.

Examples:
    >>> import torch
    >>> from vlar_torchrl.envs import make_env
    >>> from vlar_torchrl.world_models import SimulatorWorldModel
    >>> env = make_env("reach", render=False, return_sim_state=True)
    >>> world_model = SimulatorWorldModel(
    ...     lambda: make_env("reach", render=False, return_sim_state=True))
    >>> root = env.reset()
    >>> td = root.select("sim_state").unsqueeze(0).expand(2, 3).clone()  # [B=2, k=3]
    >>> td["action"] = torch.zeros(2, 3, 4)
    >>> out = world_model.step(td)["next"]
    >>> out["observation", "state"].shape, out["success"].shape
    (torch.Size([2, 3, 39]), torch.Size([2, 3, 1]))
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import NonTensor
from torchrl.envs import EnvBase
from torchrl.envs.model_based import ModelBasedEnvBase

from vlar_torchrl.checks import check_device, state_dtype_message

from .initial_states import SampledReset

__all__ = ["SimulatorTransition", "SimulatorWorldModel", "UnpicklableFactoryError"]

_REDUCTIONS = ("sum", "last")


class UnpicklableFactoryError(RuntimeError):
    """The world model's env factory cannot be pickled (a lambda, a local function), so
    the world model, and a reasoner holding it, cannot be sent to a worker process."""


class _NamedUnpicklable:
    """An env factory that ``pickle`` cannot serialise, called as is, whose pickling is
    a :class:`UnpicklableFactoryError` saying what to pass instead. TorchRL's
    multiprocess collectors (``MultiSyncCollector``, ``MultiAsyncCollector``) pickle the
    policy for each worker when they start it; a ``pickle`` error there is no clear
    message (and may leave the collector waiting for a worker that never started), so
    this error is raised, in the main process, before any worker starts."""

    def __init__(self, factory, why: str):
        self.factory, self.why = factory, why

    def __call__(self):
        return self.factory()

    def __deepcopy__(self, memo):  # a deep copy keeps the same function, as for functions
        return self

    def __reduce__(self):
        name = getattr(self.factory, "__qualname__", None) or type(self.factory).__name__
        raise UnpicklableFactoryError(
            f"SimulatorWorldModel's env factory {name} cannot be pickled ({self.why}), so "
            "this world model, and a reasoner holding it, cannot go to a worker process "
            "(a MultiSyncCollector's, a ParallelEnv's): pass a module-level function or "
            'functools.partial(make_env, "push", render=False, return_sim_state=True, ...)'
        )


def _picklable_or_named(factory):
    """``factory``, or :class:`_NamedUnpicklable` around it where ``pickle`` fails on it."""
    import pickle

    try:
        pickle.dumps(factory)
    except (pickle.PicklingError, TypeError, AttributeError) as err:
        return _NamedUnpicklable(factory, str(err).split("\n")[0])
    return factory


class SimulatorTransition(TensorDictModuleBase):
    """Steps a real simulator from exact saved states: eq. (3) with the true dynamics.

    For every row of a batch of any shape it restores ``state_key`` into an env, executes
    the row's action (or chunk of actions, stopping at the first ``done``) and records what
    the env observed. Restoring uses ``env.restore_state(state)`` when the env has it, else
    ``env.reset(TensorDict({state_key: state}))``: the exact-restore contract of the
    benchmark environments.

    Given an env *factory*, it keeps a pool of up to ``pool_size`` envs and sends each row
    to the env that last held the same scene (``env.layout_key(state)``, when the env has
    it): restoring a state into another scene rebuilds the scene (milliseconds, a reset),
    restoring into the same one takes microseconds. A batch of B roots from B episodes then
    uses B envs, each staying on its episode's scene.

    A physics engine steps one state at a time, so this module loops over rows: that loop
    *is* the simulator (MuJoCo on the CPU), and it still runs as one world-model call per
    search depth. Learned world models replace it with one batched network call.

    Rows whose input ``"done"`` is already set are not stepped: their observation is
    returned unchanged, still done, with zero reward.

    Args:
        env: an unbatched environment that restores exact states from ``state_key``, or
            a callable that builds one (enables the pool).
        state_key: the key of the exact state (``"sim_state"``).
        action_key: the key of the action; a chunk has one more dim than the env's action.
        reward_reduction: ``"sum"`` (TorchRL's convention for macro steps) or ``"last"``
            (the reward of the last executed step, for state-based rewards) over a chunk.
        pool_size: most envs kept when ``env`` is a factory.
    """

    def __init__(
        self,
        env: EnvBase | Callable[[], EnvBase],
        *,
        state_key: str = "sim_state",
        action_key: str = "action",
        reward_reduction: str = "sum",
        pool_size: int = 32,
    ):
        super().__init__()
        self._factory = None if isinstance(env, EnvBase) else _picklable_or_named(env)
        if self._factory is not None:
            env = self._factory()
        if pool_size < 1:
            raise ValueError(f"pool_size must be >= 1, got {pool_size}")
        if env.batch_size != torch.Size([]):
            raise ValueError(
                f"SimulatorTransition needs an unbatched env (batch size []), got "
                f"{tuple(env.batch_size)}; pass one instance of the env, not a SerialEnv"
            )
        if state_key not in env.observation_spec.keys(True, True):
            raise ValueError(
                f"the env does not write {state_key!r}, so its states cannot be restored; "
                "build it with return_sim_state=True"
            )
        if reward_reduction not in _REDUCTIONS:
            raise ValueError(
                f"reward_reduction must be one of {_REDUCTIONS}, got {reward_reduction!r}"
            )
        self.env = env
        self.pool_size = pool_size if self._factory is not None else 1
        # layout key -> env, least recently used first
        self._pool: OrderedDict[bytes, EnvBase] = OrderedDict()
        self._spare: list[EnvBase] = [env]
        self.state_key = state_key
        self.action_key = action_key
        self.reward_reduction = reward_reduction
        self._action_shape = tuple(env.action_spec.shape)
        spec = env.observation_spec
        # non-tensor observations (the instruction) are the same before and after a step
        self._tensor_obs_keys = [
            key for key in spec.keys(True, True) if not isinstance(spec[key], NonTensor)
        ]
        self._non_tensor_obs_keys = [
            key for key in spec.keys(True, True) if isinstance(spec[key], NonTensor)
        ]
        self.in_keys = [state_key, action_key]
        self.out_keys = list(self._tensor_obs_keys) + ["reward", "done", "terminated", "truncated"]
        self._row_keys = list(self.out_keys)  # what _step_row returns, in order

    def __getstate__(self):
        """Pickled (for a worker process: TorchRL's multiprocess collectors, a
        ``ParallelEnv``) without its live envs where it has their factory: an unpickled
        simulator env does not restore states to the same next states (measured on
        Meta-World: next states off by up to 0.1), so the copy builds fresh envs from the
        factory, which step exactly as this one's."""
        state = super().__getstate__()
        if self._factory is not None:
            modules = state["_modules"]
            state["_modules"] = type(modules)((k, v) for k, v in modules.items() if k != "env")
            state["_pool"], state["_spare"] = OrderedDict(), []
        return state

    def __setstate__(self, state):
        super().__setstate__(state)
        if self._factory is not None and "env" not in self._modules:
            self.env = self._factory()
            self._spare = [self.env]

    def env_for(self, state: torch.Tensor) -> EnvBase:
        """The env of the pool to restore ``state`` into (see the class docstring)."""
        layout_key = getattr(self.env, "layout_key", None)
        if layout_key is None or self.pool_size == 1:
            return self.env
        key = layout_key(state)
        env = self._pool.get(key)
        if env is not None:
            self._pool.move_to_end(key)
            return env
        if self._spare:
            env = self._spare.pop()
        elif len(self._pool) < self.pool_size:
            env = self._factory()
        else:
            _, env = self._pool.popitem(last=False)
        self._pool[key] = env
        return env

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key)
        batch = tensordict.batch_size
        a_nd = len(self._action_shape)
        tail = tuple(action.shape[len(batch) :])
        single = tail == self._action_shape
        chunk = len(tail) == a_nd + 1 and tail[1:] == self._action_shape
        if not (single or chunk):
            shape = ", ".join(map(str, self._action_shape))
            raise ValueError(
                f"{self.action_key!r} must have shape [*batch, {shape}] or a chunk "
                f"[*batch, H, {shape}], got {tuple(action.shape)} for batch {tuple(batch)}"
            )
        states = self._exact_states(tensordict.get(self.state_key))
        actions = action.reshape(states.shape[0], -1, *self._action_shape)
        was_done = tensordict.get("done", None)
        was_done = (
            torch.zeros(states.shape[0], dtype=torch.bool)
            if was_done is None
            else was_done.reshape(states.shape[0], -1).any(-1).cpu()
        )
        # one list of tensors per row (in the order of self._row_keys), stacked per key
        rows = [
            self._step_row(states[row], actions[row], done)
            for row, done in enumerate(was_done.tolist())
        ]
        out = TensorDict(
            {
                key: torch.stack(column).reshape(*batch, *column[0].shape)
                for key, column in zip(self._row_keys, zip(*rows))
            },
            batch_size=batch,
            device=torch.device("cpu"),
        )
        for key in self._non_tensor_obs_keys:
            value = tensordict.get(key, None)
            if value is not None:
                out.set(key, value)
        tensordict.update(out)
        return tensordict

    def _exact_states(self, states: torch.Tensor) -> torch.Tensor:
        """``states`` as rows ``[n, D]``, refusing another dtype than the env's (a
        ``DoubleToFloat`` on the env makes the float64 ``sim_state`` float32: no longer
        exact, and a crash deep in the search)."""
        want = self.env.observation_spec[self.state_key].dtype
        if want is not None and states.dtype != want:
            raise ValueError(
                state_dtype_message(
                    self.state_key, states.dtype, want, "SimulatorWorldModel", "the input"
                )
            )
        return states.reshape(-1, states.shape[-1])

    def observe(self, state: torch.Tensor) -> TensorDict:
        """Restore ``state`` into an env of the pool and return its observation there."""
        env = self.env_for(state)
        return env.reset(TensorDict({self.state_key: state}, batch_size=[], device=env.device))

    def _step_row(self, state: torch.Tensor, actions: torch.Tensor, done: bool) -> list:
        """Step one row: its tensors in the order of ``self._row_keys`` (the observation,
        then ``reward`` and the done flags)."""
        reward = _ZERO
        flags = (_FALSE, _FALSE, _FALSE)  # done, terminated, truncated
        if done:
            obs = self.observe(state)
            flags = (_TRUE, _TRUE, _FALSE)
        else:
            env = self.env_for(state)
            if hasattr(env, "restore_state"):  # skips computing an observation
                env.restore_state(state)
                obs = None
            else:
                obs = env.reset(
                    TensorDict({self.state_key: state}, batch_size=[], device=env.device)
                )
            for action in actions:
                # EnvBase._step: the env's own transition, without step()'s per-call
                # wrapping (key checks, the "next" sub-TensorDict), which cost as much as
                # the physics here; the done flags are checked below
                action = action.to(env.device)
                if obs is None:
                    obs = TensorDict({"action": action}, batch_size=[], device=env.device)
                obs = env._step(obs.set("action", action))
                step_reward = obs.get("reward").reshape(1).float().cpu()
                reward = reward + step_reward if self.reward_reduction == "sum" else step_reward
                if bool(obs.get("done").any()):
                    flags = tuple(obs.get(key).reshape(1).cpu() for key in _FLAGS)
                    break
        return [obs.get(key).cpu() for key in self._tensor_obs_keys] + [reward, *flags]


# a row's reward before its first step and its done flags: constants, since every row's
# tensors are copied when the rows are stacked
_ZERO = torch.zeros(1, dtype=torch.float32)
_FALSE = torch.zeros(1, dtype=torch.bool)
_TRUE = torch.ones(1, dtype=torch.bool)
_FLAGS = ("done", "terminated", "truncated")


class SimulatorWorldModel(SampledReset, ModelBasedEnvBase):
    """A TorchRL ``ModelBasedEnvBase`` whose dynamics are the real simulator.

    Given ``[B, k]`` candidate actions (or ``[B, k, H, A]`` chunks) from ``[B, k]`` exact
    states under ``"sim_state"``, ``step`` returns the ``[B, k]`` next observations (every
    observation key of ``env``, images included when ``env`` renders them), ``"reward"``,
    ``"success"`` and the done flags. ``reset(td)`` restores the states of ``td`` and
    returns their observations; ``reset()`` without states starts new episodes of the env
    (its own reset: ``"episode_seed"`` in ``td`` picks their layouts, else the env's
    generator, which ``set_seed`` seeds) or draws them from ``initial_states``, so that
    ``check_env_specs`` and ``rollout`` work as on any TorchRL env. Its batch size is
    ``()``, so it accepts any leading shape, which is what TorchRL's planners
    (``CEMPlanner``, ``MPPIPlanner``) and the MCTS planner of :mod:`vlar_torchrl.search`
    pass it.

    It is the planner's test bed and the upper bound of learned world models: its
    predictions are exact.

    Args:
        env: one unbatched env of the task, built with exact states (``return_sim_state``),
            or a callable that builds one, which lets the model keep a pool of envs, one
            per scene (see :class:`SimulatorTransition`). Build it with
            ``terminate_on_success=True`` so a success ends a branch.
        chunk_size: if set, actions are chunks of this many env actions: the action spec
            becomes ``[chunk_size, *env_action_shape]`` and ``step`` executes the chunk.
        reward_reduction: see :class:`SimulatorTransition`.
        pool_size: most envs kept when ``env`` is a factory.
        device: device of the outputs.
        initial_states: where ``reset()`` without states draws them from: a TensorDict
            ``[N]`` of ``"sim_state"`` (or an
            :class:`~vlar_torchrl.world_models.initial_states.InitialStates`); ``None``:
            the env's own reset.
    """

    def __init__(
        self,
        env: EnvBase | Callable[[], EnvBase],
        *,
        chunk_size: int | None = None,
        reward_reduction: str = "sum",
        state_key: str = "sim_state",
        pool_size: int = 32,
        device: torch.device | str = "cpu",
        initial_states=None,
    ):
        device = check_device(device, "SimulatorWorldModel")
        transition = SimulatorTransition(
            env, state_key=state_key, reward_reduction=reward_reduction, pool_size=pool_size
        )
        super().__init__(transition, device=device, batch_size=torch.Size([]))
        self.set_specs_from_env(transition.env)
        if chunk_size is not None:
            if chunk_size < 1:
                raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
            single = transition.env.action_spec
            self.action_spec = single.expand(chunk_size, *single.shape).clone().to(self.device)
        self.chunk_size = chunk_size
        self.state_key = state_key
        self.set_initial_states(initial_states)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        transition: SimulatorTransition = self.world_model
        given = tensordict is not None and self.state_key in tensordict.keys()
        if not given and self.initial_states is None:
            tensordict = self._new_episodes(tensordict)
        tensordict = self._roots(
            tensordict, self.state_key, f"the states to start from under {self.state_key!r}"
        )
        states = transition._exact_states(tensordict.get(self.state_key))
        batch = tensordict.batch_size
        rows = [transition.observe(s).select(*transition._tensor_obs_keys) for s in states]
        out = torch.stack(rows).reshape(batch).to(self.device)
        for key in transition._non_tensor_obs_keys:
            if key in tensordict.keys(True):
                out.set(key, tensordict.get(key))
            elif not given:  # drawn roots: the task's instruction (the same in every state)
                out.set(key, self.observation_spec[key].zero(batch))
        out.update(self.full_done_spec.zero(batch))
        return out

    def _new_episodes(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        """The first states of new episodes of the env, one per row of ``tensordict``
        (the model's batch size for None), of the layouts its ``"episode_seed"`` names."""
        env = self.world_model.env
        batch = self.batch_size if tensordict is None else tensordict.batch_size
        seeds = None
        if tensordict is not None and "episode_seed" in tensordict.keys():
            seeds = tensordict.get("episode_seed").reshape(-1, 1)
        rows = []
        for row in range(math.prod(batch)):
            given = TensorDict({}, batch_size=[], device=env.device)
            if seeds is not None:
                given.set("episode_seed", seeds[row].to(env.device))
            rows.append(env.reset(given).get(self.state_key))
        states = torch.stack(rows).reshape(*batch, -1)
        if tensordict is None:
            return TensorDict({self.state_key: states}, batch_size=batch)
        return tensordict.clone(recurse=False).set(self.state_key, states)

    def _set_seed(self, seed: int | None) -> None:
        super()._set_seed(seed)  # the initial states' generator, when given
        self.world_model.env.set_seed(seed)
