"""A learned state world model: an ensemble of MLPs predicting the next state and success.

Each member maps ``[state, action]`` (the action flattened, or a chunk of H actions) to a
normalised state *delta* and a success logit; the prediction is the members' mean and
their disagreement is kept as ``("observation", "state_std")`` (a measure of how far the
query is from the training data). Members are evaluated together as batched matrix
products over an ensemble dim, never one by one.

With ``tasks`` (the instructions it was trained on), the model is conditioned on the
task: a one-hot of the step's ``"language_instruction"`` joins its input. Meta-World's
reach, push and pick-place share one arena and one state layout, and whether a state is a
success depends on the task (the hand at the goal, or the puck), which the state alone
does not say.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from vlar_torchrl.world_models import StateEnsembleConfig, StateEnsembleWorldModel
    >>> model = StateEnsembleWorldModel(StateEnsembleConfig(state_dim=39, action_dim=4))
    >>> td = TensorDict({("observation", "state"): torch.zeros(2, 8, 39),
    ...                  "action": torch.zeros(2, 8, 4)}, batch_size=[2, 8])
    >>> out = model.step(td)["next"]
    >>> out["observation", "state"].shape, out["success"].shape
    (torch.Size([2, 8, 39]), torch.Size([2, 8, 1]))
"""

from __future__ import annotations

import math

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from vlar_torchrl.checks import check_device
from vlar_torchrl.pretrained import PretrainedMixin

from .initial_states import SampledReset
from .state_ensemble_config import StateEnsembleConfig

__all__ = ["StateEnsemble", "StateEnsembleConfig", "StateEnsembleWorldModel"]

STATE = ("observation", "state")
STATE_STD = ("observation", "state_std")
#: the predicted success probability ``[..., 1]``
SUCCESS_PROBABILITY = "success_probability"
#: the key of the instruction a task-conditioned model reads (the envs' and the LeRobot
#: policies' key for the task string)
INSTRUCTION = "language_instruction"


