"""The KDE action prior (eq. 6) and its Top-k expansion (eq. 2)."""

import json

import numpy as np
import pytest
import torch
from scipy.stats import gaussian_kde
from tensordict import NonTensorStack, TensorDict
from vlar_torchrl.trainers.prior import FitPriorConfig, fit_prior

from vlar_torchrl.prior import KDEPrior, KDEPriorConfig, action_windows, fit_kde


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _correlated(n, d, seed=0, dtype=torch.float64):
    g = _gen(seed)
    mix = torch.randn(d, d, generator=g, dtype=dtype)
    return torch.randn(n, d, generator=g, dtype=dtype) @ mix + torch.arange(d, dtype=dtype)


class _DiagonalKDE(gaussian_kde):
    """scipy's KDE with the data covariance replaced by its diagonal (or by given stds).

    ``gaussian_kde._compute_covariance`` only computes the data covariance and its Cholesky
    factor when they are not set yet, so setting them first makes scipy evaluate (and
    resample) a KDE with kernel covariance ``factor**2 * diag(var)``.
    """

    def __init__(self, data, bw_method=None, std=None):
        data = np.atleast_2d(data)
        std = data.std(axis=1, ddof=1) if std is None else np.asarray(std, dtype=float)
        self._data_covariance = np.diag(std**2)
        self._data_cho_cov = np.diag(std)
        super().__init__(data, bw_method=bw_method)


# ---------------------------------------------------------------------------- density
@pytest.mark.parametrize("rule", ["scott", "silverman"])
@pytest.mark.parametrize("d", [3, 4])
def test_full_covariance_density_matches_scipy(rule, d):
    data = _correlated(300, d, seed=d)
    query = torch.randn(64, d, generator=_gen(9), dtype=torch.float64) * 2
    ref = gaussian_kde(data.numpy().T, bw_method=rule).logpdf(query.numpy().T)
    prior = KDEPrior(data, KDEPriorConfig(bandwidth=rule, covariance="full"))
    np.testing.assert_allclose(prior.log_prob(query).numpy(), ref, rtol=1e-10)
    # float32 data: same density, to float32 precision
    prior32 = KDEPrior(data.float(), KDEPriorConfig(bandwidth=rule, covariance="full"))
    np.testing.assert_allclose(prior32.log_prob(query.float()).numpy(), ref, rtol=2e-5)


def test_diagonal_density_matches_scipy_in_1d():
    data = torch.randn(400, 1, generator=_gen(1), dtype=torch.float64) ** 3
    query = torch.linspace(-4, 4, 33, dtype=torch.float64)[:, None]
    for rule in ("scott", "silverman"):
        ref = gaussian_kde(data.numpy().T, bw_method=rule).logpdf(query.numpy().T)
        prior = KDEPrior(data, KDEPriorConfig(bandwidth=rule))
        np.testing.assert_allclose(prior.log_prob(query).numpy(), ref, rtol=1e-10)


@pytest.mark.parametrize("rule", ["scott", "silverman"])
def test_diagonal_density_matches_scipy_with_the_diagonal_covariance(rule):
    # Correlated data, so a diagonal and a full kernel give different densities.
    data = _correlated(300, 3, seed=2)
    query = data[:40] + 0.1 * torch.randn(40, 3, generator=_gen(3), dtype=torch.float64)
    ref = _DiagonalKDE(data.numpy().T, bw_method=rule).logpdf(query.numpy().T)
    prior = KDEPrior(data, KDEPriorConfig(bandwidth=rule, covariance="diagonal"))
    np.testing.assert_allclose(prior.log_prob(query).numpy(), ref, rtol=1e-10)
    full = gaussian_kde(data.numpy().T, bw_method=rule).logpdf(query.numpy().T)
    assert np.abs(full - ref).max() > 0.1  # the comparison tells the two kernels apart


