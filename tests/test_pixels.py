"""Image observations: frames stored once and stacked by index, the CNN encoder, pixel heads end to end, errors."""

import json

import numpy as np
import pytest
import torch

from seqrl.config import TrainConfig
from seqrl.data.episodes import Episodes, stack_frames, validate
from seqrl.data.sharing import hub_layout_files, load_hub_layout
from seqrl.data.spec import DataSpec
from seqrl.data.windows import FlatEpisodes
from seqrl.envs import make_env, space_to_json
from seqrl.errors import SeqrlError
from seqrl.evaluation.collect import collect
from seqrl.evaluation.evaluate import evaluate
from seqrl.heads import make_policy, model_config
from seqrl.hub import from_pretrained, model_card_text
from seqrl.models.encoders import NatureCNN
from seqrl.training.trainer import fit

DOT = "seqrl/PixelDot-v0"


def play(frame_stack: int, episodes: int, seed: int = 0):
    """Random episodes of PixelDot through FrameStackObservation: (newest frames per episode, stacks per episode)."""
    env = make_env(DOT, {"frame_stack": frame_stack})
    rng = np.random.default_rng(seed)
    frames, stacks = [], []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        f, s = [], []
        for _ in range(int(rng.integers(3, 12))):
            f.append(obs[-1])
            s.append(obs)
            obs, *_ = env.step(int(rng.integers(3)))
        frames.append(np.stack(f))
        stacks.append(np.stack(s))
    return frames, stacks


def frame_episodes(frames: list[np.ndarray], frame_stack: int) -> Episodes:
    env = make_env(DOT, {"frame_stack": frame_stack})
    eps = [{"observations": f, "actions": np.zeros(len(f), np.int64), "rewards": np.ones(len(f), np.float32),
            "terminations": np.zeros(len(f), bool), "truncations": np.arange(len(f)) == len(f) - 1} for f in frames]
    return Episodes(eps, {"env_id": DOT, "env_kwargs": {"frame_stack": frame_stack}, "frame_stack": frame_stack,
                          "observation_space": space_to_json(env.observation_space),
                          "action_space": space_to_json(env.action_space)})


def test_frames_stacked_by_index_equal_the_envs_stacks():
    frames, stacks = play(frame_stack=4, episodes=5)
    data = frame_episodes(frames, 4)
    validate(data)  # frames [T, 36, 36] against the env's [4, 36, 36] space
    flat = FlatEpisodes(data)
    assert flat.observations.dtype == torch.uint8 and flat.observations.shape[1:] == (36, 36)  # each frame once
    np.testing.assert_array_equal(flat.stacked_observations(torch.arange(len(flat))).numpy(), np.concatenate(stacks))
    for f, s in zip(frames, stacks):
        np.testing.assert_array_equal(stack_frames(f, 4), s)
    # a window reaching back before its episode: stacks of the real steps, zeros on the padding
    batch = flat.windows(torch.tensor([2]), 5)
    assert batch.observations.shape == (1, 5, 4, 36, 36) and batch.observations.dtype == torch.uint8
    np.testing.assert_array_equal(batch.observations[0, 2:].numpy(), stacks[0][:3])
    assert not batch.observations[0, :2].any() and batch.attention_mask[0].tolist() == [0, 0, 1, 1, 1]


def test_collected_pixels_are_uint8_frames_and_round_trip(tmp_path):
    path, data = collect(DOT, "expert:0.2", 4, out=str(tmp_path / "dot"), num_envs=2)
    assert data.metadata["frame_stack"] == 2 and data.metadata["observation_space"]["shape"] == [2, 36, 36]
    loaded = Episodes.load(path)
    for a, b in zip(data.episodes, loaded.episodes):
        assert b["observations"].dtype == np.uint8 and b["observations"].shape == (50, 36, 36)
        assert b["final_observation"].dtype == np.uint8 and b["final_observation"].shape == (36, 36)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    hub = tmp_path / "hub"
    for name, blob in hub_layout_files(loaded, "user/dot").items():
        (hub / name).parent.mkdir(parents=True, exist_ok=True)
        (hub / name).write_bytes(blob)
    again = load_hub_layout(hub, "user/dot")
    for a, b in zip(loaded.episodes, again.episodes):
        assert b["observations"].dtype == np.uint8
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])


def test_expert_noise_grades_the_pixel_datasets(tmp_path):
    means = {}
    for policy in ("random", "expert", "expert:0.5"):
        _, data = collect(DOT, policy, 6, out=str(tmp_path / policy.replace(":", "-")), num_envs=3)
        means[policy] = data.returns.mean()
    assert means["expert"] > means["expert:0.5"] > means["random"]


