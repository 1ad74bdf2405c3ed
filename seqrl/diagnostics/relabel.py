"""Relabel returns-to-go so that conditioning on them is not conditioning on luck.

- `expected`: R_t -> an estimate of E[R_t | s_t, a_t] (exact means from counts for one-hot states and
  discrete actions, a small regression network otherwise).
- `esper` (Paster, McIlraith & Ba, "You Can't Count on Luck", 2022): cluster trajectories with an encoder
  trained so that (i) a policy given the cluster predicts the actions well, while (ii) an adversarial
  dynamics model given the cluster cannot predict the environment's outcomes (reward, next state, end)
  better than it can without it; then R_t -> a learned estimate of E[R_t | s_t, cluster], the expected
  return of the behaviour the cluster stands for.

Both return new Episodes with a `returns_to_go` field, which the window sampler uses instead of the
rewards' own returns-to-go.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from seqrl.data.episodes import Episodes
from seqrl.data.targets import returns_to_go
from seqrl.errors import SeqrlError


@dataclass(frozen=True)
class EsperConfig:
    """ESPER's clustering hyperparameters (small: the diagnostics run on a CPU in seconds)."""

    clusters: int = 8
    """Number of clusters K."""
    hidden: int = 128
    """Width of the encoder, policy, adversary and return networks."""
    adversary_weight: float = 1.0
    """beta: how hard the encoder pushes the dynamics adversary's loss up."""
    steps: int = 1500
    """Optimizer steps of the clustering stage (the return predictor gets the same)."""
    batch_episodes: int = 64
    """Episodes per batch."""
    lr: float = 1e-3
    """Adam learning rate."""
    temperature: float = 1.0
    """Gumbel-softmax temperature of the cluster assignment."""
    adversary_steps: int = 3
    """Adversary updates per encoder update (a stronger adversary catches outcome-coding clusters sooner)."""


def _padded(data: Episodes) -> dict[str, torch.Tensor]:
    """Episodes as padded tensors [E, T, ...] with the outcome of each step (reward, next state, end)."""
    eps = data.episodes
    t_max = int(data.lengths.max())
    e = len(eps)
    d = eps[0]["observations"].shape[1]
    discrete = data.discrete
    n_act = int(max(int(ep["actions"].max()) for ep in eps) + 1) if discrete else eps[0]["actions"].shape[1]
    obs = torch.zeros(e, t_max, d)
    nxt = torch.zeros(e, t_max, d)
    act = torch.zeros(e, t_max, n_act)
    rew = torch.zeros(e, t_max)
    end = torch.zeros(e, t_max)
    rtg = torch.zeros(e, t_max)
    mask = torch.zeros(e, t_max)
    for i, ep in enumerate(eps):
        n = len(ep["rewards"])
        o = torch.from_numpy(ep["observations"])
        obs[i, :n] = o
        nxt[i, : n - 1] = o[1:]
        a = torch.from_numpy(np.asarray(ep["actions"]))
        act[i, :n] = F.one_hot(a.long(), n_act).float() if discrete else a.float()
        rew[i, :n] = torch.from_numpy(ep["rewards"])
        end[i, n - 1] = float(ep["terminations"][-1])
        rtg[i, :n] = torch.from_numpy(returns_to_go(ep["rewards"]).astype(np.float32))
        mask[i, :n] = 1
    return {"obs": obs, "next": nxt, "act": act, "rew": rew, "end": end, "rtg": rtg, "mask": mask,
            "discrete": torch.tensor(discrete)}


