import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs
from vlar_torchrl.envs import (
    MW_DEV,
    SIM_STATE_DIM,
    MetaWorldConfig,
    all_tasks,
    instruction_for,
    make_batched_env,
    make_env,
    resolve_tasks,
    suite_names,
)

from vlar_torchrl.policies import ScriptedExpert


def _reset_seed(env, seed):
    return env.reset(TensorDict({"episode_seed": torch.tensor([seed])}))


def _random_actions(n, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 4, generator=g) * 2 - 1


def test_suites_and_tasks():
    assert len(all_tasks()) == 50
    assert resolve_tasks("mw-dev") == list(MW_DEV)
    assert len(resolve_tasks("mt50")) == 50
    groups = [resolve_tasks(g) for g in ("easy", "medium", "hard", "very_hard")]
    assert sorted(sum(groups, [])) == sorted(all_tasks())
    assert resolve_tasks("reach,push-v3,reach") == ["reach-v3", "push-v3"]
    assert set(suite_names()) >= {"mw-dev", "mt50", "easy", "medium", "hard", "very_hard"}
    assert instruction_for("door-open") == "Open a door with a revolving joint"


def test_unknown_task_lists_valid_names():
    with pytest.raises(ValueError, match="unknown task or suite 'reachh'.*reach-v3.*mw-dev"):
        resolve_tasks("reachh")
    with pytest.raises(ValueError, match="Valid suites"):
        make_env("not-a-task")


@pytest.mark.parametrize("size", [8, 481, 64.5])
def test_image_size_out_of_range(size):
    with pytest.raises(ValueError, match="image size"):
        make_env("reach", image_size=size)


def test_bad_camera_and_max_steps():
    with pytest.raises(ValueError, match="unknown camera 'nope'.*corner4"):
        make_env("reach", camera="nope")
    with pytest.raises(ValueError, match="max_steps=501"):
        make_env("reach", max_steps=501)


def test_keys_specs_and_image():
    env = make_env("push", image_size=32, return_sim_state=True)
    check_env_specs(env)
    td = env.reset()
    img = td["observation", "image"]
    assert img.shape == (3, 32, 32) and img.dtype == torch.uint8
    assert img.float().std() > 5  # a real rendered scene, not a blank frame
    assert td["observation", "state"].dtype == torch.float32
    assert td["language_instruction"] == instruction_for("push")
    assert td["sim_state"].shape == (SIM_STATE_DIM,)
    assert env.action_spec.space.low.min() == -1 and env.action_spec.space.high.max() == 1


def test_image_is_upright():
    # the table (brown, wooden) fills the lower part of the corner4 view, the backdrop the top
    env = make_env("reach", image_size=64, camera="corner4")
    img = env.reset()["observation", "image"].float()
    red_minus_blue = img[0] - img[2]
    assert red_minus_blue[40:].mean() > red_minus_blue[:16].mean()


@pytest.mark.parametrize("bad", [torch.zeros(3), torch.zeros(2, 4), torch.full((4,), float("nan"))])
def test_bad_actions_are_refused(bad):
    env = make_env("reach", render=False)
    td = env.reset()
    td["action"] = bad
    with pytest.raises(ValueError, match="action"):
        env.step(td)


def test_same_seed_same_trajectory_bit_for_bit():
    actions = _random_actions(30, 0)
    runs = []
    for _ in range(2):
        env = make_env("pick-place", image_size=32)
        td = _reset_seed(env, 7)
        states, images = [td["observation", "state"]], [td["observation", "image"]]
        for a in actions:
            td["action"] = a
            td = env.step(td)["next"]
            states.append(td["observation", "state"])
            images.append(td["observation", "image"])
        runs.append((torch.stack(states), torch.stack(images)))
    assert torch.equal(runs[0][0], runs[1][0]) and torch.equal(runs[0][1], runs[1][1])
    other = _reset_seed(make_env("pick-place", render=False), 8)["observation", "state"]
    assert not torch.equal(other, runs[0][0][0])  # another seed, another layout


def test_first_frame_does_not_depend_on_the_previous_episode():
    # Meta-World moves the scene at reset without recomputing positions: the first frame
    # once showed parts of the previous episode (so a visuomotor policy's episode depended
    # on what its env ran before, and on the worker that ran it)
    from vlar_torchrl.evaluation import run_episodes

    cfg = MetaWorldConfig(image_size=32, max_steps=150)
    fresh, used = make_batched_env("push", 1, cfg), make_batched_env("push", 1, cfg)
    expert = ScriptedExpert("push")
    assert run_episodes(used, expert, [1000], 150)[0]["next", "success"].any()
    a = run_episodes(fresh, expert, [1001], 2)[0]
    b = run_episodes(used, expert, [1001], 2)[0]
    assert torch.equal(a["observation", "image"], b["observation", "image"])
    assert torch.equal(a["observation", "state"], b["observation", "state"])
    fresh.close(), used.close()


def test_env_seed_draws_reproducible_episode_seeds():
    def seeds(seed):
        env = make_env("reach", render=False, seed=seed)
        return [int(env.reset()["episode_seed"]) for _ in range(3)]

    assert seeds(1) == seeds(1)
    assert seeds(1) != seeds(2)