def test_nature_cnn_shapes_and_one_pass_per_window():
    cnn = NatureCNN((4, 84, 84), 32)
    x = torch.randint(0, 256, (2, 3, 4, 84, 84), dtype=torch.uint8)
    assert cnn(x).shape == (2, 3, 32)
    torch.testing.assert_close(cnn(x)[1, 2], cnn(x[1, 2][None])[0])  # each stack encoded on its own
    assert NatureCNN((84, 84, 3), 8)(torch.zeros(5, 84, 84, 3, dtype=torch.uint8)).shape == (5, 8)
    assert NatureCNN((36, 36), 8)(torch.zeros(5, 36, 36, dtype=torch.uint8)).shape == (5, 8)
    with pytest.raises(SeqrlError, match="too small for the Nature CNN"):
        NatureCNN((20, 20), 8)
    frames, _ = play(frame_stack=2, episodes=3)
    spec = DataSpec.from_episodes(frame_episodes(frames, 2), "dot")
    assert spec.is_image and spec.input_shape == (2, 36, 36) and spec.state_mean == []
    from seqrl.models.dt import DecisionTransformer

    model = DecisionTransformer(model_config("dt", embed_dim=16, n_layer=1, context_len=4), spec)
    calls = []
    model.embed_state.register_forward_hook(lambda m, inputs, out: calls.append(inputs[0].shape))
    b, k = 3, 4
    model.hidden_states(torch.zeros(b, k, 2, 36, 36, dtype=torch.uint8), torch.zeros(b, k, dtype=torch.long),
                        torch.zeros(b, k), torch.zeros(b, k, dtype=torch.long), torch.ones(b, k, dtype=torch.long))
    assert calls == [(b, k, 2, 36, 36)]  # one CNN pass over the window's B*K stacks, not one per token


@pytest.mark.parametrize("algo,options", [("dt", dict(embed_dim=16, n_layer=1, context_len=4)),
                                          ("bc", dict(hidden_dim=32))])
def test_pixel_heads_train_save_load_act_and_evaluate(algo, options, tmp_path):
    _, data = collect(DOT, "expert:0.3", 6, out=str(tmp_path / "data"), num_envs=3)
    cfg = TrainConfig(dataset="dot", out=str(tmp_path / algo), algo=algo, steps=30, batch_size=16, warmup_steps=0,
                      lr=1e-3, log_every=10, checkpoint_every=30, weight_decay=0.0)
    fit(cfg, model_config(algo, **options), data)
    losses = [json.loads(x)["loss"] for x in (tmp_path / algo / "metrics.jsonl").read_text().splitlines()]
    assert losses[-1] < losses[0]
    config = json.loads((tmp_path / algo / "config.json").read_text())
    assert config["data"]["obs_shape"] == [36, 36] and config["data"]["frame_stack"] == 2
    assert config["model"]["encoder"] == "auto"
    model, again = from_pretrained(str(tmp_path / algo)), from_pretrained(str(tmp_path / algo))
    p1, p2 = make_policy(model, 2), make_policy(again, 2)
    slots = np.arange(2)
    p1.reset(np.array([50.0, 20.0]), slots)
    p2.reset(np.array([50.0, 20.0]), slots)
    rng = np.random.default_rng(0)
    for _ in range(4):
        obs = rng.integers(0, 256, (2, 2, 36, 36), dtype=np.uint8)
        a1, a2 = p1.act(obs, np.ones(2), slots), p2.act(obs, np.ones(2), slots)
        np.testing.assert_array_equal(a1, a2)
        assert a1.shape == (2,) and set(a1.tolist()) <= {0, 1, 2}
    (result,) = evaluate(model, DOT, [50.0], episodes=2, num_envs=2, env_kwargs={"frame_stack": 2})
    assert result["episodes"] == 2 and np.isfinite(result["mean_return"])
    assert "Image observations: stacks of 2 uint8 frames of shape (36, 36)" in model_card_text(config, None, "u/m")
    with pytest.raises(SeqrlError, match=r"observations have shape \(3, 36, 36\), the model's \(2, 36, 36\)"):
        evaluate(model, DOT, [50.0], episodes=1, num_envs=1, env_kwargs={"frame_stack": 3})


