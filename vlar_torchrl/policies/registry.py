"""Named policy factories, and loading a factory from a ``module:attribute`` path.

A *policy factory* is ``factory(task: str, env: EnvBase, **kwargs) -> policy``, where the
policy is any TensorDict module that reads the env's observation keys and writes
``"action"``. The evaluation runner builds one policy per task through a factory, so later
components (the reasoner, learned VLAs) plug in without touching the runner.

Examples:
    >>> from vlar_torchrl.policies import load_policy_factory
    >>> factory = load_policy_factory("expert")
    >>> factory("reach-v3", None).task
    'reach-v3'
    >>> load_policy_factory("vlar_torchrl.policies.expert:ScriptedExpert").__name__
    'ScriptedExpert'
"""

from __future__ import annotations

import inspect
import json
import typing
from pathlib import Path
from typing import Callable

from vlar_torchrl.import_path import import_attribute

from .serving import check_policy_folder_tasks, check_reasoner_tasks, saved_config

__all__ = [
    "POLICIES",
    "PolicyFactory",
    "check_factory_signature",
    "check_policy_args",
    "factory_env_requirements",
    "inline_options",
    "load_policy_factory",
    "parse_json_object",
    "reads_frames",
    "reasoner_env_requirements",
    "register_policy",
]

PolicyFactory = Callable[..., object]


def _expert(task: str, env=None, noise_std: float = 0.0, seed: int = 0):
    from .expert import ScriptedExpert

    return ScriptedExpert(task, noise_std=noise_std, seed=seed)


def _drifting_expert(task: str, env=None, **kwargs):
    """``DriftingExpert(task, **kwargs)``: ``drift``, ``noise_std``, ``seed``... (its defaults)."""
    from .drifting import DriftingExpert

    return DriftingExpert(task, **kwargs)


_drifting_expert.forwards_to = "vlar_torchrl.policies.drifting:DriftingExpert"


#: the ``reasoner`` policy's factory, as an import path: it builds its base policy
#: through this registry, so the registry refers to it by name, not by an import (no cycle)
REASONER_FACTORY = "vlar_torchrl.components.policy_args:make_reasoner_policy"


def _reasoner(task: str, env=None, **kwargs):
    """The reasoner (by default the simulator world model, the oracle value and the
    horizon search), see :func:`vlar_torchrl.components.policy_args.make_reasoner_policy`
    for its options."""
    return load_policy_factory(REASONER_FACTORY)(task, env, **kwargs)


def _visuomotor(task: str, env=None, *, path: str, device=None):
    """A trained :class:`~vlar_torchrl.policies.visuomotor.VisuomotorPolicy` (``vlar train
    policy``) from the folder ``path``; it must know the task's instruction."""
    from vlar_torchrl.envs import instruction_for

    from .visuomotor import VisuomotorPolicy

    policy = VisuomotorPolicy.from_pretrained(path, device=device)
    instruction = instruction_for(task)
    if instruction not in policy.config.instructions:
        raise ValueError(
            f"the policy in {path} was not trained on {task} ({instruction!r}); it knows "
            f"{policy.config.instructions}"
        )
    return policy


def _visuomotor_env_requirements(kwargs: dict) -> dict:
    """The camera image, unless the saved policy reads the state alone (``use_image``
    false in its ``config.json``: a rollout policy distilled for the horizon search);
    an unreadable folder asks for the image (the factory then reports the folder)."""
    _, config = saved_config(kwargs.get("path"))
    return {"render": config.get("use_image", True) is not False}


_visuomotor.env_requirements = _visuomotor_env_requirements


def _lerobot(task: str, env=None, *, path: str | None = None, **options):
    """A LeRobot policy (ACT, Diffusion... trained by ``vlar train lerobot`` or
    ``lerobot-train``) from the folder ``path``, see
    :meth:`vlar_torchrl.policies.lerobot_policy.LeRobotPolicy.from_pretrained` for the
    ``options`` (``device``, ``n_action_steps``, ``chunk_output``, ``seed``...)."""
    if path is None:
        raise ValueError(
            "the lerobot policy needs its folder (--policy-args with a 'path': the "
            "pretrained_model folder, or the folder of `vlar train lerobot`)"
        )
    from .lerobot_policy import LeRobotPolicy

    return LeRobotPolicy.from_pretrained(path, env=env, **options)


