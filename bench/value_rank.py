"""Can the model's value rank what the search compares? Two checks, printed, plotted and written as JSON.

1. **Held-out windows.** Teacher-forced on the validation episodes the model was not trained on (its manifest's
   split), the expected value token at a window's current step against the true value: the target the model
   was trained on, and the Trajectory Transformer's V_t (discount 0.99, r_t excluded). Spearman's rank
   correlation over all windows, and among windows at 100 <= t < 900 only, where the time left cannot stand in
   for the value; and how much of the trained target's variance the time left alone explains.
2. **Candidate first actions at real states.** At states of real 2-halfcheetah episodes played greedily by the
   model, several candidate joint actions (the model's greedy action and perturbations of it) are each scored
   as the search scores a first step (each agent's predicted reward plus discounted value, summed over the
   agents; teacher-forced, ``horizon 0``), and each is played from a copy of the MuJoCo state, continued by the
   behaviour policy's mean actions for ``--rollout`` steps (discounted by the model's discount). Spearman's
   correlation between scores and those returns, per state; its mean and spread over states.

    python bench/value_rank.py --model runs/hc --dataset data/hc-medium-1000.h5 --plot value_rank.png

A model whose value ranks candidates scores near 1 in both; near 0 the search cannot tell actions apart.

``--probe-steps N`` adds a ceiling for both checks: an MLP critic trained for N steps, by regression on the model's
own training split, from every agent's current observation and action to the trained value target. Where the
probe ranks and the model does not, the model's value is under-trained; where neither ranks, the data's values
cannot be told apart from the state and action, and no value-guided search on this data can beat its mean action.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch
from scipy.stats import spearmanr

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from comat_core.artifact import LoadedModel, load_artifact
from comat_core.data.build import policy_actor
from comat_core.data.dataset import MultiAgentDataset
from comat_core.envs import make_env
from comat_core.envs.policies import load_shipped_policy
from comat_core.episode import AgentState
from comat_core.hardware import describe
from comat_core.planning.planner import Planner, PlannerConfig
from comat_core.planning.sampling import expectation
from comat_core.planning.settings import ValueSpec
from comat_core.tokenizer import dataset_columns
from comat_core.training.train import split_episodes


def expected_columns(loaded: LoadedModel, logits: torch.Tensor, t_col: int) -> torch.Tensor:
    """From full-window logits (B, A, L, V), the expectation of column ``t_col`` at each window's current step,
    (B, A)."""
    cfg = loaded.config
    pos = cfg.context_len * cfg.transition_dim + t_col  # the token's position; logits at pos - 1 predict it
    centers = np.zeros((cfg.n_agents, cfg.vocab_size))
    centers[:, : loaded.tokenizer.n_bins] = loaded.tokenizer.centers[:, t_col]
    c = torch.as_tensor(centers, dtype=torch.float32)
    b = logits.shape[0]
    out = [expectation(logits[:, i, pos - 1], c[i].expand(b, -1)) for i in range(cfg.n_agents)]
    return torch.stack(out, dim=1)


def windows(loaded: LoadedModel, columns: np.ndarray, ends_at: np.ndarray, t_index: np.ndarray, start_of: np.ndarray
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Tokenized windows (B, A, L) with their step validity (B, S), current step at ``t_index``; the future steps
    repeat the current one (causality: nothing before the current step's value token reads them)."""
    cfg = loaded.config
    offsets = np.arange(-cfg.context_len, cfg.horizon + 1)
    steps = t_index[:, None] + offsets
    valid = (steps >= start_of[:, None]) & (steps < ends_at[:, None])
    steps = np.clip(steps, start_of[:, None], t_index[:, None])
    tok = loaded.tokenizer.encode(columns[steps])  # (B, S, A, C)
    tok = np.where(valid[:, :, None, None], tok, 0)
    b, s, a, c = tok.shape
    tokens = torch.as_tensor(tok.transpose(0, 2, 1, 3).reshape(b, a, s * c), dtype=torch.long)
    valid[:, cfg.context_len:] = True
    return tokens, torch.as_tensor(valid)