class _EnsembleLinear(nn.Module):
    """``E`` independent linear layers applied to ``[E, N, in]`` at once."""

    def __init__(self, members: int, fan_in: int, fan_out: int):
        super().__init__()
        bound = 1.0 / math.sqrt(fan_in)
        self.weight = nn.Parameter(torch.empty(members, fan_in, fan_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, fan_out).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class StateEnsemble(nn.Module):
    """The ensemble's networks and the data normalisation (buffers set by the trainer)."""

    def __init__(self, config: StateEnsembleConfig):
        super().__init__()
        config.validate()
        self.config = config
        #: instruction -> index in ``config.tasks`` (built once: every step looks it up)
        self._task_ids = {t: i for i, t in enumerate(config.tasks or ())}
        e, width = config.members, config.hidden
        dims = [config.input_dim] + [width] * config.layers
        self.hidden = nn.ModuleList(_EnsembleLinear(e, a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.out = _EnsembleLinear(e, dims[-1], config.state_dim + 1)  # the delta, the logit
        self.register_buffer("input_mean", torch.zeros(config.input_dim))
        self.register_buffer("input_std", torch.ones(config.input_dim))
        self.register_buffer("delta_mean", torch.zeros(config.state_dim))
        self.register_buffer("delta_std", torch.ones(config.state_dim))

    def member_outputs(self, inputs: torch.Tensor) -> tuple:
        """Normalised delta ``[E, N, S]`` and success logit ``[E, N]`` of every member, for
        raw ``[state, flat action]`` inputs ``[N, in]`` (the same for all members) or
        ``[E, N, in]`` (one batch per member, as in bootstrapped training)."""
        e = self.config.members
        x = (inputs - self.input_mean) / self.input_std
        x = x.expand(e, *x.shape[-2:])
        for layer in self.hidden:
            x = nn.functional.silu(layer(x))
        out = self.out(x)
        return out[..., :-1], out[..., -1]

    def task_index(self, instructions) -> torch.LongTensor:
        """The index in ``config.tasks`` of each of ``instructions`` (a list of strings,
        or a tensordict ``NonTensorData`` / ``NonTensorStack``), as ``[N]``."""
        tasks = self.config.tasks
        if tasks is None:
            raise ValueError("this world model is task-blind (config.tasks is None)")
        if isinstance(instructions, NonTensorData):
            instructions = [instructions.data]
        elif isinstance(instructions, NonTensorStack):
            instructions = instructions.tolist()
        elif isinstance(instructions, str):
            instructions = [instructions]
        flat = []

        def walk(x):
            if isinstance(x, (list, tuple)):
                for y in x:
                    walk(y)
            else:
                flat.append(x)

        walk(instructions)
        lookup = self._task_ids
        unknown = sorted({str(x) for x in flat if x not in lookup})
        if unknown:
            known = "\n  ".join(tasks)
            raise ValueError(
                f"unknown instruction(s) {unknown}; this world model was trained on "
                f"{len(tasks)} task(s):\n  {known}\ntrain it on data of the task (vlar train "
                "world-model --data ...), or train a task-blind one (--no-per-task)"
            )
        return torch.tensor([lookup[x] for x in flat], dtype=torch.long)

    def inputs(
        self,
        state: torch.Tensor,
        action: torch.Tensor,
        task: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The raw input ``[N, in]``: the state, the flat action and, for a task-conditioned
        model, the one-hot of ``task`` ``[N]`` (indices in ``config.tasks``)."""
        parts = [state, action.reshape(action.shape[0], -1)]
        if self.config.tasks is not None:
            if task is None:
                raise ValueError(
                    "this world model is conditioned on the task: pass each row's task index "
                    f"(of {list(self.config.tasks)}), or give the step its {INSTRUCTION!r}"
                )
            task = torch.as_tensor(task, device=state.device).reshape(-1).long()
            if task.shape[0] == 1 and state.shape[0] != 1:
                task = task.expand(state.shape[0])
            if task.shape[0] != state.shape[0]:
                raise ValueError(f"{task.shape[0]} task indices for {state.shape[0]} states")
            parts.append(nn.functional.one_hot(task, self.config.num_tasks).to(state.dtype))
        return torch.cat(parts, -1)

    def members_forward(
        self,
        state: torch.Tensor,
        action: torch.Tensor,
        task: torch.Tensor | None = None,
    ) -> tuple:
        """:meth:`member_outputs` of ``state`` ``[N, S]``, ``action`` ``[N, ...]`` and, for
        a task-conditioned model, ``task`` ``[N]``."""
        return self.member_outputs(self.inputs(state, action, task))

    def forward(
        self,
        state: torch.Tensor,
        action: torch.Tensor,
        task: torch.Tensor | None = None,
    ) -> tuple:
        """Next state ``[N, S]``, its ensemble std ``[N, S]`` and success probability ``[N]``
        (the members' mean, or their least, by ``config.success_rule``)."""
        delta, logit = self.members_forward(state, action, task)
        nxt = state + delta * self.delta_std + self.delta_mean
        return nxt.mean(0), nxt.std(0, correction=0), self.success_probability(logit)

    def success_probability(self, logit: torch.Tensor) -> torch.Tensor:
        """The success probability ``[N]`` of the members' logits ``[E, N]``: their
        probabilities' mean, or their least (``config.success_rule``)."""
        p = torch.sigmoid(logit)
        return p.amin(0) if self.config.success_rule == "min" else p.mean(0)


class _Transition(TensorDictModuleBase):
    def __init__(self, ensemble: StateEnsemble):
        super().__init__()
        self.ensemble = ensemble
        self.in_keys = [STATE, "action"] + ([INSTRUCTION] if ensemble.config.tasks else [])
        self.out_keys = [STATE, STATE_STD, "success", SUCCESS_PROBABILITY, "reward"]
        self.out_keys += ["done", "terminated", "truncated"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        cfg = self.ensemble.config
        batch = td.batch_size
        state = td.get(STATE).reshape(-1, cfg.state_dim).float()
        action = td.get("action").reshape(state.shape[0], -1).float()
        if action.shape[-1] != cfg.action_dim * (cfg.chunk_size or 1):
            shape = (
                (cfg.action_dim,) if cfg.chunk_size is None else (cfg.chunk_size, cfg.action_dim)
            )
            raise ValueError(
                f"'action' must have shape [*batch, {', '.join(map(str, shape))}], got "
                f"{tuple(td.get('action').shape)}"
            )
        task = None
        if cfg.tasks is not None:
            instruction = td.get(INSTRUCTION, None)
            if instruction is None:
                raise KeyError(
                    f"this world model is conditioned on the task: the step needs "
                    f"{INSTRUCTION!r} (one of {list(cfg.tasks)}); reset it from states that "
                    "hold it"
                )
            task = self.ensemble.task_index(instruction)
        nxt, std, p_success = self.ensemble(state, action, task)
        success = (p_success >= cfg.success_threshold).reshape(*batch, 1)
        td.set(STATE, nxt.reshape(*batch, cfg.state_dim))
        td.set(STATE_STD, std.reshape(*batch, cfg.state_dim))
        td.set("success", success)
        td.set(SUCCESS_PROBABILITY, p_success.reshape(*batch, 1))
        td.set("reward", p_success.reshape(*batch, 1))
        td.set("done", success.clone())
        td.set("terminated", success.clone())
        td.set("truncated", torch.zeros_like(success))
        return td


class StateEnsembleWorldModel(SampledReset, PretrainedMixin, ModelBasedEnvBase):
    """A learned ``ModelBasedEnvBase`` on ``("observation", "state")`` (eq. 3).

    Batch size ``()``: it steps any ``[B, k]`` batch. ``"reward"`` is the predicted
    success probability (also under ``"success_probability"``); ``"success"`` and
    ``"done"`` are set above
    ``success_threshold``. Train it with ``vlar train world-model``; load it with
    :meth:`from_pretrained` (``config.json`` and ``model.safetensors``, the ensemble's
    weights, written by :meth:`save_pretrained`: :mod:`vlar_torchrl.pretrained`).

    ``reset(td)`` starts from the states of ``td``; ``reset()`` without them draws them
    from ``initial_states`` (a TensorDict ``[N]`` of ``("observation", "state")``, or an
    :class:`~vlar_torchrl.world_models.initial_states.InitialStates`; also
    :meth:`set_initial_states` on a loaded model), seeded by ``set_seed``, so that
    ``check_env_specs`` and ``rollout`` work as on any TorchRL env.

    A task-conditioned model (``config.tasks``) also reads ``"language_instruction"`` at
    reset and at every step, and passes it through unchanged (an observation the search
    carries along a branch, as it does for the rollout policy).
    """

    pretrained_format = "vlar_torchrl.StateEnsembleWorldModel"
    pretrained_name = "state world model"
    pretrained_hint = "train one with `vlar train world-model`"
    config_class = StateEnsembleConfig

    @classmethod
    def _config_from_metadata(cls, meta: dict):
        config = meta["config"]
        if not isinstance(config, dict):
            raise TypeError(f"'config' is a {type(config).__name__}, not an object")
        config = StateEnsembleConfig.from_saved(config)
        config.validate()
        return config

    def __init__(
        self, config: StateEnsembleConfig | None = None, *, device="cpu", initial_states=None
    ):
        device = check_device(device, "StateEnsembleWorldModel")
        config = config or StateEnsembleConfig()
        ensemble = StateEnsemble(config)
        super().__init__(_Transition(ensemble), device=device, batch_size=torch.Size([]))
        self.config = config
        self.observation_spec = Composite(
            observation=Composite(
                state=Unbounded(shape=(config.state_dim,)),
                state_std=Unbounded(shape=(config.state_dim,)),
            ),
            success=Categorical(2, shape=(1,), dtype=torch.bool),
            success_probability=Bounded(0.0, 1.0, shape=(1,)),
        )
        if config.tasks is not None:  # passed through unchanged, as the envs give it
            self.observation_spec[INSTRUCTION] = NonTensor(shape=(), example_data=config.tasks[0])
        shape = (
            (config.action_dim,)
            if config.chunk_size is None
            else (
                config.chunk_size,
                config.action_dim,
            )
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=shape)
        self.reward_spec = Unbounded(shape=(1,))
        self.set_initial_states(initial_states)

    @property
    def ensemble(self) -> StateEnsemble:
        return self.world_model.ensemble

    def _pretrained_module(self) -> StateEnsemble:
        return self.ensemble

    def _reset(self, tensordict=None, **kwargs):
        tensordict = self._roots(tensordict, STATE, "the states to start from under " + str(STATE))
        keys = [STATE] + ([INSTRUCTION] if self.config.tasks is not None else [])
        missing = [key for key in keys if key not in tensordict.keys(True, True)]
        if missing:
            raise KeyError(
                f"this world model is conditioned on the task: reset needs {missing} besides "
                f"the states (one of {list(self.config.tasks)})"
            )
        out = tensordict.select(*keys).clone()
        out.set(STATE_STD, torch.zeros_like(out.get(STATE)))
        out.set("success", torch.zeros(*tensordict.batch_size, 1, dtype=torch.bool))
        out.set(SUCCESS_PROBABILITY, torch.zeros(*tensordict.batch_size, 1))
        out.update(self.full_done_spec.zero(tensordict.batch_size))
        return out