def test_bad_image_data_gets_one_line_errors(tmp_path):
    frames, _ = play(frame_stack=2, episodes=2)
    floats = frame_episodes([f.astype(np.float32) for f in frames], 2)
    with pytest.raises(SeqrlError, match=r"episode 0: field 'observations' holds images of per-step shape \(36, 36\) "
                                         "as float32; image observations must be uint8"):
        validate(floats)
    video = frame_episodes([np.zeros((len(f), 2, 3, 36, 36), np.uint8) for f in frames], 2)
    with pytest.raises(SeqrlError, match=r"per-step shape \(2, 3, 36, 36\); seqrl takes a vector"):
        validate(video)
    wrong = frame_episodes([f[:, :30] for f in frames], 2)
    with pytest.raises(SeqrlError, match=r"per-step shape \(30, 36\), expected \(36, 36\): the env's observation "
                                         r"space is \(2, 36, 36\), a stack of 2 frames stored once each"):
        validate(wrong)
    data = frame_episodes(frames, 2)
    for algo, options, message in [("tt", {}, "--algo tt makes one token per observation dimension"),
                                   ("rvs-g", {}, "rvs-g on image observations needs the env's goal vectors"),
                                   ("dt", {"encoder": "linear"}, "--encoder linear takes vector observations")]:
        cfg = TrainConfig(dataset="dot", out=str(tmp_path / algo), algo=algo, steps=1, batch_size=4)
        with pytest.raises(SeqrlError, match=message):
            fit(cfg, model_config(algo, **options), data)
    with pytest.raises(SeqrlError, match="--encoder must be one of auto, linear, nature_cnn"):
        model_config("dt", encoder="resnet")


def test_the_cnn_refuses_vectors():
    from seqrl.models.encoders import state_encoder

    spec = DataSpec(obs_shape=[3], act_dim=1, discrete=False)
    with pytest.raises(SeqrlError, match="--encoder nature_cnn needs image observations; this data has vectors of 3"):
        state_encoder("nature_cnn", spec, 8)
    assert isinstance(state_encoder("auto", spec, 8), torch.nn.Linear)


def test_an_image_dt_is_not_exported_to_transformers():
    from seqrl.models.dt import DecisionTransformer
    from seqrl.models.transformers_dt import check_exportable

    frames, _ = play(frame_stack=2, episodes=2)
    spec = DataSpec.from_episodes(frame_episodes(frames, 2), "dot")
    model = DecisionTransformer(model_config("dt", embed_dim=16, n_layer=1, context_len=4), spec)
    with pytest.raises(SeqrlError, match=r"takes images of shape \(2, 36, 36\) through a CNN"):
        check_exportable(model)


def test_atari_scores_are_human_normalized():
    from seqrl.data.scores import normalized_score, reference_returns

    assert reference_returns("seqrl/Breakout-v0") == (1.7, 30.5)
    assert normalized_score(16.1, *reference_returns("seqrl/Breakout-v0")) == pytest.approx(50.0)  # (16.1-1.7)/28.8
    assert normalized_score(-3.05, *reference_returns("seqrl/Pong-v0")) == pytest.approx(50.0)  # (-3.05+20.7)/35.3


def test_frames_gather_across_runs_without_copying_the_dataset(tmp_path):
    from seqrl.data.episodes import adjacent_runs
    from seqrl.data.windows import Frames

    buffer = np.arange(10 * 36 * 36, dtype=np.uint8).reshape(10, 36, 36)
    other = np.ones((4, 36, 36), np.uint8)
    runs = adjacent_runs([buffer[:3], buffer[3:7], buffer[7:], other])
    assert len(runs) == 2 and np.shares_memory(runs[0], buffer) and runs[0].shape == (10, 36, 36)
    frames = Frames([buffer[:3], buffer[3:7], buffer[7:], other])
    idx = torch.tensor([[13, 0], [9, 10]])
    np.testing.assert_array_equal(frames[idx].numpy(), np.concatenate([buffer, other])[idx.numpy()])
    _, data = collect(DOT, "random", 3, out=str(tmp_path / "dot"), num_envs=3)
    episodes = Episodes.load(tmp_path / "dot")
    assert not episodes.episodes[0]["observations"].flags.writeable  # a view of the memory-mapped Arrow file
    loaded = FlatEpisodes(episodes).observations
    assert np.shares_memory(loaded.runs[0].numpy(), episodes.episodes[0]["observations"])  # and not copied
    np.testing.assert_array_equal(loaded[torch.arange(len(loaded))].numpy(),
                                  np.concatenate([e["observations"] for e in data.episodes]))


