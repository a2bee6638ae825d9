"""VLA-Reasoner: a frozen base policy, refined by tree search in a world model (eq. 1).

Examples:
    >>> import torch
    >>> from vlar_torchrl.envs import make_env
    >>> from vlar_torchrl.policies import ScriptedExpert
    >>> from vlar_torchrl.prior import KDEPrior
    >>> from vlar_torchrl.reasoner import ReasonerConfig, VLAReasoner
    >>> from vlar_torchrl.search import MCTSConfig
    >>> from vlar_torchrl.values import OracleRewardValue
    >>> from vlar_torchrl.world_models import SimulatorWorldModel
    >>> env = make_env("reach", render=False, return_sim_state=True)
    >>> reasoner = VLAReasoner(
    ...     ScriptedExpert("reach"),
    ...     KDEPrior(torch.rand(500, 4) * 2 - 1),
    ...     SimulatorWorldModel(make_env("reach", render=False, return_sim_state=True)),
    ...     OracleRewardValue(),
    ...     ReasonerConfig(alpha=0.6, search=MCTSConfig(num_samples=32, num_children=4,
    ...                                                   max_depth=1)),
    ... )
    >>> td = env.rollout(3, reasoner)
    >>> td["action"].shape, td["reasoner", "search", "child_q"].shape
    (torch.Size([3, 4]), torch.Size([3, 4]))
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.model_based import ModelBasedEnvBase

from .checks import state_dtype_message
from .reasoner_fallback import record_fallback
from .reasoner_state import base_state as handed_back
from .reasoner_state import snapshot
from .search import MCTSConfig, MCTSPlanner
from .search.bounds import action_bounds
from .search.counter_rng import stream_key

__all__ = ["ReasonerConfig", "VLAReasoner"]


@dataclass
class ReasonerConfig:
    """Options of :class:`VLAReasoner`.

    Attributes:
        alpha: injection strength of eq. 1 (1: the base policy alone, 0: the search alone);
            ``None``: the planner's ``default_alpha`` (0 for the horizon search, whose
            corrections' norms set its step away from the base; the paper's 0.6 else).
        search_every: m, run the search at every m-th decision of an episode and execute
            the base policy's proposal as is in between (the sparse search of sec. 3.2).
        chunk_size: H for a base policy that writes action chunks under
            ``("vla_action", "chunk")`` ``[*B, H, A]``: the search refines the whole chunk
            (one KDE sample of dim ``H x A``, one world-model step per chunk), the chunk is
            then executed action by action, and a decision is one chunk. ``None``: the
            base policy writes one ``"action"`` per step.
        search: the :class:`~vlar_torchrl.search.MCTSConfig` of the planner.
    """

    alpha: float | None = None
    search_every: int = 1
    chunk_size: int | None = None
    search: MCTSConfig = field(default_factory=MCTSConfig)

    def validate(self) -> None:
        if self.alpha is not None and not (0.0 <= self.alpha <= 1.0):
            raise ValueError(f"alpha must be in [0, 1], got {self.alpha}")
        if self.search_every < 1:
            raise ValueError(f"search_every must be >= 1, got {self.search_every}")
        if self.chunk_size is not None and self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1 or None, got {self.chunk_size}")
        self.search.validate()


def _reasoner_io(name: str):
    """A function of :mod:`vlar_torchrl.reasoner_io`, by name, not by an import: saving
    builds the reasoner's spec (``vlar_torchrl.components``), which builds this class,
    so this module refers to it by name (no import cycle), as the policy registry does
    to the reasoner's factory."""
    from vlar_torchrl.import_path import import_attribute

    return import_attribute(f"vlar_torchrl.reasoner_io:{name}", "saving a reasoner")