@pytest.mark.parametrize(
    "task", ["reach", "pick-place", "door-open", "peg-insert-side", "assembly"]
)
def test_restore_replays_bit_for_bit(task):
    env = make_env(task, image_size=32, return_sim_state=True)
    td = _reset_seed(env, 3)
    actions = _random_actions(40, 1)
    for a in actions[:15]:
        td["action"] = a
        td = env.step(td)["next"]
    saved = td["sim_state"].clone()

    def replay(e, start):
        out, cur = [], start
        for a in actions[15:]:
            cur["action"] = a
            step = e.step(cur)
            out.append(step["next"].select("observation", "reward", "success", "sim_state"))
            cur = step["next"]
        return torch.stack(out)

    original = replay(env, td)
    # restore into the same env (after it moved on) and into a fresh env of the task
    for target in (env, make_env(task, image_size=32, return_sim_state=True)):
        restored = target.reset(TensorDict({"sim_state": saved}))
        assert torch.equal(restored["observation", "state"], td["observation", "state"])
        assert torch.equal(restored["observation", "image"], td["observation", "image"])
        assert (replay(target, restored) == original).all()


def test_restore_refuses_other_task_and_garbage():
    saved = make_env("reach", render=False, return_sim_state=True).reset()["sim_state"]
    push = make_env("push", render=False, return_sim_state=True)
    with pytest.raises(ValueError, match="saved from task 'reach-v3'"):
        push.reset(TensorDict({"sim_state": saved}))
    with pytest.raises(ValueError, match="version"):
        push.reset(TensorDict({"sim_state": torch.zeros(SIM_STATE_DIM, dtype=torch.float64)}))
    with pytest.raises(ValueError, match="NaN"):
        push.reset(TensorDict({"sim_state": torch.full((SIM_STATE_DIM,), float("nan"))}))


def test_episode_ends_at_success_or_step_limit():
    env = make_env("reach", render=False, steps_after_success=3)
    td = env.rollout(500, ScriptedExpert("reach"), tensordict=_reset_seed(env, 0), auto_reset=False)
    success = td["next", "success"].squeeze(-1)
    first = int(success.nonzero()[0])
    assert td.shape[0] == first + 1 + 3
    assert td["next", "terminated"][-1] and not td["next", "truncated"][-1]
    env = make_env("reach", render=False, max_steps=20, terminate_on_success=False)
    td = env.rollout(100, ScriptedExpert("reach"))
    assert td.shape[0] == 20 and td["next", "truncated"][-1] and not td["next", "terminated"][-1]
    assert int(td["next", "step_count"][-1]) == 20


@pytest.mark.parametrize("parallel", [False, True])
def test_batched_envs(parallel):
    env = make_batched_env("push", 2, parallel=parallel, image_size=32, return_sim_state=True)
    assert isinstance(env, ParallelEnv if parallel else SerialEnv)
    try:
        check_env_specs(env)
        td = env.reset(TensorDict({"episode_seed": torch.tensor([[5], [6]])}, batch_size=[2]))
        assert td["episode_seed"].squeeze(-1).tolist() == [5, 6]
        assert list(td["language_instruction"]) == [instruction_for("push")] * 2
        single = _reset_seed(make_env("push", image_size=32), 6)
        assert torch.equal(td["observation", "state"][1], single["observation", "state"])
        assert torch.equal(td["observation", "image"][1], single["observation", "image"])
        # restoring through the batched env
        back = env.reset(TensorDict({"sim_state": td["sim_state"].flip(0)}, batch_size=[2]))
        assert torch.equal(back["observation", "state"][0], td["observation", "state"][1])
        rollout = env.rollout(5, ScriptedExpert("push"))
        assert rollout.shape == (2, 5)
    finally:
        env.close()


def test_expert_succeeds_on_the_dev_suite():
    for task in MW_DEV:
        env = make_env(task, render=False)
        td = env.rollout(
            500, ScriptedExpert(task), tensordict=_reset_seed(env, 1), auto_reset=False
        )
        assert td["next", "success"].any(), task


def test_noisy_expert_is_seeded_per_episode():
    env = make_env("reach", render=False)

    def actions(seed, noise_seed):
        pol = ScriptedExpert("reach", noise_std=0.3, seed=noise_seed)
        return env.rollout(10, pol, tensordict=_reset_seed(env, seed), auto_reset=False)["action"]

    assert torch.equal(actions(0, 0), actions(0, 0))
    assert not torch.equal(actions(0, 0), actions(0, 1))
    plain = env.rollout(
        10, ScriptedExpert("reach"), tensordict=_reset_seed(env, 0), auto_reset=False
    )
    assert not torch.equal(actions(0, 0), plain["action"])
    assert np.isclose((actions(0, 0) - plain["action"]).std().item(), 0.3, atol=0.15)


def test_every_task_has_an_env_and_an_expert():
    for task in all_tasks():
        env = make_env(task, render=False)
        td = env.reset()
        ScriptedExpert(task)(td)
        assert td["action"].shape == (4,) and td["action"].abs().max() <= 1, task
        assert td["language_instruction"] == instruction_for(task)
        td = env.step(td)["next"]
        assert torch.isfinite(td["observation", "state"]).all(), task


def test_an_env_left_open_exits_without_gl_tracebacks():
    # MuJoCo tears its EGL display down at exit; renderers still open then used to print
    # "Exception ignored ... EGL_NOT_INITIALIZED" tracebacks after every rendering run
    import subprocess
    import sys

    script = (
        "import vlar_torchrl\n"
        "from vlar_torchrl.envs import make_env\n"
        "env = make_env('reach', render=True, image_size=16)\n"
        "env.reset()\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "Exception ignored" not in done.stderr, done.stderr