def test_the_window_policy_caches_each_steps_embedding_and_acts_as_the_full_window():
    from seqrl.models.dt import DecisionTransformer
    from seqrl.policies.dt import DTWindowPolicy

    frames, _ = play(frame_stack=2, episodes=2)
    spec = DataSpec.from_episodes(frame_episodes(frames, 2), "dot")
    torch.manual_seed(0)
    model = DecisionTransformer(model_config("dt", embed_dim=16, n_layer=2, context_len=3), spec).eval()
    policy = DTWindowPolicy(model, 2)
    slots = np.arange(2)
    policy.reset(np.array([40.0, 10.0]), slots)
    rng = np.random.default_rng(1)
    seen, actions, rewards = [], [], []
    for t in range(5):  # slides past the 3-step window
        obs = rng.integers(0, 256, (2, 2, 36, 36), dtype=np.uint8)
        reward = rng.random(2)
        hidden_before = None if t == 0 else policy.obs.clone()
        a = policy.act(obs, reward, slots)
        seen.append(obs)
        rewards.append(reward if t else np.zeros(2))
        actions.append(a)
        # the same decision from raw frames: the last K steps, returns decremented by the rewards received
        k = min(t + 1, 3)
        window = torch.as_tensor(np.stack(seen[-k:], 1))  # [2, k, 2, 36, 36]
        rtg = np.array([40.0, 10.0]) - np.cumsum(np.stack(rewards), 0)  # [t + 1, 2]
        past = torch.as_tensor(np.stack(actions[-k:], 1))
        past[:, -1] = 0
        logits = model.hidden_states(window, past, torch.as_tensor(rtg[-k:].T, dtype=torch.float32),
                                     torch.arange(t + 1 - k, t + 1).expand(2, -1), torch.ones(2, k, dtype=torch.long),
                                     last_only=True)
        np.testing.assert_array_equal(a, model.env_action(logits[:, -1]).numpy())
        assert hidden_before is None or torch.equal(policy.obs[:, -2], hidden_before[:, -1])  # kept, not recomputed


def test_relabelling_refuses_images():
    from seqrl.diagnostics.relabel import relabel

    frames, _ = play(frame_stack=2, episodes=2)
    with pytest.raises(SeqrlError, match=r"--relabel esper models vector observations; this dataset has images"):
        relabel(frame_episodes(frames, 2), "esper")


def test_bc_learns_state_dependent_actions_from_pixels():
    """BC fits a pixel-dependent action. Its CNN ends in ReLU, the Nature DQN's hidden layer: with tanh there,
    BC on the CarRacing data (lr 1e-3) saturated every feature at +/-1 and predicted the data's mean action in
    every state, which this small case does not reproduce, so the choice is asserted directly."""
    from seqrl.models.rvs import RvSModel

    frames, _ = play(frame_stack=2, episodes=4)
    data = frame_episodes(frames, 2)
    for ep in data.episodes:  # the action is the dot's side: left half -> 2 (right), right half -> 0
        x = np.array([f[18].nonzero()[0].mean() for f in ep["observations"]])
        ep["actions"] = np.where(x < 18, 2, 0)
    spec = DataSpec.from_episodes(data, "dot")
    torch.manual_seed(0)
    model = RvSModel(model_config("bc", hidden_dim=32), spec)
    assert isinstance(model.encoder.output, torch.nn.ReLU)
    flat = FlatEpisodes(data)
    batch = flat.windows(torch.arange(len(flat)), 1)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for _ in range(60):
        loss = model(batch).loss
        opt.zero_grad()
        loss.backward()
        opt.step()
    accuracy = (model.act(batch.observations[:, -1], None) == batch.actions[:, -1]).float().mean()
    assert accuracy > 0.9


def test_minari_export_of_frames_writes_the_envs_stacks(tmp_path, monkeypatch):
    import minari

    from seqrl.data.importers import load_source
    from seqrl.data.sharing import export_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    _, data = collect(DOT, "expert", 2, out=str(tmp_path / "dot"), num_envs=2)
    export_minari(Episodes.load(tmp_path / "dot"), "seqrl/dot/test-v0")
    episode = next(iter(minari.load_dataset("seqrl/dot/test-v0").iterate_episodes()))
    assert episode.observations.shape == (51, 2, 36, 36) and episode.observations.dtype == np.uint8
    back = load_source("seqrl/dot/test-v0")
    for a, b in zip(data.episodes, back.episodes):  # whole stacks come back, as the env gives them
        np.testing.assert_array_equal(b["observations"], stack_frames(a["observations"], 2))