_lerobot.env_requirements = {"render": True}  # LeRobot's visuomotor policies see the camera


def _held_correction(task: str, env=None, *, policy: str, policy_args: dict | None = None, **opts):
    """The registered ``policy`` (built with ``policy_args``) with the horizon search's
    held corrections added (``scale``, ``hold``, ``period``, ``rate``, ``dims``,
    ``seed``: :class:`~vlar_torchrl.policies.held_correction.HeldCorrection`): episodes
    of the search's branches, for a world model to learn them."""
    from .held_correction import HeldCorrection

    inner = load_policy_factory(policy)
    check_policy_args(inner, policy_args or {}, policy)
    return HeldCorrection(inner(task, env, **(policy_args or {})), **opts)


def factory_env_requirements(factory: PolicyFactory, kwargs: dict | None = None) -> dict:
    """What ``factory`` declares it needs from the env: its ``env_requirements``, a dict
    of env config fields or a function of the factory's ``kwargs`` returning one (a
    wrapper whose needs depend on the policy it wraps); ``{}`` when it declares none."""
    required = getattr(factory, "env_requirements", None) or {}
    if callable(required):
        required = required(kwargs or {})
    return dict(required or {})


def _held_correction_env_requirements(kwargs: dict) -> dict:
    """What the wrapped policy needs."""
    inner = load_policy_factory(kwargs.get("policy", "expert"))
    return factory_env_requirements(inner, kwargs.get("policy_args"))


def _check_held_correction_args(kwargs: dict) -> None:
    """The wrapped policy (``policy``, ``policy_args``) and the corrections' options."""
    import types

    if "policy" not in kwargs:
        raise ValueError(
            "policy 'held-correction' needs 'policy': the registered policy it corrects "
            '(e.g. {"policy": "visuomotor", "policy_args": {"path": ...}})'
        )
    inner = load_policy_factory(kwargs["policy"])
    check_policy_args(
        inner, kwargs.get("policy_args") or {}, kwargs["policy"], "held-correction's policy_args"
    )
    options = {k: v for k, v in kwargs.items() if k not in ("policy", "policy_args")}
    corrections = types.SimpleNamespace(
        forwards_to="vlar_torchrl.policies.held_correction:HeldCorrection"
    )
    check_policy_args(corrections, options, "held-correction")


_held_correction.env_requirements = _held_correction_env_requirements
_held_correction.check_args = _check_held_correction_args

#: what the reasoner needs from the evaluation env (the runner switches it on): exact
#: states for its simulator world model
REASONER_ENV_REQUIREMENTS = {"return_sim_state": True}


def reads_frames(folder) -> bool:
    """Whether the saved value in ``folder`` starts from camera frames (an image value);
    ``False`` for names and unreadable folders (the factory then reports them)."""
    return saved_config(folder)[1].get("input") == "image"


def reasoner_env_requirements(kwargs: dict) -> dict:
    """What the reasoner needs (exact states, camera frames when its world model or
    value reads them) and what its base policy needs."""
    base = load_policy_factory(kwargs.get("base", "drifting-expert"))
    required = factory_env_requirements(base, kwargs.get("base_args"))
    model = kwargs.get("world_model")
    frames = any(reads_frames(folder) for folder in (model, kwargs.get("value")))
    return {**required, **REASONER_ENV_REQUIREMENTS, **({"render": True} if frames else {})}