def _standardize(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[E, T, F] -> zero mean, unit std per feature over valid steps; constant features only centred."""
    valid = x[mask.bool()]
    std = valid.std(0)
    return (x - valid.mean(0)) / torch.where(std > 1e-6, std, torch.ones_like(std)) * mask[..., None]


def _mlp(inp: int, out: int, hidden: int) -> nn.Module:
    return nn.Sequential(nn.Linear(inp, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, out))


def _with_rtg(data: Episodes, rtg: np.ndarray, how: str) -> Episodes:
    """A copy of `data` whose episodes carry relabelled returns-to-go (rtg [E, T] padded)."""
    eps = [{**ep, "returns_to_go": rtg[i, : len(ep["rewards"])].astype(np.float32)}
           for i, ep in enumerate(data.episodes)]
    return Episodes(eps, {**data.metadata, "relabel": how})


def is_tabular(data: Episodes) -> bool:
    """One-hot observations and discrete actions: expectations can be counted exactly."""
    obs = np.concatenate([e["observations"] for e in data.episodes])
    return data.discrete and bool(np.all((obs == 0) | (obs == 1)) and np.all(obs.sum(1) == 1))


def expected_returns(data: Episodes, seed: int = 0, steps: int = 1500) -> np.ndarray:
    """E[R_t | s_t, a_t] for every step, padded [E, T]: counts where tabular, else a regression net."""
    p = _padded(data)
    m = p["mask"].bool()
    if is_tabular(data):
        key = p["obs"].argmax(-1) * p["act"].shape[-1] + p["act"].argmax(-1)  # [E, T]
        k, r = key[m], p["rtg"][m]
        sums = torch.zeros(int(key.max()) + 1).index_add_(0, k, r)
        counts = torch.zeros(int(key.max()) + 1).index_add_(0, k, torch.ones_like(r))
        return (sums / counts.clamp(min=1))[key].mul(p["mask"]).numpy()
    torch.manual_seed(seed)
    x = _standardize(torch.cat([p["obs"], p["act"]], -1), p["mask"])[m]
    y = p["rtg"][m]
    scale = y.abs().mean().clamp(min=1e-6)
    net = _mlp(x.shape[1], 1, 128)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        i = torch.randint(len(x), (min(1024, len(x)),), generator=g)
        loss = F.mse_loss(net(x[i]).squeeze(-1), y[i] / scale)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        out = torch.zeros_like(p["rtg"])
        out[m] = net(x).squeeze(-1) * scale
    return out.numpy()


def relabel_expected(data: Episodes, seed: int = 0) -> Episodes:
    return _with_rtg(data, expected_returns(data, seed), "expected")


class Esper(nn.Module):
    """The three networks of ESPER's clustering stage and its return predictor."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: EsperConfig):
        super().__init__()
        out_dim = 1 + obs_dim + 1  # reward, next state, end
        self.cfg = cfg
        self.encoder = _mlp(obs_dim + act_dim + out_dim, cfg.hidden, cfg.hidden)
        self.to_logits = nn.Linear(cfg.hidden, cfg.clusters)
        self.policy = _mlp(obs_dim + cfg.clusters, act_dim, cfg.hidden)
        self.adversary = _mlp(obs_dim + act_dim + cfg.clusters, out_dim, cfg.hidden)
        self.returns = _mlp(obs_dim + cfg.clusters, 1, cfg.hidden)

    def cluster_logits(self, step_inputs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """[B, T, F] per-step (s, a, outcome), [B, T] mask -> [B, K]: one assignment per trajectory."""
        h = self.encoder(step_inputs) * mask[..., None]
        return self.to_logits(h.sum(1) / mask.sum(1, keepdim=True).clamp(min=1))


def esper_clusters(data: Episodes, cfg: EsperConfig = EsperConfig(), seed: int = 0) -> tuple[np.ndarray, Esper, dict]:
    """Train the clustering stage; returns each episode's cluster [E], the model, and the padded tensors."""
    torch.manual_seed(seed)
    p = _padded(data)
    obs, act = p["obs"], p["act"]
    outcome = torch.cat([p["rew"][..., None], p["next"], p["end"][..., None]], -1)
    obs_n = _standardize(obs, p["mask"])
    outcome_n = _standardize(outcome, p["mask"])
    step_in = torch.cat([obs_n, act, outcome_n], -1)
    model = Esper(obs.shape[-1], act.shape[-1], cfg)
    enc_params = [*model.encoder.parameters(), *model.to_logits.parameters(), *model.policy.parameters()]
    opt = torch.optim.Adam(enc_params, lr=cfg.lr)
    opt_adv = torch.optim.Adam(model.adversary.parameters(), lr=cfg.lr)
    g = torch.Generator().manual_seed(seed)
    discrete = bool(p["discrete"])
    for _ in range(cfg.steps):
        i = torch.randint(len(obs), (min(cfg.batch_episodes, len(obs)),), generator=g)
        m = p["mask"][i]
        c = F.gumbel_softmax(model.cluster_logits(step_in[i], m), tau=cfg.temperature, hard=True)  # [B, K] one-hot
        c_t = c[:, None].expand(-1, obs.shape[1], -1)
        pol = model.policy(torch.cat([obs_n[i], c_t], -1))
        if discrete:
            act_loss = (F.cross_entropy(pol.flatten(0, 1), act[i].argmax(-1).flatten(), reduction="none")
                        * m.flatten()).sum() / m.sum()
        else:
            act_loss = (((pol - act[i]) ** 2).mean(-1) * m).sum() / m.sum()

        def adv_loss(clusters: torch.Tensor) -> torch.Tensor:
            pred = model.adversary(torch.cat([obs_n[i], act[i], clusters], -1))
            return (((pred - outcome_n[i]) ** 2).mean(-1) * m).sum() / m.sum()

        # adversary: predict the outcome from (s, a, cluster) as well as it can
        for _ in range(cfg.adversary_steps):
            loss_adv = adv_loss(c_t.detach())
            opt_adv.zero_grad()
            loss_adv.backward()
            opt_adv.step()
        # encoder + policy: actions from the cluster, while making the cluster useless to the adversary
        loss = act_loss - cfg.adversary_weight * adv_loss(c_t)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        clusters = model.cluster_logits(step_in, p["mask"]).argmax(-1)
    p["obs_n"] = obs_n
    return clusters.numpy(), model, p


def relabel_esper(data: Episodes, cfg: EsperConfig = EsperConfig(), seed: int = 0) -> tuple[Episodes, np.ndarray]:
    """ESPER relabelling; also returns each episode's cluster."""
    clusters, model, p = esper_clusters(data, cfg, seed)
    c = F.one_hot(torch.from_numpy(clusters), cfg.clusters).float()[:, None].expand(-1, p["obs"].shape[1], -1)
    x = torch.cat([p["obs_n"], c], -1)
    m = p["mask"].bool()
    y = p["rtg"]
    scale = y[m].abs().mean().clamp(min=1e-6)
    opt = torch.optim.Adam(model.returns.parameters(), lr=cfg.lr)
    g = torch.Generator().manual_seed(seed + 1)
    xs, ys = x[m], y[m] / scale
    for _ in range(cfg.steps):
        i = torch.randint(len(xs), (min(1024, len(xs)),), generator=g)
        loss = F.mse_loss(model.returns(xs[i]).squeeze(-1), ys[i])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        rtg = (model.returns(x).squeeze(-1) * scale * p["mask"]).numpy()
    return _with_rtg(data, rtg, "esper"), clusters


def relabel(data: Episodes, method: str, seed: int = 0) -> Episodes:
    """Episodes with returns-to-go relabelled by `method` (expected | esper); vector observations only."""
    if data.episodes[0]["observations"].ndim > 2:
        raise SeqrlError(f"--relabel {method} models vector observations; this dataset has images of shape "
                         f"{data.episodes[0]['observations'].shape[1:]}")
    if method == "expected":
        return relabel_expected(data, seed)
    if method == "esper":
        return relabel_esper(data, seed=seed)[0]
    raise ValueError(method)


def outcome_independence(clusters: np.ndarray, outcome: np.ndarray, actions: np.ndarray) -> float:
    """Largest |P(outcome | cluster, action) - P(outcome | action)| over clusters and actions (tabular).

    0 means the clusters carry no information about the chance outcome beyond the action taken.
    """
    worst = 0.0
    for a in np.unique(actions):
        sel = actions == a
        base = np.mean(outcome[sel])
        for c in np.unique(clusters[sel]):
            cs = sel & (clusters == c)
            if cs.sum() >= 20:
                worst = max(worst, abs(float(np.mean(outcome[cs])) - float(base)))
    return worst


def luck_analysis(data: Episodes, expected: Optional[np.ndarray] = None, top_quantile: float = 0.9) -> dict:
    """How much of the return-to-go is chance: variance shares, lucky top trajectories, over-represented actions."""
    p = _padded(data)
    exp = expected if expected is not None else expected_returns(data)
    m = p["mask"].bool().numpy()
    rtg = p["rtg"].numpy()
    total_var = float(np.var(rtg[m]))
    chance_var = float(np.mean((rtg[m] - exp[m]) ** 2))
    returns = data.returns
    cut = float(np.quantile(returns, top_quantile))
    top = returns > cut if (returns > cut).any() else returns >= cut  # ties at the quantile don't count as "top"
    g0 = rtg[:, 0]
    lucky = float(np.mean(g0[top] > exp[top, 0] + 1e-6)) if top.any() else 0.0
    out = {"chance_share_of_rtg_variance": chance_var / total_var if total_var > 0 else 0.0,
           "top_return_threshold": cut, "top_episodes": int(top.sum()),
           "top_share_above_expectation": lucky}
    if data.discrete:
        acts = np.concatenate([e["actions"] for e in data.episodes]).astype(int)
        top_acts = np.concatenate([e["actions"] for e, t in zip(data.episodes, top) if t]).astype(int)
        n = int(acts.max()) + 1
        all_freq = np.bincount(acts, minlength=n) / len(acts)
        top_freq = np.bincount(top_acts, minlength=n) / max(1, len(top_acts))
        out["action_share_all"] = all_freq.tolist()
        out["action_share_top"] = top_freq.tolist()
        out["most_over_represented_action"] = int(np.argmax(top_freq / np.maximum(all_freq, 1e-9)))
    return out
