"""Train a small policy in Python on pfmarl's vector env: REINFORCE, numpy only.

One linear softmax policy shared by all agents reads each agent's observation
(the filtered one by default: the exact observation of the particle filter's
estimate) and its valid-action mask, and is trained by REINFORCE with a running
baseline on whole episodes of a vector of envs. It is a worked example of the
interface (shapes, masks, next-step autoreset), not a strong learner.

    python python/examples/reinforce.py --iterations 60 --condition filtered
"""

from __future__ import annotations

import argparse

import numpy as np

import pfmarl


def features(obs: np.ndarray, mask: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Per agent: the observation scaled to about [-1, 1], the mask, and a bias."""
    bias = np.ones(obs.shape[:-1] + (1,), dtype=np.float32)
    return np.concatenate([obs / scale, mask.astype(np.float32), bias], axis=-1)


def policy(theta: np.ndarray, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Action probabilities: softmax of x @ theta over the valid actions."""
    logits = x @ theta
    logits = np.where(mask, logits, -np.inf)
    logits -= logits.max(axis=-1, keepdims=True)
    p = np.exp(logits)
    return p / p.sum(axis=-1, keepdims=True)


def run_episodes(venv, theta, rng, learn=False, lr=0.2, baseline=0.0):
    """One episode of every env (all start together after reset, so they end together
    or are held until the slowest ends); returns the mean team return and, when
    learning, the updated parameters and baseline."""
    scale = np.maximum(np.abs(venv.single_observation_space.high[0]), 1.0)
    obs, info = venv.reset()
    mask = info["action_mask"]
    live = np.ones(venv.num_envs, bool)
    returns = np.zeros(venv.num_envs)
    trace = []  # (features, actions, probabilities, live) per step
    while live.any():
        x = features(obs, mask, scale)
        p = policy(theta, x, mask)
        u = rng.random(p.shape[:-1] + (1,))
        actions = (p.cumsum(axis=-1) < u).sum(axis=-1).clip(0, venv.n_actions - 1)
        if learn:
            trace.append((x, actions, p, live.copy()))
        obs, rewards, term, trunc, info = venv.step(actions)
        mask = info["action_mask"]
        returns += np.where(live, rewards.sum(axis=1), 0.0)
        live &= ~(term | trunc)
    if not learn:
        return returns.mean()
    advantage = returns - baseline
    grad = np.zeros_like(theta)
    for x, actions, p, was_live in trace:
        onehot = np.eye(venv.n_actions)[actions]
        # d log pi(a|x) / d theta = x^T (onehot - p), weighted by the episode's advantage.
        weight = (advantage * was_live)[:, None, None]
        grad += np.einsum("bnf,bna->fa", x * weight, onehot - p)
    theta = theta + lr * grad / (venv.num_envs * venv.n_agents)
    baseline = 0.9 * baseline + 0.1 * returns.mean()
    return returns.mean(), theta, baseline


def train(env_id="Foraging-8x8-2p-1f-v3", iterations=60, num_envs=32, condition="filtered",
          noise_sigma=0.5, particles=256, seed=0, lr=0.2):
    """Trains the policy; returns (theta, learning curve of mean team returns)."""
    venv = pfmarl.vector_env(env_id, num_envs, condition=condition, noise_sigma=noise_sigma,
                             particles=particles, seed=seed)
    venv.reset(seed=seed)
    rng = np.random.default_rng(seed)
    n_features = venv.obs_dim + venv.n_actions + 1
    theta = np.zeros((n_features, venv.n_actions))
    baseline, curve = 0.0, []
    for _ in range(iterations):
        mean, theta, baseline = run_episodes(venv, theta, rng, learn=True, lr=lr, baseline=baseline)
        curve.append(mean)
    return theta, curve


def evaluate(theta, env_id="Foraging-8x8-2p-1f-v3", episodes=4, num_envs=32, condition="filtered",
             noise_sigma=0.5, particles=256, seed=10**6):
    """Mean team return of `theta` (zeros = uniform over valid actions) on held seeds."""
    venv = pfmarl.vector_env(env_id, num_envs, condition=condition, noise_sigma=noise_sigma,
                             particles=particles, seed=seed)
    venv.reset(seed=seed)
    rng = np.random.default_rng(seed)
    return float(np.mean([run_episodes(venv, theta, rng) for _ in range(episodes)]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="Foraging-8x8-2p-1f-v3")
    ap.add_argument("--iterations", type=int, default=60)
    ap.add_argument("--envs", type=int, default=32)
    ap.add_argument("--condition", default="filtered", choices=["oracle", "noisy", "filtered", "rounded"])
    ap.add_argument("--noise-sigma", type=float, default=0.5)
    ap.add_argument("--particles", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    common = dict(env_id=args.env, num_envs=args.envs, condition=args.condition,
                  noise_sigma=args.noise_sigma, particles=args.particles)
    theta, curve = train(iterations=args.iterations, seed=args.seed, **common)
    for k in range(0, len(curve), max(1, len(curve) // 10)):
        print(f"iteration {k:4d}: mean team return {curve[k]:.3f}")
    zeros = np.zeros_like(theta)
    print(f"held-out episodes: trained {evaluate(theta, **common):.3f}, "
          f"uniform over valid actions {evaluate(zeros, **common):.3f}")


if __name__ == "__main__":
    main()