def _check_reasoner_args(kwargs: dict) -> None:
    """The reasoner's options (:class:`~vlar_torchrl.components.ReasonerPolicyArgs`),
    and its base policy's arguments against the base's factory."""
    args = import_attribute(
        "vlar_torchrl.components.policy_args:ReasonerPolicyArgs", "the reasoner's options"
    ).from_dict(kwargs)
    check_policy_args(
        load_policy_factory(args.base), args.base_args or {}, args.base, "the reasoner's base_args"
    )
    if args.rollout_policy is not None:
        args.planner_spec()  # a planner that runs no policy in the model refuses one first
        check_policy_args(
            load_policy_factory(args.rollout_policy),
            args.rollout_policy_args or {},
            args.rollout_policy,
            "the reasoner's rollout_policy_args",
        )


_reasoner.env_requirements = reasoner_env_requirements
_reasoner.check_args = _check_reasoner_args
_reasoner.check_tasks = check_reasoner_tasks
_visuomotor.check_tasks = check_policy_folder_tasks

POLICIES: dict[str, PolicyFactory] = {
    "expert": _expert,
    "drifting-expert": _drifting_expert,
    "reasoner": _reasoner,
    "visuomotor": _visuomotor,
    "lerobot": _lerobot,
    "held-correction": _held_correction,
}


#: the suffixes of a file of options (``--policy-args reasoner.yaml``)
OPTION_FILE_SUFFIXES = (".json", ".yaml", ".yml")


def _options_file(text: str) -> Path | None:
    """The file ``text`` names, when it is one of options rather than inline JSON."""
    text = text.strip()
    if text.startswith("@"):
        return Path(text[1:])
    if text.startswith(("{", "[")) or not text.lower().endswith(OPTION_FILE_SUFFIXES):
        return None
    return Path(text)


def parse_json_object(text: str, name: str = "policy_args") -> dict:
    r"""The JSON object of an option such as ``--policy-args``, or a clear error naming it.

    ``text`` is the object itself, or the path of a JSON or YAML file holding it
    (``reasoner.yaml``, ``@options.txt``), e.g. a reasoner's options written once and
    reused.

    Examples:
        >>> import tempfile
        >>> path = tempfile.mkdtemp() + "/reasoner.yaml"
        >>> _ = open(path, "w").write("alpha: 0.5\nhorizon:\n  continuation: 24\n")
        >>> parse_json_object(path) == parse_json_object('{"alpha": 0.5, "horizon": '
        ...     '{"continuation": 24}}')
        True
    """
    path = _options_file(text)
    if path is not None:
        try:
            content = path.read_text()
        except OSError as err:
            raise ValueError(
                f"{name}: cannot read the options file {path} ({err.strerror or err}); give "
                "the options as a JSON object, or the path of a JSON or YAML file"
            ) from None
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            try:
                value = yaml.safe_load(content)
            except yaml.YAMLError as err:
                raise ValueError(f"{name}: {path} is not valid YAML ({err})") from None
        else:
            try:
                value = json.loads(content)
            except json.JSONDecodeError as err:
                raise ValueError(f"{name}: {path} is not valid JSON ({err})") from None
        if not isinstance(value, dict):
            raise ValueError(f"{name}: {path} must hold one object of options, got {value!r}")
        return value
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{name} is not valid JSON ({err}): {text!r}")
    if not isinstance(value, dict):
        raise ValueError(f"{name} must be a JSON object, got {text!r}")
    return value


def inline_options(text: str, name: str = "policy_args") -> str:
    """``text`` as an inline JSON object: a file of options is read (and checked) once, so
    a run's saved configuration holds the options themselves, not a path that may change."""
    if _options_file(text) is None:
        return text
    return json.dumps(parse_json_object(text, name), sort_keys=True)


def register_policy(name: str, factory: PolicyFactory) -> None:
    """Make ``factory`` available to ``vlar eval --policy NAME``."""
    if name in POLICIES:
        raise ValueError(f"a policy named {name!r} is already registered")
    POLICIES[name] = factory


def load_policy_factory(spec: str) -> PolicyFactory:
    """A factory from a registered name or an import path ``package.module:attribute``."""
    if spec in POLICIES:
        return POLICIES[spec]
    if ":" not in spec:
        raise ValueError(
            f"unknown policy {spec!r}: use a registered name ({', '.join(sorted(POLICIES))}) "
            "or an import path 'package.module:factory'"
        )
    factory = import_attribute(spec, f"policy {spec!r}")
    if not callable(factory):
        raise ValueError(f"policy factory {spec!r} is not callable")
    check_factory_signature(factory, spec)
    return factory