class VLAReasoner(TensorDictModuleBase):
    """Drop-in policy: ``a = alpha * a_VLA + (1 - alpha) * a_Reasoner`` (eq. 1), clipped.

    At each decision it calls the base policy, searches from the current state with an
    :class:`~vlar_torchrl.search.MCTSPlanner` (prior, world model, value) starting from the
    base policy's proposal, and injects the search's action into the proposal. It reads
    what the base policy and the world model read, and writes:

    * ``"action"`` ``[*B, A]``: the executed action;
    * ``("reasoner", "proposal")``: the base policy's latest proposal (action or chunk);
    * ``("reasoner", "chunk")`` ``[*B, H, A]``: the chunk being executed (H = 1 without
      chunks) and ``("reasoner", "chunk_step")`` the index of the next action in it;
    * ``("reasoner", "decision")`` ``[*B]``: decisions taken this episode;
    * ``("reasoner", "searched")`` ``[*B]`` and ``("reasoner", "search")``: the planner's
      statistics (see :class:`~vlar_torchrl.search.MCTSPlanner`), defaults where no
      search ran this step.

    The schedule state lives in those TensorDict entries, which TorchRL's rollouts and
    collectors carry from step to step, and restarts where an episode starts: where
    ``init_key`` (``"is_init"``, from ``torchrl.envs.InitTracker``) is set, or else where
    ``step_key`` (``"step_count"``) is 0.

    The search falls back to the proposal (``("reasoner", "search", "fallback")``) when the
    world model or the value returns non-finite numbers, or when ``time_budget_s`` ran out
    before the root was expanded; with a budget it returns the best action found so far.
    A fallback executes the proposal exactly (clipped), whatever alpha. The first fallback
    not caused by the time budget warns once (``RuntimeWarning``), naming the cause and
    the fix (a value with NaN weights, say, makes every search fall back: the reasoner then
    acts as the base policy alone); :attr:`searches` and :attr:`fallbacks` count the
    searched roots and their fallbacks.

    Search randomness is keyed by ``(seed, episode_key value, decision)`` per root, so the
    same seed gives the same actions, whatever the batch an episode runs in.

    Args:
        base_policy: any TensorDict module that writes ``"action"`` (or the chunk key).
        prior: a :class:`~vlar_torchrl.prior.KDEPrior` over actions (or flattened chunks).
        world_model: a ``ModelBasedEnvBase`` with batch size ``()`` whose action is one
            action, or one chunk in chunk mode.
        value: a TensorDict module writing ``"state_value"`` from the world model's
            observations.
        config: a :class:`ReasonerConfig`.
        planner: instead of ``prior`` and ``value``, another planner with the MCTS
            planner's contract (``search(roots) -> (action, stats)``, ``empty_stats``,
            ``state_keys``, ``action_shape``, ``world_model``), such as
            :class:`~vlar_torchrl.search.mpc.MPCPlanner` (TorchRL's CEM and MPPI);
            ``config.search`` is then unused.
        action_spec: bounds to clip the injected action to (default: the world model's).
        action_key, chunk_key, init_key, step_key, episode_key: keys (see above).
    """

    def __init__(
        self,
        base_policy: TensorDictModuleBase,
        prior=None,
        world_model: ModelBasedEnvBase | None = None,
        value: TensorDictModuleBase | None = None,
        config: ReasonerConfig | None = None,
        *,
        planner: TensorDictModuleBase | None = None,
        action_spec=None,
        action_key: NestedKey = "action",
        chunk_key: NestedKey = ("vla_action", "chunk"),
        init_key: NestedKey = "is_init",
        step_key: NestedKey = "step_count",
        episode_key: NestedKey = "episode_seed",
    ):
        super().__init__()
        config = config or ReasonerConfig()
        config.validate()
        self.config = config
        self.base_policy = base_policy
        if planner is None:
            if prior is None or world_model is None or value is None:
                raise ValueError(
                    "give the prior, world model and value of the MCTS planner, or planner="
                )
            planner = MCTSPlanner(world_model, value, config.search, prior=prior)
        elif world_model is None:
            world_model = planner.world_model
        self.planner = planner
        alpha = config.alpha
        self.alpha = float(getattr(planner, "default_alpha", 0.6) if alpha is None else alpha)
        wm_shape = self.planner.action_shape
        self.chunk_size = config.chunk_size or 1
        # "action": the planner returns the action to execute (Algorithm 1, CEM, MPPI);
        # "correction": a correction held over its horizon of closed-loop base actions
        self.acts_by = getattr(self.planner, "acts_by", "action")
        if self.acts_by == "correction" and config.chunk_size is not None:
            raise ValueError(
                "chunk_size is for planners of whole chunks; the horizon planner holds a "
                "correction over single steps (its horizon replaces the chunk)"
            )
        if config.chunk_size is None:
            self.step_shape = wm_shape
        else:
            if len(wm_shape) < 2 or wm_shape[0] != config.chunk_size:
                raise ValueError(
                    f"chunk_size={config.chunk_size} but the world model steps actions of "
                    f"shape {wm_shape}; build it with chunk_size={config.chunk_size}"
                )
            self.step_shape = wm_shape[1:]
        spec = action_spec if action_spec is not None else world_model.action_spec
        low, high = action_bounds(spec)
        self.register_buffer("_low", low.reshape(-1, *self.step_shape)[0])
        self.register_buffer("_high", high.reshape(-1, *self.step_shape)[0])
        self.action_key = action_key
        self.chunk_key = chunk_key
        self.init_key = init_key
        self.step_key = step_key
        self.episode_key = episode_key
        keys = ["proposal", "chunk", "chunk_step", "decision", "searched", "search"]
        if self.acts_by == "correction":
            keys.append("correction")
        #: searches run and searches that fell back (see :mod:`.reasoner_fallback`)
        self.searches = 0
        self.fallbacks = 0
        self._warned_fallback = False
        self._weights_checked = False
        self.in_keys = list(dict.fromkeys(list(base_policy.in_keys) + self.planner.state_keys))
        self.out_keys = [action_key] + [("reasoner", key) for key in keys]

    def save_pretrained(self, directory) -> None:
        """Save the whole reasoner into ``directory``, as LeRobot's policies save
        (:func:`vlar_torchrl.reasoner_io.save_reasoner`: the spec it was built from, or,
        for one built by hand from its parts, the spec they read back as, and a copy of
        every folder it loads); :meth:`from_pretrained` rebuilds it."""
        _reasoner_io("save_reasoner")(self, directory)

    @classmethod
    def from_pretrained(cls, directory, env=None, *, task: str | None = None):
        """The reasoner saved in ``directory`` (by :meth:`save_pretrained`), built around
        ``env`` for its saved task, or ``task``: a
        :class:`~vlar_torchrl.reasoner_io.SpecReasoner`."""
        return _reasoner_io("load_reasoner")(directory, env, task=task)

    def extra_repr(self) -> str:
        return f"config={asdict(self.config)}"

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch) else tensordict.unsqueeze(0)
        out = self._decide(flat)
        if not len(batch):
            out = out.squeeze(0)
        else:
            out = out.reshape(batch)
        tensordict.update(out)
        return tensordict

    # ------------------------------------------------------------------ internals
    def _episode_start(self, td: TensorDictBase, device: torch.device) -> torch.Tensor:
        n = td.batch_size[0]
        keys = td.keys(True, True)
        if ("reasoner", "decision") not in keys:
            return torch.ones(n, dtype=torch.bool, device=device)
        if self.init_key in keys:
            return td.get(self.init_key).reshape(n, -1).any(-1).to(device)
        if self.step_key in keys:
            return (td.get(self.step_key).reshape(n, -1)[:, 0] == 0).to(device)
        if self.chunk_size > 1 or self.config.search_every > 1:
            raise KeyError(
                f"the sparse schedule and chunks restart at each episode, but the "
                f"tensordict has neither {self.init_key!r} nor {self.step_key!r}: add "
                "torchrl.envs.InitTracker() (or StepCounter()) to the env"
            )
        return torch.ones(n, dtype=torch.bool, device=device)

    def _decide(self, td: TensorDictBase) -> TensorDictBase:
        if self.acts_by == "correction":
            return self._decide_correction(td)
        n = td.batch_size[0]
        H = self.chunk_size
        device = td.device if td.device is not None else self._low.device
        start = self._episode_start(td, device)
        keys = td.keys(True, True)
        wm_shape = self.planner.action_shape
        if ("reasoner", "decision") in keys:
            decision = td.get(("reasoner", "decision")).clone().to(device)
            chunk_step = td.get(("reasoner", "chunk_step")).clone().to(device)
            chunk = td.get(("reasoner", "chunk")).clone().to(device)
            proposal = td.get(("reasoner", "proposal")).clone().to(device)
        else:
            decision = torch.zeros(n, dtype=torch.long, device=device)
            chunk_step = torch.full((n,), H, dtype=torch.long, device=device)
            chunk = torch.zeros(n, H, *self.step_shape, dtype=self._low.dtype, device=device)
            proposal = torch.zeros(n, *wm_shape, dtype=self._low.dtype, device=device)
        decision[start] = 0
        chunk_step[start] = H
        need = chunk_step >= H
        stats = self.planner.empty_stats(n).to(device)
        searched = torch.zeros(n, dtype=torch.bool, device=device)
        low, high = self._low.to(device), self._high.to(device)
        base_state = None
        if bool(need.any()):
            rows = need.nonzero().squeeze(1)
            whole = bool(need.all())
            before = snapshot(td)
            sub = td if whole else td[rows]
            sub = self.base_policy(sub)
            base_state = self._base_state(td, sub, before, None if whole else rows)
            key = self.action_key if self.config.chunk_size is None else self.chunk_key
            new = sub.get(key)
            if tuple(new.shape[1:]) != tuple(wm_shape):
                raise ValueError(
                    f"the base policy's {key!r} has shape {tuple(new.shape)}, expected "
                    f"[*B, {', '.join(map(str, wm_shape))}]"
                )
            new = new.to(device=device, dtype=proposal.dtype)
            proposal[rows] = new
            refined = new.clone()
            do_search = (decision[rows] % self.config.search_every) == 0
            if bool(do_search.any()):
                srow = do_search.nonzero().squeeze(1)
                roots = sub if bool(do_search.all()) else sub[srow]
                roots = roots.clone(recurse=False)
                roots.set(("reasoner", "proposal"), new[srow])
                roots.set(("reasoner", "rng_key"), self._rng_key(roots, decision[rows][srow]))
                self._check_state_dtypes(roots)
                action, sub_stats = self.planner.search(roots)
                a_vla = new[srow]
                alpha = self.alpha
                # eq. 1: a = alpha a_VLA + (1 - alpha) a_Reasoner
                injected = alpha * a_vla + (1.0 - alpha) * action.to(device).reshape(a_vla.shape)
                fallback = record_fallback(self, roots, sub_stats, device)
                if fallback is not None:
                    # a fallback executes the proposal itself, not alpha a + (1 - alpha) a
                    keep = fallback.reshape(-1, *[1] * (injected.dim() - 1))
                    injected = torch.where(keep, a_vla, injected)
                refined[srow] = injected
                stats[rows[srow]] = sub_stats.to(device)
                searched[rows[srow]] = True
            refined = refined.reshape(rows.numel(), H, *self.step_shape)
            chunk[rows] = torch.maximum(torch.minimum(refined, high), low)
            chunk_step[rows] = 0
            decision[rows] += 1
        index = chunk_step.clamp(max=H - 1)
        action = chunk[torch.arange(n, device=device), index]
        chunk_step = chunk_step + 1
        out = td.empty() if base_state is None else base_state
        out.set(self.action_key, action)
        out.set(("reasoner", "proposal"), proposal)
        out.set(("reasoner", "chunk"), chunk)
        out.set(("reasoner", "chunk_step"), chunk_step)
        out.set(("reasoner", "decision"), decision)
        out.set(("reasoner", "searched"), searched)
        out.set(("reasoner", "search"), stats)
        return out

    def _decide_correction(self, td: TensorDictBase) -> TensorDictBase:
        """A planner of corrections held for H steps (:class:`~vlar_torchrl.search.
        horizon.HorizonPlanner`): the base policy acts at every step, closed loop, and every
        H steps the search picks the correction ``c`` added to its actions until the next
        decision. Eq. 1 with ``a_Reasoner = a_VLA + c``: ``a = a_VLA + (1 - alpha) c``."""
        n = td.batch_size[0]
        H = self.planner.horizon
        device = td.device if td.device is not None else self._low.device
        start = self._episode_start(td, device)
        keys = td.keys(True, True)
        dim = self.step_shape
        if ("reasoner", "decision") in keys:
            decision = td.get(("reasoner", "decision")).clone().to(device)
            since = td.get(("reasoner", "chunk_step")).clone().to(device)
            correction = td.get(("reasoner", "correction")).clone().to(device)
        else:
            decision = torch.zeros(n, dtype=torch.long, device=device)
            since = torch.full((n,), H, dtype=torch.long, device=device)
            correction = torch.zeros(n, *dim, dtype=self._low.dtype, device=device)
        decision[start] = 0
        since[start] = H
        correction[start] = 0.0
        before = snapshot(td)
        base = self.base_policy(td.clone(recurse=False))
        base_state = self._base_state(td, base, before, None)
        a_vla = base.get(self.action_key)
        if tuple(a_vla.shape[1:]) != tuple(dim):
            raise ValueError(
                f"the base policy's {self.action_key!r} has shape {tuple(a_vla.shape)}, "
                f"expected [*B, {', '.join(map(str, dim))}]"
            )
        a_vla = a_vla.to(device=device, dtype=self._low.dtype)
        need = since >= H
        stats = self.planner.empty_stats(n).to(device)
        searched = torch.zeros(n, dtype=torch.bool, device=device)
        if bool(need.any()):
            rows = need.nonzero().squeeze(1)
            do_search = (decision[rows] % self.config.search_every) == 0
            chosen = torch.zeros(rows.numel(), *dim, dtype=correction.dtype, device=device)
            if bool(do_search.any()):
                srow = rows[do_search]
                roots = td if srow.numel() == n else td[srow]
                roots = roots.clone(recurse=False)
                roots.set(("reasoner", "proposal"), a_vla[srow])
                roots.set(("reasoner", "correction"), correction[srow])
                roots.set(("reasoner", "rng_key"), self._rng_key(roots, decision[srow]))
                self._check_state_dtypes(roots)
                found, sub_stats = self.planner.search(roots)
                record_fallback(self, roots, sub_stats, device)  # its correction is zero
                chosen[do_search] = found.to(device=device, dtype=correction.dtype)
                stats[srow] = sub_stats.to(device)
                searched[srow] = True
            correction[rows] = chosen
            since[rows] = 0
            decision[rows] += 1
        low, high = self._low.to(device), self._high.to(device)
        # eq. 1: a = alpha a_VLA + (1 - alpha) (a_VLA + c)
        action = torch.maximum(torch.minimum(a_vla + (1.0 - self.alpha) * correction, high), low)
        out = base_state
        out.set(self.action_key, action)
        out.set(("reasoner", "proposal"), a_vla)
        out.set(("reasoner", "chunk"), action.unsqueeze(1))
        out.set(("reasoner", "chunk_step"), since + 1)
        out.set(("reasoner", "correction"), correction)
        out.set(("reasoner", "decision"), decision)
        out.set(("reasoner", "searched"), searched)
        out.set(("reasoner", "search"), stats)
        return out

    def _check_state_dtypes(self, roots: TensorDictBase) -> None:
        """The world-model state the planner starts from must have the dtypes the world
        model declares: a ``DoubleToFloat`` on the env turns the exact ``sim_state``
        (float64) into float32, which cannot be restored exactly and breaks the tree."""
        model = getattr(self.planner, "world_model", None)
        spec = getattr(model, "observation_spec", None)
        if spec is None:
            return
        declared = spec.keys(True, True)
        have = roots.keys(True, True)
        for key in self.planner.state_keys:
            if key not in declared or key not in have:
                continue
            want, got = spec[key].dtype, roots.get(key).dtype
            if want is None or got == want:
                continue
            name = key if isinstance(key, str) else ".".join(key)
            raise ValueError(
                state_dtype_message(name, got, want, type(model).__name__, where="the env")
            )

    def _base_state(
        self,
        td: TensorDictBase,
        called: TensorDictBase,
        before: dict,
        rows: torch.Tensor | None,
    ) -> TensorDictBase:
        """What the base policy wrote, on ``td``'s batch size, so that its state reaches
        the caller (see :func:`~vlar_torchrl.reasoner_state.base_state`)."""
        declared = getattr(self.base_policy, "out_keys", ())
        return handed_back(td, called, before, rows, declared=declared, own=self.out_keys)

    def _rng_key(self, roots: TensorDictBase, decision: torch.Tensor) -> torch.Tensor:
        n = roots.batch_size[0]
        if self.episode_key in roots.keys(True, True):
            episode = roots.get(self.episode_key).reshape(n, -1)[:, 0].long()
        else:
            episode = torch.zeros(n, dtype=torch.long, device=decision.device)
        return stream_key(episode.to(decision.device), decision)