def test_numeric_bandwidth_is_the_kernel_std():
    data = _correlated(200, 3, seed=4)
    query = torch.randn(20, 3, generator=_gen(5), dtype=torch.float64)
    for bandwidth, std in (
        (0.3, [0.3] * 3),
        ([0.1, 0.2, 0.4], [0.1, 0.2, 0.4]),
        ("0.25", [0.25] * 3),
    ):
        prior = KDEPrior(data, KDEPriorConfig(bandwidth=bandwidth))
        ref = _DiagonalKDE(data.numpy().T, bw_method=1.0, std=std).logpdf(query.numpy().T)
        np.testing.assert_allclose(prior.log_prob(query).numpy(), ref, rtol=1e-10)
        assert torch.allclose(
            prior.kernel_covariance(), torch.diag(torch.tensor(std) ** 2).double()
        )
    # In chunk mode, action_dim values are repeated over the chunk's steps.
    chunked = KDEPrior(data[:, :2].repeat(1, 2), KDEPriorConfig(chunk_size=2, bandwidth=[0.1, 0.2]))
    assert chunked.kernel_covariance().diagonal().sqrt().tolist() == pytest.approx([0.1, 0.2] * 2)


def test_constant_dimension_gets_the_bandwidth_floor():
    data = torch.randn(100, 2, generator=_gen(6))
    data[:, 1] = -1.0  # a gripper that never opens
    prior = KDEPrior(data, KDEPriorConfig(min_bandwidth=1e-3))
    assert prior.kernel_covariance()[1, 1].sqrt().item() == pytest.approx(1e-3)
    assert torch.isfinite(prior.log_prob(torch.tensor([[0.0, -1.0], [0.0, -0.99]]))).all()
    full = KDEPrior(data, KDEPriorConfig(covariance="full", min_bandwidth=1e-3))
    assert full.kernel_covariance()[1, 1].sqrt().item() == pytest.approx(1e-3)


# ---------------------------------------------------------------------------- sampling
@pytest.mark.parametrize("covariance", ["diagonal", "full"])
def test_sample_moments(covariance):
    data = _correlated(400, 3, seed=7).float()
    prior = KDEPrior(data, KDEPriorConfig(covariance=covariance))
    samples = prior.sample(200_000, generator=_gen(8)).double()
    # A KDE sample is a uniformly chosen point plus kernel noise.
    data = data.double()
    expected_cov = torch.cov(data.T, correction=0) + prior.kernel_covariance().double()
    # Variances are 1.7 to 6; the kernel adds 0.3 to 0.9 to them (and, full, to covariances).
    assert torch.allclose(samples.mean(0), data.mean(0), atol=0.03)
    assert torch.allclose(torch.cov(samples.T), expected_cov, atol=0.05)
    ref = (
        gaussian_kde(data.numpy().T) if covariance == "full" else _DiagonalKDE(data.numpy().T)
    ).resample(200_000, seed=0)
    np.testing.assert_allclose(np.cov(ref), torch.cov(samples.T).numpy(), atol=0.06)
    np.testing.assert_allclose(ref.mean(1), samples.mean(0).numpy(), atol=0.05)


def test_same_seed_same_samples_other_seed_other_samples():
    prior = KDEPrior(torch.randn(50, 4, generator=_gen(0)))
    a, b, c = (prior.sample((3, 5), generator=_gen(s)) for s in (1, 1, 2))
    assert a.shape == (3, 5, 4)
    assert torch.equal(a, b) and not torch.allclose(a, c)
    anchor = torch.zeros(2, 4)
    x, y = (prior.expand(anchor, 32, 4, generator=_gen(3)) for _ in range(2))
    assert torch.equal(x[0], y[0]) and torch.equal(x[1], y[1])


def test_sample_with_noise_picks_points_and_adds_scaled_noise():
    data = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    prior = KDEPrior(data, KDEPriorConfig(bandwidth=[0.5, 2.0]))
    uniform = torch.tensor([[0.0, 0.3, 0.5, 0.7, 0.99, 1.0]])  # point floor(u * 3), at most 2
    normal = torch.ones(1, 6, 2)
    out = prior.sample_with_noise(uniform, normal)
    expected = data[[0, 0, 1, 2, 2, 2]] + torch.tensor([0.5, 2.0])
    assert torch.equal(out, expected[None])


# ---------------------------------------------------------------------------- expansion
def _prior_and_noise(m=5, n=64, d=3, per_task=False, covariance="diagonal"):
    g = _gen(11)
    if per_task:
        points = {"a": torch.randn(80, d, generator=g), "b": torch.randn(40, d, generator=g) + 3}
    else:
        points = torch.randn(120, d, generator=g)
    prior = KDEPrior(points, KDEPriorConfig(per_task=per_task, covariance=covariance))
    noise = (torch.rand(m, n, generator=g), torch.randn(m, n, d, generator=g))
    anchor = torch.randn(m, d, generator=g)
    task = torch.tensor([0, 1, 1, 0, 1])[:m] if per_task else None
    return prior, anchor, noise, task