def check_factory_signature(factory: PolicyFactory, spec: str) -> None:
    """Raise a ``ValueError`` naming ``spec`` when ``factory`` cannot be called as
    ``factory(task, env)`` (a builtin or a class whose signature Python cannot read
    passes: its call then says what is wrong)."""
    try:
        signature = inspect.signature(factory)
    except (TypeError, ValueError):
        return
    try:
        signature.bind("task", None)
    except TypeError as err:
        name = getattr(factory, "__qualname__", None) or type(factory).__name__
        raise ValueError(
            f"policy factory {spec!r} cannot be called as a policy factory: {name}"
            f"{signature} ({err}); a policy factory is called as "
            "factory(task: str, env: EnvBase, **policy_args) and returns the policy, "
            "e.g. def make_policy(task, env=None, **options)"
        ) from None


#: parameters of a factory (or of what it forwards its options to) that are not options
_NOT_OPTIONS = ("self", "task", "env")


def check_policy_args(
    factory: PolicyFactory, kwargs: dict, spec: str, where: str = "--policy-args"
) -> None:
    """Refuse, before any env is built, ``--policy-args`` that ``factory`` cannot take: an
    unknown key (listing the valid ones), a required one missing (a parameter of the
    factory without a default, such as the visuomotor policy's ``path``) or a value of the wrong
    type for an annotated parameter, a ``ValueError`` naming the policy and the key
    (``where``: where the user gives the options, for the message).

    The options checked are the keyword parameters of ``factory.forwards_to`` (a callable
    or an import path: the class a factory passes its ``**kwargs`` to) or else of
    ``factory`` itself, less ``task`` and ``env``; a factory with ``check_args`` (the
    reasoner's) checks them itself. A factory taking ``**kwargs`` without saying where
    they go accepts any key.

    Examples:
        >>> check_policy_args(load_policy_factory("expert"), {"noise_std": 0.1}, "expert")
        >>> check_policy_args(load_policy_factory("expert"), {"noise_std": "x"}, "expert")
        Traceback (most recent call last):
        ...
        ValueError: policy 'expert': option 'noise_std' must be a number, got 'x'
    """
    check = getattr(factory, "check_args", None)
    if check is not None:
        check(kwargs)
        return
    target = getattr(factory, "forwards_to", factory)
    if isinstance(target, str):
        target = import_attribute(target, f"the options of policy {spec!r}")
    try:
        signature = inspect.signature(target)
    except (TypeError, ValueError):  # a builtin: its call says what is wrong
        return
    params = [p for name, p in signature.parameters.items() if name not in _NOT_OPTIONS]
    if not any(p.kind is p.VAR_KEYWORD for p in params):
        valid = [p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
        unknown = [key for key in kwargs if key not in valid]
        if unknown:
            raise ValueError(
                f"unknown option {unknown[0]!r} of policy {spec!r}: the valid ones are "
                f"{', '.join(valid) or 'none'}"
            )
    # what the factory forwards its options to may take more, which the factory supplies
    required = [
        p.name
        for p in params
        if target is factory
        and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
        and p.default is p.empty
        and p.name not in kwargs
    ]
    if required:
        example = json.dumps({name: "..." for name in required})
        raise ValueError(
            f"policy {spec!r} needs option(s) {', '.join(map(repr, required))}: give them "
            f"in {where} (e.g. {example})"
        )
    try:
        hints = typing.get_type_hints(target.__init__ if inspect.isclass(target) else target)
    except Exception:  # annotations this Python cannot resolve: the call checks them
        return
    from vlar_torchrl.components.base import decode

    for key, value in kwargs.items():
        if key in hints:
            try:
                decode(hints[key], value, key)
            except TypeError:  # a type JSON cannot hold (a device, a module): not checked
                continue
            except ValueError as err:
                raise ValueError(f"policy {spec!r}: {err}") from None
