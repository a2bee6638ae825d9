"""One save/load for every learned component (vlar_torchrl.pretrained): round trips give
identical outputs, and every way a folder can be broken gives an error naming the file."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file, save_file
from tensordict import TensorDict

from vlar_torchrl.policies.visuomotor import VisuomotorConfig, VisuomotorPolicy
from vlar_torchrl.pretrained import PRETRAINED_FORMATS, PretrainedMixin, read_pretrained_config
from vlar_torchrl.prior import KDEPrior, KDEPriorConfig
from vlar_torchrl.values import ProgressValue, ProgressValueConfig
from vlar_torchrl.world_models import (
    StateEnsembleConfig,
    StateEnsembleWorldModel,
    load_world_model,
)

REACH = "Reach a goal position"


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _prior():
    points = {
        "a": torch.randn(30, 4, generator=_gen(0)),
        "b": torch.randn(20, 4, generator=_gen(1)),
    }
    config = KDEPriorConfig(per_task=True, chunk_size=2, covariance="full")
    return KDEPrior(points, config, num_samples=16, num_children=4)


def _prior_out(prior):
    x = torch.randn(6, 4, generator=_gen(2))
    task = torch.tensor([0, 1] * 3)
    children, log_prob = prior.expand(x, 16, 4, task=task, generator=_gen(3))
    return [prior.log_prob(x, task), children, log_prob]


def _state_wm():
    torch.manual_seed(0)
    return StateEnsembleWorldModel(StateEnsembleConfig(members=3, hidden=16))


def _state_wm_out(model):
    td = TensorDict(
        {
            ("observation", "state"): torch.randn(2, 3, 39, generator=_gen(4)),
            "action": torch.rand(2, 3, 4, generator=_gen(5)) * 2 - 1,
        },
        [2, 3],
    )
    out = model.step(td)["next"]
    return [out["observation", "state"], out["observation", "state_std"], out["reward"]]


def _policy():
    torch.manual_seed(0)
    config = VisuomotorConfig(instructions=[REACH], image_size=32, hidden=32, chunk_size=2)
    return VisuomotorPolicy(config)


def _policy_out(policy):
    image = torch.randint(0, 256, (2, 3, 32, 32), generator=_gen(8), dtype=torch.uint8)
    td = TensorDict(
        {
            ("observation", "image"): image,
            ("observation", "state"): torch.randn(2, 39, generator=_gen(9)),
            "language_instruction": REACH,
        },
        [2],
    )
    return [policy(td)["vla_action", "chunk"]]


def _value():
    torch.manual_seed(0)
    return ProgressValue(ProgressValueConfig(input="image", image_size=32, hidden=16))


def _value_out(value):
    image = torch.randint(0, 256, (4, 3, 32, 32), generator=_gen(10), dtype=torch.uint8)
    return [value(TensorDict({("observation", "image"): image}, [4]))["state_value"]]


COMPONENTS = {
    "prior": (KDEPrior, _prior, _prior_out),
    "state-world-model": (StateEnsembleWorldModel, _state_wm, _state_wm_out),
    "policy": (VisuomotorPolicy, _policy, _policy_out),
    "value": (ProgressValue, _value, _value_out),
}


@pytest.mark.parametrize("name", COMPONENTS)
def test_round_trip_gives_identical_outputs(name, tmp_path):
    cls, make, outputs = COMPONENTS[name]
    original = make()
    original.save_pretrained(tmp_path / "saved", extra={"metrics": {"score": 0.25}})
    meta = read_pretrained_config(tmp_path / "saved")
    assert meta["format"] == cls.pretrained_format == f"vlar_torchrl.{cls.__name__}"
    assert meta["format_version"] == 1 and meta["metrics"] == {"score": 0.25}
    assert (tmp_path / "saved" / cls.weights_file).is_file()
    for device in ("cpu", torch.device("cpu")):
        loaded = cls.from_pretrained(tmp_path / "saved", device=device)
        assert type(loaded) is cls
        for a, b in zip(outputs(original), outputs(loaded)):
            assert torch.equal(a, b)
    # the default device is the CPU
    loaded = cls.from_pretrained(tmp_path / "saved")
    tensors = loaded._pretrained_tensors()
    assert all(t.device == torch.device("cpu") for t in tensors.values())
    # saving again over a folder replaces it, and loads the same
    loaded.save_pretrained(tmp_path / "saved")
    again = load_file(str(tmp_path / "saved" / cls.weights_file))
    assert again.keys() == tensors.keys()
    assert all(torch.equal(again[k], tensors[k].cpu()) for k in again)
    assert PRETRAINED_FORMATS[cls.pretrained_format] is cls
    assert issubclass(cls, PretrainedMixin)


def test_folders_written_before_the_format_version_load(tmp_path):
    """The value, policy and world models stored no format_version: it reads as 1."""
    value = _value()
    folder = tmp_path / "old"
    folder.mkdir()
    save_file(
        {k: v.contiguous() for k, v in value.state_dict().items()}, folder / "model.safetensors"
    )
    config = {"input": "image", "state_dim": 39, "image_size": 32, "encoder": "conv"}
    config |= {"backbone_weights": None, "hidden": 16}
    meta = {"format": "vlar_torchrl.ProgressValue", "config": config, "metrics": {"x": 1}}
    (folder / "config.json").write_text(json.dumps(meta))
    loaded = ProgressValue.from_pretrained(folder)
    assert torch.equal(_value_out(loaded)[0], _value_out(value)[0])


# --------------------------------------------------------------------------- refusals
def _truncate(folder, weights):
    path = folder / weights
    path.write_bytes(path.read_bytes()[:60])


def _garbage(folder, weights):
    (folder / weights).write_bytes(b"\x00\x01 not a safetensors file")


def _edit_json(edit):
    def apply(folder, weights):
        meta = json.loads((folder / "config.json").read_text())
        (folder / "config.json").write_text(json.dumps(edit(meta)))

    return apply


def _rename_tensor(folder, weights):
    tensors = load_file(str(folder / weights))
    first = next(iter(tensors))
    tensors["renamed." + first] = tensors.pop(first)
    save_file(tensors, str(folder / weights))


def _drop_tensor(folder, weights):
    tensors = load_file(str(folder / weights))
    tensors.pop(next(iter(tensors)))
    save_file(tensors, str(folder / weights))


def _reshape_tensor(folder, weights):
    tensors = load_file(str(folder / weights))
    name = max(tensors, key=lambda k: tensors[k].numel())
    tensors[name] = tensors[name].flatten()[:-1].clone()
    save_file(tensors, str(folder / weights))


BROKEN = {
    # name: (how to break the folder, error type, what the message says)
    "truncated weights": (_truncate, ValueError, r"{weights} is corrupt or truncated"),
    "weights cut short": (
        lambda d, w: (d / w).write_bytes((d / w).read_bytes()[:-7]),
        ValueError,
        r"{weights} is corrupt or truncated \(.*incomplete",
    ),
    "garbage weights": (_garbage, ValueError, r"{weights} is corrupt or truncated"),
    "empty weights": (
        lambda d, w: (d / w).write_bytes(b""),
        ValueError,
        r"{weights} is corrupt or truncated",
    ),
    "corrupt json": (
        lambda d, w: (d / "config.json").write_text('{"format": "vlar'),
        ValueError,
        r"config.json is not a valid .* config: the file is corrupt",
    ),
    "json list": (
        lambda d, w: (d / "config.json").write_text("[1, 2]"),
        ValueError,
        r"config.json is not a valid .* config: it holds a JSON list",
    ),
    "newer version": (
        _edit_json(lambda m: {**m, "format_version": 99}),
        ValueError,
        r"newer vlar_torchrl .*format_version 99; this one reads up to 1.*upgrade",
    ),
    "bad version": (
        _edit_json(lambda m: {**m, "format_version": "one"}),
        ValueError,
        r"config.json is not a valid .*format_version 'one'",
    ),
    "other class": (
        _edit_json(lambda m: {**m, "format": "vlar_torchrl.StateEnsembleWorldModel"}),
        ValueError,
        r"does not hold .*StateEnsembleWorldModel.from_pretrained",
    ),
    "unknown format": (
        _edit_json(lambda m: {**m, "format": "someone.Else"}),
        ValueError,
        r"does not hold .*format 'someone.Else'",
    ),
    "unknown config field": (
        _edit_json(lambda m: {**m, "config": {**m["config"], "colour": "red"}}),
        ValueError,
        r"config.json is not a valid .* config .*colour",
    ),
    "no config": (
        _edit_json(lambda m: {k: v for k, v in m.items() if k != "config"}),
        ValueError,
        r"config.json is not a valid .* config \(no 'config'\)",
    ),
    "renamed tensor": (_rename_tensor, ValueError, r"tensors in .*{weights} do not match"),
    "missing tensor": (_drop_tensor, ValueError, r"do not match .*missing"),
    "wrong shape": (_reshape_tensor, ValueError, r"{weights} do not match"),
    "no weights": (
        lambda d, w: (d / w).unlink(),
        FileNotFoundError,
        r"has no {weights}, so it holds no saved",
    ),
    "no config.json": (
        lambda d, w: (d / "config.json").unlink(),
        FileNotFoundError,
        r"has no config.json",
    ),
}


@pytest.mark.parametrize("name", ["prior", "value", "policy", "state-world-model"])
@pytest.mark.parametrize("broken", BROKEN)
def test_broken_folders_give_clear_errors(name, broken, tmp_path):
    cls, make, _ = COMPONENTS[name]
    if name == "state-world-model" and broken == "other class":
        broken = "unknown format"  # a state world model's own format is the valid one
    edit, error, message = BROKEN[broken]
    folder = tmp_path / "saved"
    make().save_pretrained(folder)
    edit(folder, cls.weights_file)
    with pytest.raises(error, match=message.format(weights=cls.weights_file.replace(".", r"\."))):
        cls.from_pretrained(folder)


@pytest.mark.parametrize("name", COMPONENTS)
def test_missing_folders_name_the_fix(name, tmp_path):
    cls = COMPONENTS[name][0]
    with pytest.raises(FileNotFoundError, match=f"no {cls.pretrained_name} folder at") as err:
        cls.from_pretrained(tmp_path / "nowhere")
    assert str(err.value).endswith(cls.pretrained_hint)
    (tmp_path / "file").write_text("")
    with pytest.raises(NotADirectoryError, match="is a file"):
        cls.from_pretrained(tmp_path / "file")


def test_the_prior_and_value_name_their_command(tmp_path):
    with pytest.raises(FileNotFoundError, match="vlar train prior"):
        KDEPrior.from_pretrained(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="vlar train value"):
        ProgressValue.from_pretrained(tmp_path / "nowhere")


def test_prior_refuses_tensors_that_do_not_fit_its_config(tmp_path):
    prior = _prior()
    prior.save_pretrained(tmp_path / "p")
    meta = json.loads((tmp_path / "p" / "config.json").read_text())
    # one task named for two KDEs
    (tmp_path / "p" / "config.json").write_text(json.dumps({**meta, "tasks": ["a"]}))
    with pytest.raises(ValueError, match=r"prior\.safetensors do not match .*tasks"):
        KDEPrior.from_pretrained(tmp_path / "p")
    # a diagonal config over full (Cholesky) kernels
    config = {**meta["config"], "covariance": "diagonal"}
    (tmp_path / "p" / "config.json").write_text(json.dumps({**meta, "config": config}))
    with pytest.raises(ValueError, match=r"do not match .*kernel must be"):
        KDEPrior.from_pretrained(tmp_path / "p")


def test_save_refuses_extra_that_overrides_its_keys_and_writes_nothing(tmp_path):
    value = _value()
    with pytest.raises(ValueError, match="extra must not set"):
        value.save_pretrained(tmp_path / "v", extra={"format": "mine"})
    with pytest.raises(TypeError):
        value.save_pretrained(tmp_path / "v", extra={"metrics": object()})
    assert not (tmp_path / "v").exists()
    (tmp_path / "file").write_text("")
    with pytest.raises(NotADirectoryError):
        value.save_pretrained(tmp_path / "file")


def test_load_world_model_dispatches_by_format(tmp_path):
    _state_wm().save_pretrained(tmp_path / "state")
    assert type(load_world_model(tmp_path / "state")) is StateEnsembleWorldModel
    _value().save_pretrained(tmp_path / "value")
    with pytest.raises(ValueError, match="does not hold a world model.*ProgressValue"):
        load_world_model(tmp_path / "value")
    with pytest.raises(FileNotFoundError, match="no world model folder.*config.json"):
        load_world_model(tmp_path / "nowhere")
    (tmp_path / "state" / "config.json").write_text("{")
    with pytest.raises(ValueError, match="config.json is not a valid world model config"):
        load_world_model(tmp_path / "state")