@pytest.mark.parametrize("covariance", ["diagonal", "full"])
def test_top_k_children_are_the_k_nearest_candidates_sorted(covariance):
    prior, anchor, noise, _ = _prior_and_noise(covariance=covariance)
    k = 8
    children, log_prob = prior.expand(anchor, 64, k, noise=noise)
    candidates = prior.sample_with_noise(*noise)
    for m in range(anchor.shape[0]):  # brute force, one anchor at a time
        dist = (candidates[m] - anchor[m]).norm(dim=-1)
        order = torch.argsort(dist, stable=True)
        assert torch.equal(children[m], candidates[m, order[:k]])
        assert (dist[order[:k]].diff() >= 0).all()
    assert torch.equal(log_prob, prior.log_prob(children))
    # include_anchor: the anchor first, then the k - 1 nearest candidates
    with_anchor, log_prob_a = prior.expand(anchor, 64, k, noise=noise, include_anchor=True)
    assert torch.equal(with_anchor[:, 0], anchor)
    assert torch.equal(with_anchor[:, 1:], children[:, : k - 1])
    assert torch.equal(log_prob_a[:, 0], prior.log_prob(anchor))
    # a generator gives the same as the noise drawn from it (uniform first, then normal)
    g = _gen(4)
    drawn = (torch.rand(5, 64, generator=g), torch.randn(5, 64, 3, generator=g))
    from_generator = prior.expand(anchor, 64, k, generator=_gen(4))[0]
    assert torch.equal(from_generator, prior.expand(anchor, 64, k, noise=drawn)[0])


@pytest.mark.parametrize("per_task", [False, True])
@pytest.mark.parametrize("covariance", ["diagonal", "full"])
def test_batched_expand_equals_per_anchor_expand(per_task, covariance):
    prior, anchor, (uniform, normal), task = _prior_and_noise(
        per_task=per_task, covariance=covariance
    )
    children, log_prob = prior.expand(anchor, 64, 8, noise=(uniform, normal), task=task)
    for m in range(anchor.shape[0]):
        one_task = None if task is None else task[m : m + 1]
        c, lp = prior.expand(
            anchor[m : m + 1], 64, 8, noise=(uniform[m : m + 1], normal[m : m + 1]), task=one_task
        )
        assert torch.equal(c[0], children[m])
        assert torch.equal(lp[0], log_prob[m])


# ---------------------------------------------------------------------------- per task
def test_per_task_log_prob_and_samples_use_the_task_points():
    g = _gen(12)
    points = {
        "reach": torch.randn(60, 2, generator=g) + 5,
        "push": torch.randn(50, 2, generator=g) - 5,
    }
    prior = KDEPrior(points, KDEPriorConfig(per_task=True))
    assert prior.tasks == ["reach", "push"] and prior.num_points == [60, 50]
    x = torch.tensor([[5.0, 5.0], [5.0, 5.0], [-5.0, -5.0]])
    task = prior.task_index(["reach", "push", "push"])
    assert task.tolist() == [0, 1, 1]
    lp = prior.log_prob(x, task)
    for i, name in enumerate(["reach", "push", "push"]):
        alone = KDEPrior(points[name])
        assert torch.allclose(lp[i], alone.log_prob(x[i]))
    assert lp[0] > lp[1] + 20
    samples = prior.sample(500, generator=g, task=torch.tensor([0, 1]))
    assert samples.shape == (2, 500, 2)
    assert (samples[0].mean(0) - 5).abs().max() < 0.5 and (samples[1].mean(0) + 5).abs().max() < 0.5
    # instructions as a string, a NonTensorStack, nested lists
    assert prior.task_index("push").tolist() == 1
    assert prior.task_index(NonTensorStack("push", "reach")).tolist() == [1, 0]
    assert prior.task_index([["reach"], ["push"]]).shape == (2, 1)
    with pytest.raises(ValueError, match="(?s)unknown instruction 'open'.*reach.*push"):
        prior.task_index(["reach", "open"])
    with pytest.raises(ValueError, match="pass task=prior.task_index"):
        prior.log_prob(x)
    # pooled: one KDE over every task's points, no task index
    pooled = KDEPrior(points)
    assert pooled.tasks is None and pooled.task_index(["anything"]) is None
    assert pooled.num_points == [110]