@torch.inference_mode()
def held_out(loaded: LoadedModel, data: MultiAgentDataset, n: int, seed: int, probe_steps: int = 0
             ) -> tuple[dict[str, Any], Critic | None]:
    value = ValueSpec.of(loaded.manifest)
    train = loaded.manifest.get("train_config") or {}
    starts, ends = data.episode_bounds()
    _, val_ep = split_episodes(len(starts), float(train.get("val_fraction", 0.1)), int(train.get("seed", 0)))
    if len(val_ep) == 0:
        val_ep = np.arange(len(starts))[-max(1, len(starts) // 10):]
    own = data.values(value.target, value.discount)
    tt = data.values("discounted", 0.99)
    columns = dataset_columns(data.observations, data.actions, data.rewards, own)
    rng = np.random.default_rng(seed)
    ep = rng.choice(val_ep, n)
    t_index = starts[ep] + (rng.random(n) * (ends[ep] - starts[ep])).astype(np.int64)
    preds, rewards = [], []
    c = loaded.config.transition_dim
    for chunk in np.array_split(np.arange(n), max(1, n // 256)):
        tokens, valid = windows(loaded, columns, ends[ep[chunk]], t_index[chunk], starts[ep[chunk]])
        logits, _ = loaded.model(tokens, valid)
        preds.append(expected_columns(loaded, logits, c - 1).mean(dim=1).numpy())
        rewards.append(expected_columns(loaded, logits, c - 2).mean(dim=1).numpy())
    pred, reward = np.concatenate(preds), np.concatenate(rewards)
    t_in = t_index - starts[ep]
    mid = (t_in >= 100) & (t_in < 900)
    left = (ends[ep] - t_index).astype(np.float64)
    fit = np.polyfit(left, own[t_index], 1)
    resid = own[t_index] - np.polyval(fit, left)
    critic, probe = None, {}
    if probe_steps > 0:
        train_ep = np.setdiff1d(np.arange(len(starts)), val_ep)
        train_steps = np.concatenate([np.arange(starts[e], ends[e]) for e in train_ep])
        critic = Critic(data, own, train_steps, probe_steps, seed)
        q = critic(data.observations[t_index], data.actions[t_index])
        probe = {"probe_steps": probe_steps,
                 "probe_spearman_trained_target": float(spearmanr(q, own[t_index]).statistic),
                 "probe_spearman_trained_target_t100_900": float(spearmanr(q[mid], own[t_index][mid]).statistic),
                 "probe_value_std": float(q.std())}
    return {
        "windows": int(n), "value_target": value.target, "discount": value.discount,
        "spearman_trained_target": float(spearmanr(pred, own[t_index]).statistic),
        "spearman_trained_target_t100_900": float(spearmanr(pred[mid], own[t_index][mid]).statistic),
        "spearman_tt_value": float(spearmanr(pred, tt[t_index]).statistic),
        "spearman_tt_value_t100_900": float(spearmanr(pred[mid], tt[t_index][mid]).statistic),
        "time_left_explains": float(1.0 - resid.var() / max(own[t_index].var(), 1e-12)),
        "spearman_reward": float(spearmanr(reward, data.rewards[t_index]).statistic),
        "value_std_predicted": float(pred.std()), "value_std_true": float(own[t_index].std()),
        "value_std_true_t100_900": float(own[t_index][mid].std()),
        "predicted": pred.tolist()[:2000], "true": own[t_index].tolist()[:2000], **probe,
    }, critic


class Critic:
    """An MLP from every agent's observation and action at a step to the (standardized) value target."""

    def __init__(self, data: MultiAgentDataset, target: np.ndarray, train_steps: np.ndarray, steps: int,
                 seed: int = 0) -> None:
        with torch.inference_mode(False), torch.enable_grad():  # the held-out check runs in inference mode
            self._fit(data, target, train_steps, steps, seed)

    def _fit(self, data: MultiAgentDataset, target: np.ndarray, train_steps: np.ndarray, steps: int, seed: int
             ) -> None:
        x = self.features(data.observations[train_steps], data.actions[train_steps])
        self.mean, self.std = x.mean(0), x.std(0) + 1e-6
        y = target[train_steps]
        self.y_mean, self.y_std = float(y.mean()), float(y.std() + 1e-6)
        torch.manual_seed(seed)
        self.net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 256),
                                       torch.nn.ReLU(), torch.nn.Linear(256, 1))
        opt = torch.optim.Adam(self.net.parameters(), lr=1e-3)
        xt = torch.as_tensor((x - self.mean) / self.std, dtype=torch.float32)
        yt = torch.as_tensor((y - self.y_mean) / self.y_std, dtype=torch.float32)
        rng = np.random.default_rng(seed)
        for _ in range(steps):
            i = torch.as_tensor(rng.integers(0, len(xt), 1024))
            loss = torch.nn.functional.mse_loss(self.net(xt[i]).squeeze(-1), yt[i])
            opt.zero_grad()
            loss.backward()
            opt.step()

    @staticmethod
    def features(obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        n = obs.shape[0]
        return np.concatenate([obs.reshape(n, -1), actions.reshape(n, -1)], axis=1).astype(np.float32)

    @torch.inference_mode()
    def __call__(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        x = torch.as_tensor((self.features(obs, actions) - self.mean) / self.std, dtype=torch.float32)
        return self.net(x).squeeze(-1).numpy() * self.y_std + self.y_mean


def history_tokens(loaded: LoadedModel, states: list[AgentState], actions: np.ndarray) -> tuple[torch.Tensor,
                                                                                                  torch.Tensor]:
    """One window per candidate: each agent's history, its current observation and the candidate's action
    (reward and value columns 0: only their predictions are read), (K, A, L) and (K, S)."""
    cfg = loaded.config
    k = actions.shape[0]
    obs_dim = loaded.obs_dim  # full observations: the tokenizer drops the constant columns itself
    a, c, tp = cfg.n_agents, obs_dim + cfg.act_dim + 2, cfg.context_len
    cols = np.zeros((k, cfg.window_steps, a, c))
    valid = np.ones((k, cfg.window_steps), bool)
    for i, st in enumerate(states):
        h = len(st.history_rewards)
        hist = np.concatenate([np.asarray(st.history_observations).reshape(h, -1),
                               np.asarray(st.history_actions).reshape(h, -1),
                               np.asarray(st.history_rewards).reshape(h, 1), np.zeros((h, 1))], axis=1)
        cols[:, tp - h: tp, i] = hist
        valid[:, : tp - h] = False
        cols[:, tp:, i, :obs_dim] = st.observation
        cols[:, tp:, i, obs_dim: obs_dim + cfg.act_dim] = actions[:, None, i]
    tok = loaded.tokenizer.encode(cols)
    tok = np.where(valid[:, :, None, None], tok, 0)
    tokens = torch.as_tensor(tok.transpose(0, 2, 1, 3).reshape(k, a, -1), dtype=torch.long)
    return tokens, torch.as_tensor(valid)


@torch.inference_mode()
def first_step_scores(loaded: LoadedModel, states: list[AgentState], actions: np.ndarray) -> np.ndarray:
    """The search's first-step score of each candidate joint action (K,): per agent, the expected reward after the
    action, then the expected value after the argmax reward token, combined as the planner does; summed."""
    cfg = loaded.config
    value = ValueSpec.of(loaded.manifest)
    tokens, valid = history_tokens(loaded, states, actions)
    rew_col, val_col = cfg.transition_dim - 2, cfg.transition_dim - 1
    logits, _ = loaded.model(tokens, valid)
    pos_r = cfg.context_len * cfg.transition_dim + rew_col
    reward = expected_columns(loaded, logits, rew_col)  # read before the reward token: unchanged by it
    tokens[:, :, pos_r] = logits[:, :, pos_r - 1].argmax(dim=-1)  # the search's reward token
    logits, _ = loaded.model(tokens, valid)
    v = expected_columns(loaded, logits, val_col)
    score = reward + value.discount * v if value.target == "discounted" else v
    return score.sum(dim=1).numpy()


def candidates_at_states(loaded: LoadedModel, seeds: list[int], n_states: int, n_candidates: int, rollout: int,
                         noise: float, policy_name: str, critic: Critic | None = None) -> dict[str, Any]:
    planner = Planner(loaded)
    value = ValueSpec.of(loaded.manifest)
    discount = value.discount
    actor = policy_actor(load_shipped_policy(policy_name), stochastic=False)
    env, probe = make_env("2-halfcheetah"), make_env("2-halfcheetah")
    limit = env.episode_limit
    at = np.linspace(20, limit - rollout - 20, max(1, n_states // len(seeds))).astype(int)
    rng = np.random.default_rng(0)
    per_state, spread, per_state_probe = [], [], []
    cfg = PlannerConfig(mode="greedy")
    spec = env.spec
    for seed in seeds:
        obs = env.reset(seed=seed)
        hist: list[list[tuple[np.ndarray, np.ndarray, float]]] = [[] for _ in range(spec.n_agents)]
        for t in range(int(at[-1]) + 1):
            states = [AgentState(obs[i], np.array([h[0] for h in hist[i]], np.float32).reshape(-1, spec.obs_dim),
                                 np.array([h[1] for h in hist[i]], np.float32).reshape(-1, spec.act_dim),
                                 np.array([h[2] for h in hist[i]], np.float32), None)
                      for i in range(spec.n_agents)]
            greedy = np.array([a.action for a in planner.plan([states], cfg)[0].agents], np.float32)
            if t in at:
                cands = np.concatenate([greedy[None], np.clip(
                    greedy[None] + noise * rng.standard_normal((n_candidates - 1, *greedy.shape)), -1, 1)])
                scores = first_step_scores(loaded, states, cands.astype(np.float32))
                raw = env._raw.single_agent_env.unwrapped  # type: ignore[attr-defined]
                qpos, qvel = raw.data.qpos.copy(), raw.data.qvel.copy()
                returns = []
                for cand in cands:
                    probe.reset(seed=seed)
                    probe._raw.single_agent_env.unwrapped.set_state(qpos, qvel)  # type: ignore[attr-defined]
                    total, out = 0.0, probe.step(cand.astype(np.float32))
                    total += out.reward
                    for k in range(1, rollout):
                        out = probe.step(actor(probe, rng))
                        total += discount**k * out.reward
                    returns.append(total)
                per_state.append(float(spearmanr(scores, returns).statistic))
                spread.append({"t": int(t), "seed": seed, "scores": scores.tolist(), "returns": returns})
                if critic is not None:
                    obs_k = np.repeat(np.stack([st.observation for st in states])[None], len(cands), axis=0)
                    q = critic(obs_k, cands)
                    per_state_probe.append(float(spearmanr(q, returns).statistic))
                    spread[-1]["probe"] = q.tolist()
            out = env.step(greedy)
            for i in range(spec.n_agents):
                hist[i] = (hist[i] + [(obs[i], greedy[i], out.reward)])[-planner.history_len:]
            obs = out.observations
    env.close()
    probe.close()
    valid = [r for r in per_state if np.isfinite(r)]
    out: dict[str, Any] = {"states": len(per_state), "candidates": n_candidates, "rollout": rollout, "noise": noise,
                           "spearman_mean": float(np.mean(valid)) if valid else float("nan"),
                           "spearman_std": float(np.std(valid)) if valid else float("nan"), "per_state": spread}
    if critic is not None:
        ok = [r for r in per_state_probe if np.isfinite(r)]
        out["probe_spearman_mean"] = float(np.mean(ok)) if ok else float("nan")
        out["probe_spearman_std"] = float(np.std(ok)) if ok else float("nan")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--model", required=True, type=Path, help="artifact directory")
    p.add_argument("--dataset", type=Path, help="the dataset the model was trained on (check 1; skipped without)")
    p.add_argument("--windows", type=int, default=4000, help="held-out windows for check 1")
    p.add_argument("--seeds", type=int, nargs="+", default=[10_000, 10_001], help="episodes for check 2")
    p.add_argument("--states", type=int, default=16, help="states for check 2, spread over the episodes")
    p.add_argument("--candidates", type=int, default=8, help="candidate joint actions per state")
    p.add_argument("--noise", type=float, default=0.2, help="std of the perturbations of the greedy action")
    p.add_argument("--rollout", type=int, default=100, help="steps each candidate is played for")
    p.add_argument("--policy", default="2-halfcheetah-medium", help="the behaviour policy that continues a rollout")
    p.add_argument("--probe-steps", type=int, default=0,
                   help="train an MLP critic for this many steps on the training split, as a ceiling (0: none)")
    p.add_argument("--out", type=Path, default=Path("bench/results/value_rank.json"))
    p.add_argument("--plot", type=Path, help="write a PNG: predicted against true value, and scores against returns")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    loaded = load_artifact(args.model)
    result: dict[str, Any] = {"cpu": describe(), "model": str(args.model)}
    critic = None
    if args.dataset is not None:
        result["held_out"], critic = held_out(loaded, MultiAgentDataset.load(args.dataset), args.windows, seed=0,
                                              probe_steps=args.probe_steps)
        h = result["held_out"]
        print(f"held-out windows ({h['windows']}, value '{h['value_target']}', discount {h['discount']}): "
              f"Spearman {h['spearman_trained_target']:.3f} against the trained target "
              f"({h['spearman_trained_target_t100_900']:.3f} at 100 <= t < 900), {h['spearman_tt_value']:.3f} "
              f"against TT's V ({h['spearman_tt_value_t100_900']:.3f}); the time left explains "
              f"{100 * h['time_left_explains']:.1f}% of the trained target; predicted values spread "
              f"{h['value_std_predicted']:.1f} (std) where the true ones spread {h['value_std_true']:.1f}; the "
              f"predicted reward ranks the true one at {h['spearman_reward']:.3f}")
        if critic is not None:
            print(f"  MLP critic probe ({h['probe_steps']} steps on the training split): Spearman "
                  f"{h['probe_spearman_trained_target']:.3f} ({h['probe_spearman_trained_target_t100_900']:.3f} at "
                  f"100 <= t < 900), predicted spread {h['probe_value_std']:.1f}")
    if args.states > 0:
        c = candidates_at_states(loaded, args.seeds, args.states, args.candidates, args.rollout, args.noise,
                                 args.policy, critic)
        result["candidates"] = c
        print(f"candidate first actions ({c['states']} states x {c['candidates']}, noise {c['noise']}, rollout "
              f"{c['rollout']}): Spearman of the search's scores with the returns they lead to "
              f"{c['spearman_mean']:.3f} ± {c['spearman_std']:.3f}")
        if critic is not None:
            print(f"  MLP critic probe on the same candidates: {c['probe_spearman_mean']:.3f} ± "
                  f"{c['probe_spearman_std']:.3f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    if args.plot is not None:
        plot(result, args.plot)
    return 0


def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [k for k in ("held_out", "candidates") if k in result]
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4.5), squeeze=False)
    ax = dict(zip(panels, axes[0], strict=True))
    if "held_out" in result:
        h = result["held_out"]
        ax["held_out"].scatter(h["true"], h["predicted"], s=3, alpha=0.4)
        ax["held_out"].set(xlabel="true value (trained target)", ylabel="predicted value",
                    title=f"held-out windows: Spearman {h['spearman_trained_target']:.2f}")
    if "candidates" in result:
        for s in result["candidates"]["per_state"]:
            r, sc = np.asarray(s["returns"]), np.asarray(s["scores"])
            z_r, z_s = (r - r.mean()) / (r.std() + 1e-9), (sc - sc.mean()) / (sc.std() + 1e-9)
            ax["candidates"].plot(z_r, z_s, ".", alpha=0.6)
        ax["candidates"].set(xlabel="return the candidate leads to (standardized per state)",
                    ylabel="search score (standardized per state)",
                    title=f"candidates: mean Spearman {result['candidates']['spearman_mean']:.2f}")
    fig.suptitle(result["model"])
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    raise SystemExit(main())
