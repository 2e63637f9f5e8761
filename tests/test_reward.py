"""Reward nets, the normalised ensemble and fitting: each rule of Section 2.2.3 pinned."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from prefdist.reward.fitting import (
    FitConfig,
    RewardFitter,
    adapt_l2,
    preference_accuracy,
    preference_probability,
)
from prefdist.reward.model import RewardModel, RewardNetSpec
from prefdist.reward.nets import build_reward_nets

OBS = gym.spaces.Box(-5.0, 5.0, (4,), np.float32)
ACT = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
K = 6


def linear_task(n_segments: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Segments whose true per-step reward is a fixed linear function of the observation."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n_segments, K, 4)).astype(np.float32)
    acts = rng.uniform(-1, 1, size=(n_segments, K, 2)).astype(np.float32)
    rewards = obs @ np.array([1.0, -0.5, 0.0, 0.25], dtype=np.float32)
    return obs, acts, rewards


def fitter_with_labels(n_pairs: int, config: FitConfig | None = None, members: int = 3,
                       seed: int = 0) -> tuple[RewardFitter, tuple[np.ndarray, ...]]:
    obs, acts, rewards = linear_task(2 * n_pairs, seed)
    model = RewardModel(RewardNetSpec(OBS, ACT, members=members), seed=seed)
    fitter = RewardFitter(model, config, seed=seed)
    for i in range(2 * n_pairs):
        fitter.add_segment(f"s{i}", obs[i], acts[i], float(rewards[i].sum()))
    for i in range(0, 2 * n_pairs, 2):
        left_better = rewards[i].sum() > rewards[i + 1].sum()
        fitter.add_comparison(f"s{i}", f"s{i + 1}", (1.0, 0.0) if left_better else (0.0, 1.0))
    return fitter, (obs, acts, rewards)


# -- nets ---------------------------------------------------------------------------------------
def test_mlp_is_the_papers_architecture() -> None:
    nets = build_reward_nets(OBS, ACT, members=3)
    shapes = [tuple(layer.weight.shape) for layer in (*nets.hidden, nets.out)]
    assert shapes == [(3, 6, 64), (3, 64, 64), (3, 64, 1)]  # obs+act -> 64 -> 64 -> 1
    assert nets.act.negative_slope == 0.01


def test_cnn_is_the_papers_architecture() -> None:
    obs_space = gym.spaces.Box(0, 255, (84, 84, 4), np.uint8)
    nets = build_reward_nets(obs_space, gym.spaces.Discrete(6), members=2)
    convs = [m for m in nets.nets[0].modules() if isinstance(m, torch.nn.Conv2d)]
    assert [(c.kernel_size[0], c.stride[0], c.out_channels) for c in convs] == [
        (7, 3, 16), (5, 2, 16), (3, 1, 16), (3, 1, 16)]
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in nets.nets[0].modules()) == 4
    drops = [m.p for m in nets.nets[0].modules() if isinstance(m, torch.nn.Dropout)]
    assert drops == [0.5] * 4
    linears = [m for m in nets.nets[0].modules() if isinstance(m, torch.nn.Linear)]
    assert [lin.out_features for lin in linears] == [64, 1]
    out = nets(torch.zeros(5, 84, 84, 4, dtype=torch.uint8), torch.zeros(5))
    assert out.shape == (2, 5)


@pytest.mark.parametrize(
    ("obs_space", "act_space"),
    [
        (gym.spaces.Box(-1, 1, (3, 2)), gym.spaces.Box(-1, 1, (1,))),
        (gym.spaces.Box(-1, 1, (7,)), gym.spaces.Discrete(3)),
    ],
)
def test_any_box_or_discrete_space_works(obs_space: gym.Space, act_space: gym.Space) -> None:
    model = RewardModel(RewardNetSpec(obs_space, act_space))
    obs = np.stack([obs_space.sample() for _ in range(8)])
    acts = np.stack([act_space.sample() for _ in range(8)])
    assert model.predict(obs, acts).shape == (8,)


def test_mismatched_spaces_are_refused_with_the_shapes_named() -> None:
    nets = build_reward_nets(OBS, ACT)
    with pytest.raises(ValueError, match=r"observations of shape \(4,\).*\(10, 5\)"):
        nets(torch.zeros(10, 5), torch.zeros(10, 2))
    with pytest.raises(ValueError, match=r"actions of shape \(2,\)"):
        nets(torch.zeros(10, 4), torch.zeros(10, 3))
    with pytest.raises(ValueError, match="Box observation space"):
        build_reward_nets(gym.spaces.Discrete(4), ACT)
    with pytest.raises(ValueError, match="unknown reward net kind"):
        build_reward_nets(OBS, ACT, kind="transformer")


# -- Bradley-Terry with random responses ----------------------------------------------------------
def test_random_response_bounds_probabilities() -> None:
    returns = torch.tensor([[1e4, -1e4], [0.0, 0.0], [-30.0, 30.0]])
    prob = preference_probability(returns, 0.1)
    assert torch.all(prob >= 0.05 - 1e-7) and torch.all(prob <= 0.95 + 1e-7)
    assert torch.allclose(prob[0], torch.tensor([0.95, 0.05]))
    assert torch.allclose(prob[1], torch.tensor([0.5, 0.5]))
    assert torch.allclose(prob.sum(-1), torch.ones(3))
    # Without it, Eq. 1 is the plain softmax over summed rewards.
    assert torch.allclose(preference_probability(returns, 0.0), torch.softmax(returns, -1))


def test_confidently_wrong_label_costs_at_most_log_20() -> None:
    # One mistaken label against a very confident model must not dominate the fit.
    returns = torch.tensor([[200.0, -200.0]])
    mu_wrong = torch.tensor([[0.0, 1.0]])
    with_noise = -(mu_wrong * torch.log(preference_probability(returns, 0.1))).sum()
    assert with_noise == pytest.approx(math.log(20), rel=1e-5)
    plain = -(mu_wrong * torch.log_softmax(returns, -1)).sum()
    assert plain > 300


def test_tie_is_uniform_mu_and_incomparable_is_dropped() -> None:
    fitter, _ = fitter_with_labels(3)
    n = len(fitter.data)
    fitter.add_comparison("s0", "s2", (0.5, 0.5))
    assert np.allclose(fitter.data.mu[-1], [0.5, 0.5])
    assert fitter.add_comparison("s0", "s3", None) is False  # incomparable
    assert len(fitter.data) == n + 1 and fitter.skipped_incomparable == 1
    # A tie's loss is smallest when the two segments get equal summed reward.
    ret = torch.tensor([[0.0, 0.0], [1.0, -1.0], [-2.0, 2.0]])
    mu = torch.tensor([0.5, 0.5])
    losses = -(mu * torch.log(preference_probability(ret, 0.1))).sum(-1)
    assert losses.argmin() == 0


# -- bootstrap and validation ---------------------------------------------------------------------
def test_each_member_gets_its_own_bootstrap_and_holds_out_about_one_over_e() -> None:
    fitter, _ = fitter_with_labels(3000)
    w = fitter.data.weights  # (n, members) Poisson counts
    assert not np.array_equal(w[:, 0], w[:, 1]) and not np.array_equal(w[:, 1], w[:, 2])
    held_out = (w == 0).mean(axis=0)
    assert np.allclose(held_out, 1 / math.e, atol=0.03)
    # Counts are draws with replacement: on average one copy each, some twice or more.
    assert np.allclose(w.mean(axis=0), 1.0, atol=0.06) and (w >= 2).any()


def test_without_bootstrap_each_member_holds_out_a_random_fraction() -> None:
    fitter, _ = fitter_with_labels(3000, FitConfig(bootstrap=False, holdout_fraction=0.25))
    w = fitter.data.weights
    assert set(np.unique(w)) == {0.0, 1.0}
    assert np.allclose((w == 0).mean(axis=0), 0.25, atol=0.03)
    assert not np.array_equal(w[:, 0], w[:, 1])


def test_training_samples_follow_the_bootstrap_counts() -> None:
    fitter, _ = fitter_with_labels(40, FitConfig(batch_size=8))
    seen: list[np.ndarray] = []
    original = fitter._per_comparison_loss

    def spy(comp: np.ndarray, per_member: bool) -> tuple[torch.Tensor, torch.Tensor]:
        if per_member:
            seen.append(np.asarray(comp))
        return original(comp, per_member)

    fitter._per_comparison_loss = spy  # type: ignore[method-assign]
    fitter.train(epochs=20)
    picked = np.concatenate(seen, axis=1)  # (members, draws)
    w = fitter.data.weights
    for m in range(3):
        assert set(picked[m]) <= set(np.flatnonzero(w[:, m] > 0))  # never its validation data


# -- adaptive L2 --------------------------------------------------------------------------------
def test_l2_rises_when_overfitting_and_falls_when_underfitting() -> None:
    cfg = FitConfig()
    assert adapt_l2(1e-3, train_loss=0.2, val_loss=0.2 * 1.6, config=cfg) > 1e-3
    assert adapt_l2(1e-3, train_loss=0.2, val_loss=0.2 * 1.05, config=cfg) < 1e-3
    assert adapt_l2(1e-3, train_loss=0.2, val_loss=0.2 * 1.3, config=cfg) == 1e-3
    assert adapt_l2(1e-3, train_loss=0.2, val_loss=math.nan, config=cfg) == 1e-3
    assert adapt_l2(cfg.l2_limits[1], 0.1, 1.0, cfg) == cfg.l2_limits[1]  # bounded


def test_l2_moves_per_epoch_of_training_not_per_round() -> None:
    cfg = FitConfig()
    quarter = adapt_l2(1e-3, 0.2, 0.2 * 1.6, cfg, fraction=0.25)
    assert quarter == pytest.approx(1e-3 * cfg.l2_step ** 0.25)  # four such rounds: one step
    assert adapt_l2(1e-3, 0.2, 0.2 * 1.6, cfg, fraction=3.0) == pytest.approx(1e-3 * cfg.l2_step)


def test_a_round_evaluates_no_more_comparisons_than_it_trained_on(
        monkeypatch: pytest.MonkeyPatch) -> None:
    fitter, _ = fitter_with_labels(200, FitConfig(batch_size=8))
    sizes: list[int] = []
    evaluate = fitter._per_comparison_loss

    def counting(idx: np.ndarray, per_member: bool) -> tuple[torch.Tensor, torch.Tensor]:
        if not per_member:  # the evaluation pass (training batches are per member)
            sizes.append(len(idx))
        return evaluate(idx, per_member)

    monkeypatch.setattr(fitter, "_per_comparison_loss", counting)
    fitter.train(epochs=16 / 200)  # two minibatches of 8
    assert sum(sizes) == 16
    sizes.clear()
    fitter.train(epochs=1.0)  # a whole epoch: every comparison, as before
    assert sum(sizes) == 200


def test_partial_evaluations_add_up_to_the_full_figures() -> None:
    """Small rounds' samples, summed with decay, estimate what a full pass measures, and a
    full pass replaces whatever the sums held."""
    fitter, _ = fitter_with_labels(300, FitConfig(adaptive_l2=False))
    fitter.train(epochs=2.0)
    active = fitter.data.active(None)
    full = fitter._evaluate_members(active, trained=len(active))
    for _ in range(60):  # the model held still: 60 samples of 30 comparisons
        fitter.rounds += 1
        partial = fitter._evaluate_members(active, trained=30)
    for m in range(3):
        assert partial.val_loss[m] == pytest.approx(full.val_loss[m], rel=0.15)
        assert partial.train_loss[m] == pytest.approx(full.train_loss[m], rel=0.15)
        assert partial.val_accuracy[m] == pytest.approx(full.val_accuracy[m], abs=0.08)
    again = fitter._evaluate_members(active, trained=len(active))
    assert again.val_loss == pytest.approx(full.val_loss)
    assert again.val_accuracy == pytest.approx(full.val_accuracy)


def test_fitting_adapts_l2_per_member_from_its_own_losses() -> None:
    fitter, _ = fitter_with_labels(60)
    stats = fitter.train(epochs=30)
    for ratio, l2 in zip(stats.loss_ratio, stats.l2, strict=True):
        if ratio > 1.5:
            assert l2 > 1e-3
        elif ratio < 1.1:
            assert l2 < 1e-3
    frozen, _ = fitter_with_labels(60, FitConfig(adaptive_l2=False, l2=0.0))
    assert frozen.train(epochs=30).l2 == [0.0, 0.0, 0.0]  # the "no regularisation" ablation


# -- normalisation --------------------------------------------------------------------------------
@pytest.mark.parametrize("target_std", [1.0, 0.05])
def test_members_are_normalised_independently_to_the_target(target_std: float) -> None:
    model = RewardModel(RewardNetSpec(OBS, ACT, target_std=target_std), seed=1)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(5000, 4)).astype(np.float32)
    acts = rng.uniform(-1, 1, (5000, 2)).astype(np.float32)
    raw = model.raw_rewards(obs, acts)
    assert not np.allclose(raw.std(axis=1), raw.std(axis=1)[0])  # members differ in scale
    model.update_normalisation(obs, acts, reset=True)
    members = model.member_rewards(obs, acts)
    assert np.allclose(members.mean(axis=1), 0.0, atol=1e-4 * target_std + 1e-6)
    assert np.allclose(members.std(axis=1), target_std, rtol=1e-3)
    assert np.allclose(model.predict(obs, acts), members.mean(axis=0), atol=1e-6)


def test_running_normalisation_merges_batches_exactly() -> None:
    model = RewardModel(RewardNetSpec(OBS, ACT), seed=2)
    rng = np.random.default_rng(3)
    obs = rng.normal(size=(3000, 4)).astype(np.float32)
    acts = rng.uniform(-1, 1, (3000, 2)).astype(np.float32)
    for chunk in np.array_split(np.arange(3000), 7):
        model.update_normalisation(obs[chunk], acts[chunk])
    raw = model.raw_rewards(obs, acts)
    assert np.allclose(model.norm_mean, raw.mean(axis=1), atol=1e-6)
    assert np.allclose(model.norm_var, raw.var(axis=1), rtol=1e-6)


# -- learning, ablations, determinism ----------------------------------------------------------
def test_fitting_learns_a_reward_that_predicts_held_out_preferences() -> None:
    fitter, _ = fitter_with_labels(150)
    for _ in range(6):
        fitter.train(epochs=5)
    obs, acts, rewards = linear_task(400, seed=99)
    fitter.model.update_normalisation(obs.reshape(-1, 4), acts.reshape(-1, 2), reset=True)
    left, right = slice(0, 200), slice(200, 400)
    mu = np.where((rewards[left].sum(1) > rewards[right].sum(1))[:, None], [1.0, 0.0], [0.0, 1.0])
    acc = preference_accuracy(fitter.model, obs[left], acts[left], obs[right], acts[right], mu)
    assert acc > 0.9
    pearson = np.corrcoef(fitter.model.predict(obs, acts).ravel(), rewards.ravel())[0, 1]
    assert pearson > 0.9


def test_target_ablation_regresses_on_true_returns() -> None:
    fitter, (obs, acts, _) = fitter_with_labels(100, FitConfig(objective="target"))
    before = fitter.train(epochs=1).train_loss
    for _ in range(10):
        after = fitter.train(epochs=5).train_loss
    assert np.mean(after) < 0.2 * np.mean(before)  # MSE on summed rewards falls
    human = RewardFitter(RewardModel(RewardNetSpec(OBS, ACT)), FitConfig(objective="target"))
    human.add_segment("a", obs[0], acts[0])  # no true return: a human label
    human.add_segment("b", obs[1], acts[1])
    human.add_comparison("a", "b", (1.0, 0.0))
    with pytest.raises(ValueError, match="true segment returns"):
        human.train()


def test_no_ensemble_ablation_trains_a_single_member() -> None:
    fitter, _ = fitter_with_labels(50, members=1)
    stats = fitter.train(epochs=3)
    assert len(stats.train_loss) == 1 and fitter.model.members == 1


def test_label_cap_trains_only_on_the_most_recent() -> None:
    fitter, _ = fitter_with_labels(50, FitConfig(max_labels=20))
    assert list(fitter.data.active(20)) == list(range(30, 50))
    assert fitter.train(epochs=1).comparisons == 20


def test_same_seed_gives_identical_fits() -> None:
    runs = []
    for _ in range(2):
        fitter, _ = fitter_with_labels(40, seed=5)
        runs.append([fitter.train(epochs=2).train_loss for _ in range(3)])
    assert runs[0] == runs[1]


# -- bad input ------------------------------------------------------------------------------------
def test_bad_comparisons_are_refused_and_leave_the_data_unchanged() -> None:
    fitter, _ = fitter_with_labels(5)
    n = len(fitter.data)
    with pytest.raises(KeyError, match="unknown right segment 'nope'"):
        fitter.add_comparison("s0", "nope", (1.0, 0.0))
    with pytest.raises(ValueError, match="simplex"):
        fitter.add_comparison("s0", "s1", (0.7, 0.7))
    with pytest.raises(ValueError, match="simplex"):
        fitter.add_comparison("s0", "s1", (1.5, -0.5))
    with pytest.raises(ValueError, match="two different segments"):
        fitter.add_comparison("s0", "s0", (1.0, 0.0))
    with pytest.raises(ValueError, match="differ from earlier"):
        fitter.add_segment("odd", np.zeros((K + 1, 4)), np.zeros((K + 1, 2)))
    assert len(fitter.data) == n
    fitter.train(epochs=1)  # still usable


def test_empty_dataset_is_refused() -> None:
    fitter = RewardFitter(RewardModel(RewardNetSpec(OBS, ACT)))
    with pytest.raises(ValueError, match="no comparisons to fit"):
        fitter.train()


def test_bad_configs_name_the_field() -> None:
    with pytest.raises(ValueError, match="objective"):
        FitConfig(objective="mse")
    with pytest.raises(ValueError, match="random_response"):
        FitConfig(random_response=1.0)
    with pytest.raises(ValueError, match="l2_bounds"):
        FitConfig(l2_bounds=(1.5, 1.1))


def test_weights_broadcast_round_trip_and_stale_versions_are_ignored() -> None:
    src = RewardModel(RewardNetSpec(OBS, ACT), seed=1)
    dst = RewardModel(RewardNetSpec(OBS, ACT), seed=2)
    obs = np.random.default_rng(0).normal(size=(50, 4)).astype(np.float32)
    acts = np.zeros((50, 2), np.float32)
    src.update_normalisation(obs, acts)
    src.version = 3
    assert dst.set_weights(src.get_weights())
    assert np.array_equal(dst.predict(obs, acts), src.predict(obs, acts))
    old = RewardModel(RewardNetSpec(OBS, ACT), seed=3).get_weights()  # version 0
    assert not dst.set_weights(old) and dst.version == 3
    assert np.array_equal(dst.predict(obs, acts), src.predict(obs, acts))


def _stacked_segment(rng: np.random.Generator, k: int = 25, c: int = 4) -> np.ndarray:
    frames = rng.integers(0, 255, (k + c - 1, 84, 84), dtype=np.uint8)
    return np.stack([frames[t:t + c] for t in range(k)])  # each stack shifted by a frame


def test_frame_stacks_are_stored_as_their_frames_and_read_back_whole() -> None:
    from prefdist.reward.fitting import ComparisonDataset

    rng = np.random.default_rng(0)
    segments = [_stacked_segment(rng) for _ in range(4)]
    data = ComparisonDataset(3, True, 1 / np.e, np.random.default_rng(0))
    for i, obs in enumerate(segments):
        data.add_segment(f"s{i}", obs, rng.integers(0, 6, 25))
    data.add_comparison("s0", "s1", (1.0, 0.0))
    data.add_comparison("s2", "s3", (0.5, 0.5))
    # 28 distinct frames per segment instead of 100.
    assert data.obs_bytes == 4 * 28 * 84 * 84
    obs, _, _ = data.pair_arrays(np.array([[1, 0]]))
    assert obs.shape == (1, 2, 2, 25, 4, 84, 84)
    assert np.array_equal(obs[0, 0, 0], segments[2]) and np.array_equal(obs[0, 1, 1], segments[1])
    # A segment that is not such a stack: everything is kept whole from then on, still exact.
    odd = rng.integers(0, 255, (25, 4, 84, 84), dtype=np.uint8)
    data.add_segment("odd", odd, rng.integers(0, 6, 25))
    data.add_comparison("odd", "s0", (0.0, 1.0))
    obs, _, _ = data.pair_arrays(np.array([0, 2]))
    assert data.obs_bytes == 5 * 25 * 4 * 84 * 84
    assert np.array_equal(obs[0, 0], segments[0]) and np.array_equal(obs[1, 0], odd)
    assert np.array_equal(obs[1, 1], segments[0])


def test_labels_out_of_the_window_are_forgotten_with_their_segments() -> None:
    # The paper's Atari fit trains on the latest 3,000 labels; older ones (and segments only
    # they used) leave memory, in batches, while the count of labels goes on.
    fitter, _ = fitter_with_labels(200, FitConfig(max_labels=40))
    data = fitter.data
    assert data.total == 200 and 40 <= len(data) < 40 + 64  # compacted as it went
    assert fitter.train(epochs=1).comparisons == 40
    kept = [s for s in (f"s{i}" for i in range(400)) if data.has_segment(s)]
    assert len(kept) == 2 * len(data)  # only segments of comparisons still held
    assert kept[-1] == "s399" and not data.has_segment("s0")
    before = fitter.state_dict()
    assert before["data"]["dropped"] == 200 - len(data)


def test_forgetting_keeps_the_latest_comparisons_exactly() -> None:
    from prefdist.reward.fitting import ComparisonDataset

    rng = np.random.default_rng(0)
    for stacked in (True, False):
        data = ComparisonDataset(3, True, 1 / np.e, np.random.default_rng(0))
        for i in range(6):
            obs = (_stacked_segment(rng, k=5) if stacked
                   else rng.integers(0, 255, (5, 4, 84, 84), dtype=np.uint8))
            data.add_segment(f"s{i}", obs, rng.integers(0, 6, 5), float(i))
        pairs = [("s0", "s1"), ("s2", "s0"), ("s3", "s4"), ("s5", "s3"), ("s4", "s5")]
        for left, right in pairs:
            data.add_comparison(left, right, (1.0, 0.0))
        latest = np.arange(2, 5)
        want = data.pair_arrays(latest), data.mu[latest].copy(), data.weights[latest].copy()
        size = data.obs_bytes
        data.forget_oldest(3)
        assert len(data) == 3 and data.total == 5 and data.dropped == 2
        got = data.pair_arrays(np.arange(3)), data.mu, data.weights
        for a, b in zip(want[0], got[0], strict=True):
            assert np.array_equal(a, b)
        assert np.array_equal(want[1], got[1]) and np.array_equal(want[2], got[2])
        assert not data.has_segment("s0") and not data.has_segment("s1")
        assert data.has_segment("s2") is False and data.has_segment("s3")
        assert data.obs_bytes == size * 3 // 6  # s3, s4, s5 of six segments
        data.forget_oldest(3)  # nothing more to forget
        assert len(data) == 3 and data.total == 5
        # New labels go on naming old and new segments.
        data.add_segment("s6", obs, rng.integers(0, 6, 5))
        data.add_comparison("s6", "s3", (0.0, 1.0))
        assert data.total == 6 and np.array_equal(data.pair_arrays(np.array([3]))[0][0, 1],
                                                   data.pair_arrays(np.array([0]))[0][0, 0])


def test_a_fitter_that_forgot_labels_resumes_with_the_same_count() -> None:
    fitter, (obs, acts, rewards) = fitter_with_labels(150, FitConfig(max_labels=30))
    fitter.train(epochs=1)
    state = fitter.state_dict()
    fresh = RewardFitter(RewardModel(RewardNetSpec(OBS, ACT, members=3), seed=0),
                         FitConfig(max_labels=30), seed=0)
    fresh.model.set_weights(fitter.model.get_weights())

    def segment(sid: str) -> tuple[np.ndarray, np.ndarray, float | None]:
        i = int(sid[1:])
        return obs[i], acts[i], float(rewards[i].sum())

    fresh.load_state_dict(state, segment)
    assert fresh.data.total == 150 and len(fresh.data) == len(fitter.data)
    assert np.array_equal(fresh.data.weights, fitter.data.weights)