# ---------------------------------------------------------------------------- datasets
EPISODES = [("reach the goal", 4), ("push the puck", 5), ("reach the goal", 3)]


def _action(ep, t):
    return [float(ep), float(t), 100.0 * ep + t, 0.5]


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("prior") / "demos"
    features = {
        "action": {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "gripper"]},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
    }
    dataset = LeRobotDataset.create("vlar/prior-test", 80, features, root=root, use_videos=False)
    for ep, (task, length) in enumerate(EPISODES):
        for t in range(length):
            dataset.add_frame(
                {
                    "action": np.array(_action(ep, t), np.float32),
                    "next.reward": np.zeros(1, np.float32),
                    "task": task,
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return root


def _windows(episodes, h):
    return [
        sum((_action(ep, t + j) for j in range(h)), [])
        for ep in episodes
        for t in range(EPISODES[ep][1] - h + 1)
    ]


def test_chunk_mode_from_a_lerobot_dataset(dataset_root):
    prior = KDEPrior.from_lerobot_dataset(dataset_root, KDEPriorConfig(chunk_size=3))
    assert (prior.dim, prior.action_dim, prior.chunk_size) == (12, 4, 3)
    # 2 + 3 + 1 windows; none mixes two episodes (column 0 of every step is the episode)
    assert prior.centers().tolist() == _windows([0, 1, 2], 3)
    steps = prior.centers().reshape(-1, 3, 4)
    assert (steps[:, :, 0] == steps[:, :1, 0]).all()
    assert (steps[:, 1:, 1] - steps[:, :-1, 1] == 1).all()  # consecutive frames

    per_task = KDEPrior.from_lerobot_dataset(
        dataset_root, KDEPriorConfig(chunk_size=3, per_task=True)
    )
    assert per_task.tasks == ["reach the goal", "push the puck"]
    assert per_task.centers("reach the goal").tolist() == _windows([0, 2], 3)
    assert per_task.centers("push the puck").tolist() == _windows([1], 3)
    x = torch.tensor(_windows([1], 3)[0])
    push, reach = per_task.log_prob(
        x.expand(2, 12), per_task.task_index(["push the puck", "reach the goal"])
    )
    assert push > reach

    with pytest.raises(ValueError, match="chunk_size=4 is larger than an episode.*episode 2 has 3"):
        KDEPrior.from_lerobot_dataset(dataset_root, KDEPriorConfig(chunk_size=4))
    with pytest.raises(FileNotFoundError, match="not a LeRobot dataset folder"):
        KDEPrior.from_lerobot_dataset(dataset_root / "nope")


def test_action_windows_respect_episode_boundaries():
    actions = torch.arange(14.0).reshape(7, 2)
    windows, start = action_windows(actions, torch.tensor([0, 0, 0, 1, 1, 1, 1]), 2)
    assert start.tolist() == [0, 1, 3, 4, 5]
    assert windows[2].tolist() == [6.0, 7.0, 8.0, 9.0]
    with pytest.raises(ValueError, match="not contiguous"):
        action_windows(actions, torch.tensor([0, 0, 1, 1, 0, 0, 1]), 2)


def test_fit_prior_writes_the_prior_and_its_config(dataset_root, tmp_path):
    cfg = FitPriorConfig(
        dataset=dataset_root, out=tmp_path / "prior", prior=KDEPriorConfig(per_task=True)
    )
    info = fit_prior(cfg)
    assert info["tasks"] == ["reach the goal", "push the puck"] and info["num_points"] == [7, 5]
    prior = KDEPrior.from_pretrained(tmp_path / "prior")
    assert prior.tasks == info["tasks"] and prior.dim == 4
    saved = json.loads((tmp_path / "prior" / "fit_prior_config.json").read_text())
    assert saved["prior"]["per_task"] is True and saved["dataset"] == str(dataset_root)
    with pytest.raises(FileExistsError, match="already exists; choose another --out"):
        fit_prior(cfg)


# ---------------------------------------------------------------------------- save / load
@pytest.mark.parametrize("per_task", [False, True])
def test_save_and_load_round_trip(tmp_path, per_task):
    g = _gen(13)
    points = {"a": torch.randn(30, 4, generator=g), "b": torch.randn(20, 4, generator=g)}
    cfg = KDEPriorConfig(per_task=per_task, covariance="full", chunk_size=2, max_points=25)
    prior = KDEPrior(
        points, cfg, num_samples=32, num_children=4, anchor_key=("vla", "a"), device="cpu"
    )
    prior.save_pretrained(tmp_path / "p")
    loaded = KDEPrior.from_pretrained(tmp_path / "p", device=torch.device("cpu"))
    assert loaded.device == torch.device("cpu")
    assert loaded.tasks == prior.tasks and loaded.num_points == prior.num_points
    assert loaded.in_keys == prior.in_keys and loaded.num_children == 4
    x = torch.randn(10, 4, generator=g)
    task = torch.tensor([0, 1] * 5) if per_task else None
    assert torch.equal(loaded.log_prob(x, task), prior.log_prob(x, task))
    assert torch.equal(
        loaded.sample(7, generator=_gen(1), task=task),
        prior.sample(7, generator=_gen(1), task=task),
    )


def test_load_errors_name_the_problem(tmp_path):
    with pytest.raises(FileNotFoundError, match="no prior folder"):
        KDEPrior.from_pretrained(tmp_path / "missing")
    prior = KDEPrior(torch.randn(10, 2, generator=_gen(0)))
    prior.save_pretrained(tmp_path / "p")
    (tmp_path / "p" / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a valid prior config"):
        KDEPrior.from_pretrained(tmp_path / "p")
    with pytest.raises(FileExistsError, match="unreadable"):  # saving never overwrites it
        prior.save_pretrained(tmp_path / "p")
    prior.save_pretrained(tmp_path / "q")
    weights = tmp_path / "q" / "prior.safetensors"
    weights.write_bytes(weights.read_bytes()[:40])
    with pytest.raises(ValueError, match="prior.safetensors is corrupt"):
        KDEPrior.from_pretrained(tmp_path / "q")
    weights.unlink()
    with pytest.raises(FileNotFoundError, match="has no prior.safetensors"):
        KDEPrior.from_pretrained(tmp_path / "q")


def test_the_constructor_takes_fitted_tensors_and_fitting_is_a_classmethod():
    g = _gen(17)
    points = {"a": torch.randn(30, 4, generator=g), "b": torch.randn(20, 4, generator=g)}
    cfg = KDEPriorConfig(per_task=True, covariance="full", chunk_size=2, max_points=25)
    called = KDEPrior(points, cfg, num_samples=32, num_children=4)
    fitted = KDEPrior.fit(points, cfg, num_samples=32, num_children=4)
    fit = fit_kde(points, cfg)
    built = KDEPrior(config=cfg, **fit.as_kwargs(), num_samples=32, num_children=4)
    assert fit.tasks == ["a", "b"] and fit.counts.tolist() == [25, 20]
    assert fit.centres.shape == (2, 25, 4) and fit.kernel.shape == (2, 4, 4)
    x, task = torch.randn(8, 4, generator=g), torch.tensor([0, 1] * 4)
    for prior in (fitted, built):
        assert prior.tasks == called.tasks and prior.num_points == called.num_points
        assert torch.equal(prior.log_prob(x, task), called.log_prob(x, task))
        for a, b in zip(prior.buffers(), called.buffers()):
            assert torch.equal(a, b)
    with pytest.raises(ValueError, match="not both"):
        KDEPrior(points, cfg, kernel=fit.kernel)
    with pytest.raises(ValueError, match="or all the fitted tensors"):
        KDEPrior(config=cfg, centres=fit.centres, tasks=fit.tasks)
    with pytest.raises(ValueError, match=r"kernel must be \[2, 4, 4\]"):
        KDEPrior(config=cfg, **{**fit.as_kwargs(), "kernel": fit.kernel[..., 0]})
    with pytest.raises(ValueError, match="counts must lie in"):
        KDEPrior(config=cfg, **{**fit.as_kwargs(), "counts": torch.tensor([26, 20])})
    with pytest.raises(ValueError, match="per_task=True needs tasks"):
        KDEPrior(config=cfg, **{**fit.as_kwargs(), "tasks": None})
    with pytest.raises(ValueError, match="2 distinct instructions"):
        KDEPrior(config=cfg, **{**fit.as_kwargs(), "tasks": ["a", "a"]})


# ---------------------------------------------------------------------------- module
def test_forward_writes_candidates_and_log_prob():
    g = _gen(14)
    prior = KDEPrior(
        {"reach": torch.randn(40, 6, generator=g), "push": torch.randn(40, 6, generator=g)},
        KDEPriorConfig(per_task=True, chunk_size=2),
        num_samples=16,
        num_children=4,
    )
    assert prior.in_keys == ["action", "language_instruction"]
    assert prior.out_keys == [("prior", "candidates"), ("prior", "log_prob")]
    td = TensorDict(
        action=torch.randn(5, 2, 3, generator=g),
        language_instruction=NonTensorStack("reach", "push", "push", "reach", "push"),
        batch_size=[5],
    )
    out = prior(td)
    assert out["prior", "candidates"].shape == (5, 4, 6)
    assert out["prior", "log_prob"].shape == (5, 4)
    task = prior.task_index(td.get("language_instruction"))
    assert torch.allclose(
        out["prior", "log_prob"], prior.log_prob(out["prior", "candidates"], task[:, None])
    )
    # one instruction for the whole batch, anchors already flat
    td = TensorDict(action=torch.randn(3, 6, generator=g), batch_size=[3])
    td["language_instruction"] = "push"
    assert prior(td)["prior", "candidates"].shape == (3, 4, 6)


# ---------------------------------------------------------------------------- bad inputs
def test_bad_inputs_raise_clear_errors():
    data = torch.randn(20, 3, generator=_gen(15))
    prior = KDEPrior(data)
    with pytest.raises(ValueError, match=r"anchor must be \[\.\.\., 3\]"):
        prior.expand(torch.zeros(2, 4), 16, 4)
    with pytest.raises(ValueError, match="anchor holds NaN or inf"):
        prior.expand(torch.tensor([[0.0, float("inf"), 0.0]]), 16, 4)
    with pytest.raises(ValueError, match="k must be in"):
        prior.expand(torch.zeros(2, 3), 4, 5)
    prior.expand(torch.zeros(2, 3), 4, 5, include_anchor=True)  # the anchor + 4 samples
    with pytest.raises(ValueError, match="noise must be"):
        prior.sample_with_noise(torch.rand(2, 4), torch.randn(2, 4, 2))
    with pytest.raises(ValueError, match="not per-task"):
        prior.log_prob(torch.zeros(3), torch.tensor(0))
    bad = data.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="points holds NaN or inf"):
        KDEPrior(bad)
    with pytest.raises(ValueError, match="is empty"):
        KDEPrior(torch.zeros(0, 3))
    with pytest.raises(ValueError, match="task 'b'.* has 1 point; a KDE needs at least 2"):
        KDEPrior({"a": data, "b": data[:1]}, KDEPriorConfig(per_task=True))
    with pytest.raises(ValueError, match="unknown bandwidth rule 'scot'"):
        KDEPrior(data, KDEPriorConfig(bandwidth="scot"))
    with pytest.raises(ValueError, match="bandwidth must be positive"):
        KDEPrior(data, KDEPriorConfig(bandwidth=-0.1))
    with pytest.raises(ValueError, match="bandwidth must be positive"):
        KDEPrior(data, KDEPriorConfig(bandwidth=[0.1, 0.0, 0.1]))
    with pytest.raises(ValueError, match="bandwidth has 2 values"):
        KDEPrior(data, KDEPriorConfig(bandwidth=[0.1, 0.1]))
    with pytest.raises(ValueError, match="covariance='full' .* takes bandwidth='scott'"):
        KDEPrior(data, KDEPriorConfig(bandwidth=0.1, covariance="full"))
    with pytest.raises(ValueError, match="unknown covariance"):
        KDEPrior(data, KDEPriorConfig(covariance="spherical"))
    with pytest.raises(ValueError, match="not a multiple of chunk_size=2"):
        KDEPrior(data, KDEPriorConfig(chunk_size=2))
    with pytest.raises(ValueError, match="per_task=True needs points as a dict"):
        KDEPrior(data, KDEPriorConfig(per_task=True))
    collinear = torch.cat([data, data[:, :1] * 2], dim=1)
    with pytest.raises(ValueError, match="singular.*use covariance='diagonal'"):
        KDEPrior(collinear, KDEPriorConfig(covariance="full"))
    with pytest.raises(ValueError, match="chunk_size=3 is larger than an episode"):
        KDEPrior.from_episodes(
            torch.randn(4, 2), torch.tensor([0, 0, 1, 1]), KDEPriorConfig(chunk_size=3)
        )


def test_max_points_subsamples_with_the_seed():
    data = torch.randn(500, 2, generator=_gen(16))
    a, b, c = (KDEPrior(data, KDEPriorConfig(max_points=100, seed=s)) for s in (0, 0, 1))
    assert a.num_points == [100]
    assert torch.equal(a.centers(), b.centers()) and not torch.equal(a.centers(), c.centers())
    assert ((a.centers()[:, None] == data).all(-1).any(-1)).all()  # a subset of the data


# ------------------------------------------------------------- expansion density
def test_expansion_density_is_exact_up_to_density_points():
    points = torch.randn(300, 3, generator=_gen(20))
    x = torch.randn(7, 5, 3, generator=_gen(21))
    for density in (None, 300, 4096):  # at most density_points points: the exact density
        prior = KDEPrior(points, KDEPriorConfig(density_points=density))
        assert torch.equal(prior.expansion_log_prob(x), prior.log_prob(x))
        children, log_prob = prior.expand(x[:, 0], 32, 4, generator=_gen(22))
        assert torch.equal(log_prob, prior.log_prob(children))
    for bad in (4, True, 100.0):
        with pytest.raises(ValueError, match="density_points must be None"):
            KDEPriorConfig(density_points=bad).validate()


@pytest.mark.parametrize("covariance", ["diagonal", "full"])
def test_expansion_density_of_a_large_prior_is_close_batch_invariant_and_bounded(covariance):
    g = _gen(23)
    points = torch.cat([torch.randn(3000, 3, generator=g) * 0.3, torch.rand(3000, 3, generator=g)])
    exact = KDEPrior(points, KDEPriorConfig(covariance=covariance))
    fast = KDEPrior(points, KDEPriorConfig(covariance=covariance, density_points=1024))
    x = exact.sample(512, generator=g)
    log_prob = fast.expansion_log_prob(x)
    err = (log_prob - exact.log_prob(x)).abs()
    assert err.median() < 5e-3 and err.quantile(0.99) < 0.1 and err.max() < 0.3
    for i in (0, 17, 511):  # a row alone gets what it gets in the batch
        assert torch.equal(fast.expansion_log_prob(x[i : i + 1])[0], log_prob[i])
    # a fixed number of terms per row (density_points), whatever the dataset's size
    centres, index, log_weight = fast._region_index(0)
    assert centres.shape == (512, 3) and index.shape == log_weight.shape == (512, 1024)
    assert bool((index < 6000).all()) and bool(torch.isfinite(log_weight[:, :768]).all())
    # the expansions' log prior is this density
    children, child_log_prob = fast.expand(x[:4], 64, 8, generator=_gen(24))
    assert torch.equal(child_log_prob, fast.expansion_log_prob(children))


def test_per_task_expansion_density_and_saved_priors(tmp_path):
    g = _gen(25)
    points = {"big": torch.rand(3000, 2, generator=g), "small": torch.rand(100, 2, generator=g)}
    prior = KDEPrior(points, KDEPriorConfig(per_task=True, density_points=512))
    x = torch.rand(6, 2, generator=g)
    task = prior.task_index(["big", "small", "big", "small", "small", "big"])
    log_prob, exact = prior.expansion_log_prob(x, task), prior.log_prob(x, task)
    small = task == prior.task_index("small")
    assert torch.equal(log_prob[small], exact[small])  # 100 points: exact
    assert float((log_prob[~small] - exact[~small]).abs().max()) < 0.1
    prior.save_pretrained(tmp_path / "p")
    loaded = KDEPrior.from_pretrained(tmp_path / "p")
    assert loaded.config.density_points == 512
    assert torch.equal(loaded.expansion_log_prob(x, task), log_prob)
    # a prior saved before density_points existed loads, with the default
    meta = json.loads((tmp_path / "p" / "config.json").read_text())
    del meta["config"]["density_points"]
    (tmp_path / "p" / "config.json").write_text(json.dumps(meta))
    old = KDEPrior.from_pretrained(tmp_path / "p")
    assert old.config.density_points == KDEPriorConfig().density_points
    assert torch.equal(old.log_prob(x, task), exact)
