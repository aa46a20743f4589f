"""MAPPO and IPPO for event-driven signal control: the learning algorithm, on arrays.

This module owns the PPO config, the shared-parameter actor, the critic (centralised for MAPPO,
local for IPPO), value normalisation, semi-MDP GAE, the rollout batch, the PPO update, action
sampling, and export of the actor to the numpy artifact of `tsc_ros.policy`. It knows nothing of
SUMO, PettingZoo or ROS: rollout workers hand it each agent's decisions as numpy arrays.

Decisions are events: an intersection acts when the green of its current phase ends, so agents
act at different times and one transition lasts `duration` simulated seconds. Discounting is
therefore gamma ** duration, with gamma given per simulated second.

MAPPO and IPPO differ only in the critic's input: the global state (the same for all agents)
for MAPPO, the agent's own observation for IPPO; both append the agent one-hot. Read it top to
bottom like cleanrl's ppo.py; section comments say what is algorithm and what is plumbing.

Everything is seeded (no global RNG is read): `build_models` initialises from cfg.seed, `act`
samples from a caller's torch.Generator, minibatches are shuffled by `Optimisers.shuffle`. The
networks are tiny, so processes running them should call torch.set_num_threads(1): intra-op
threads only contend (several times slower on a 2-core machine).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

# pad_observation is re-exported: rollouts pad with the very helper the controller nodes use.
from tsc_ros.policy import FORMAT_VERSION, NumpyActor, layer_shapes, pad_observation, save_artifact

__all__ = [
    "PPOConfig", "Actor", "Critic", "ValueNorm", "Optimisers", "build_models", "critic_input",
    "semi_mdp_gae", "AgentTransitions", "RolloutBatch", "merge_trajectories", "act",
    "evaluate_values", "ppo_update", "masked_log_softmax", "actor_weights", "export_actor", "pad_observation",
]

ALGOS = ("mappo", "ippo")


# =============================================================================================
# Config (plumbing)
# =============================================================================================

@dataclass(frozen=True)
class PPOConfig:
    """Hyperparameters of one MAPPO/IPPO run. `PPOConfig(**mapping)` refuses unknown keys."""

    algo: str = "mappo"
    """"mappo": the critic sees the global state; "ippo": the agent's own observation."""
    gamma: float = 0.99
    """Discount per simulated second; a transition of tau seconds is discounted by gamma**tau."""
    gae_lambda: float = 0.95
    """GAE lambda, applied once per decision (not per second)."""
    clip_coef: float = 0.2
    """PPO ratio clipping: the surrogate ignores ratios outside [1 - clip, 1 + clip]."""
    ent_coef: float = 0.01
    """Weight of the entropy bonus in the actor loss."""
    vf_coef: float = 0.5
    """Weight of the value loss; it scales the critic gradient before gradient clipping."""
    lr_actor: float = 5e-4
    """Adam learning rate of the actor (its own optimiser)."""
    lr_critic: float = 5e-4
    """Adam learning rate of the critic (its own optimiser)."""
    adam_eps: float = 1e-5
    """Adam epsilon for both optimisers."""
    update_epochs: int = 5
    """Passes of the actor over the rollout batch per update."""
    critic_epochs: int | None = None
    """Passes of the critic over the batch per update (None: update_epochs). A critic fitted
    to returns needs far more steps than PPO's trust region allows the actor."""
    num_minibatches: int = 4
    """Minibatches per epoch; the batch is reshuffled every epoch."""
    max_grad_norm: float = 0.5
    """Global L2 norm each network's gradient is clipped to, per minibatch step."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Widths of the tanh hidden layers of actor and critic."""
    value_norm: bool = True
    """Normalise value targets with running statistics (ValueNorm); the critic learns them."""
    seed: int = 0
    """Seeds network initialisation and minibatch shuffling."""
    bc_coef: float = 0.0
    """Weight of a cross-entropy term towards a teacher's actions on the batch's states (a
    behaviour-cloning anchor during PPO; needs the batch's `teacher_action`). 0: plain PPO."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_sizes", tuple(self.hidden_sizes))
        if self.algo not in ALGOS:
            raise ValueError(f"PPOConfig.algo={self.algo!r}: expected one of {ALGOS}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"PPOConfig.gamma={self.gamma} outside (0, 1]")
        if not 0.0 <= self.gae_lambda <= 1.0:
            raise ValueError(f"PPOConfig.gae_lambda={self.gae_lambda} outside [0, 1]")
        for name in ("clip_coef", "lr_actor", "lr_critic", "adam_eps", "max_grad_norm",
                     "vf_coef"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PPOConfig.{name}={getattr(self, name)} must be > 0")
        for name in ("ent_coef", "bc_coef"):
            if getattr(self, name) < 0:
                raise ValueError(f"PPOConfig.{name}={getattr(self, name)} must be >= 0")
        if self.critic_epochs is None:
            object.__setattr__(self, "critic_epochs", self.update_epochs)
        for name in ("update_epochs", "critic_epochs", "num_minibatches"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"PPOConfig.{name}={getattr(self, name)} must be an int >= 1")
        if not self.hidden_sizes or not all(isinstance(h, int) and h > 0
                                            for h in self.hidden_sizes):
            raise ValueError(f"PPOConfig.hidden_sizes={self.hidden_sizes}: positive ints")

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The accepted keys, e.g. for a YAML loader's error message."""
        return tuple(f.name for f in fields(cls))


# =============================================================================================
# Networks (algorithm)
# =============================================================================================

def _linear(fan_in: int, fan_out: int, gain: float) -> nn.Linear:
    layer = nn.Linear(fan_in, fan_out)
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class _AgentConditionedMLP(nn.Module):
    """Shared MLP over [normalised input, agent one-hot]; tanh hidden layers, linear output.

    The input is normalised per agent and feature with fixed buffers `input_mean`, `input_std`
    of shape (n_agents, input_dim) (identity until `set_input_normalisation`). They are fixed
    during training: a running estimate would shift the policy's input under PPO's ratio.
    """

    def __init__(self, input_dim: int, n_agents: int, hidden: Sequence[int], out_dim: int,
                 out_gain: float) -> None:
        super().__init__()
        self.input_dim = int(input_dim)
        self.n_agents = int(n_agents)
        self.hidden_sizes = tuple(int(h) for h in hidden)
        self.register_buffer("input_mean", torch.zeros(self.n_agents, self.input_dim))
        self.register_buffer("input_std", torch.ones(self.n_agents, self.input_dim))
        widths = [self.input_dim + self.n_agents, *self.hidden_sizes]
        layers = [_linear(a, b, math.sqrt(2.0)) for a, b in zip(widths[:-1], widths[1:])]
        layers.append(_linear(widths[-1], out_dim, out_gain))
        self.layers = nn.ModuleList(layers)

    def set_input_normalisation(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Set per-feature mean/std, shape (input_dim,) for all agents or (n_agents, input_dim).

        Padded features (see `pad_observation`) must get mean 0 and std 1.
        """
        shape = (self.n_agents, self.input_dim)
        mean_t = torch.as_tensor(np.broadcast_to(np.asarray(mean, np.float32), shape).copy())
        std_t = torch.as_tensor(np.broadcast_to(np.asarray(std, np.float32), shape).copy())
        if not (torch.isfinite(mean_t).all() and torch.isfinite(std_t).all()
                and (std_t > 0).all()):
            raise ValueError("input normalisation needs finite means and finite std > 0")
        self.input_mean.copy_(mean_t)
        self.input_std.copy_(std_t)

    def forward(self, inputs: torch.Tensor, agent_index: torch.Tensor) -> torch.Tensor:
        """inputs (B, input_dim) float, agent_index (B,) long -> (B, out_dim)."""
        x = (inputs - self.input_mean[agent_index]) / self.input_std[agent_index]
        x = torch.cat([x, F.one_hot(agent_index, self.n_agents).to(x.dtype)], dim=-1)
        for layer in self.layers[:-1]:
            x = torch.tanh(layer(x))
        return self.layers[-1](x)


class Actor(_AgentConditionedMLP):
    """Decentralised actor shared by all intersections: observation + agent one-hot -> logits.

    `obs_dim` is the common observation length. Intersections with fewer lanes have shorter
    observations: padding them with zeros to obs_dim is the CALLER's job (`pad_observation`,
    the same helper the controller nodes use); the actor refuses nothing and pads nothing.
    The output is one logit per entry of the discrete action set (Delta-t for the next green).
    """

    def __init__(self, obs_dim: int, n_agents: int, n_actions: int,
                 hidden: Sequence[int] = (64, 64)) -> None:
        super().__init__(obs_dim, n_agents, hidden, n_actions, out_gain=0.01)
        self.obs_dim = int(obs_dim)
        self.n_actions = int(n_actions)


class ValueNorm(nn.Module):
    """Running mean/std of value targets (on-policy's ValueNorm, a PopArt without rescaling).

    Exponential moving averages of the mean and the mean square with a debiasing term, so the
    first update gives exactly the batch statistics. The critic regresses normalised targets;
    `denormalise` turns its output back into returns in reward units.
    """

    def __init__(self, beta: float = 0.99999, epsilon: float = 1e-5,
                 min_var: float = 1e-2) -> None:
        super().__init__()
        self.beta, self.epsilon, self.min_var = beta, epsilon, min_var
        self.register_buffer("running_mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("running_mean_sq", torch.zeros((), dtype=torch.float64))
        self.register_buffer("debiasing_term", torch.zeros((), dtype=torch.float64))

    def _mean_var(self) -> tuple[torch.Tensor, torch.Tensor]:
        debias = self.debiasing_term.clamp(min=self.epsilon)
        mean = self.running_mean / debias
        var = (self.running_mean_sq / debias - mean**2).clamp(min=self.min_var)
        return mean, var

    @torch.no_grad()
    def update(self, targets: torch.Tensor) -> None:
        targets = targets.detach().to(torch.float64)
        self.running_mean.mul_(self.beta).add_(targets.mean() * (1 - self.beta))
        self.running_mean_sq.mul_(self.beta).add_((targets**2).mean() * (1 - self.beta))
        self.debiasing_term.mul_(self.beta).add_(1 - self.beta)

    def normalise(self, values: torch.Tensor) -> torch.Tensor:
        mean, var = self._mean_var()
        return ((values.to(torch.float64) - mean) / var.sqrt()).to(values.dtype)

    def denormalise(self, values: torch.Tensor) -> torch.Tensor:
        mean, var = self._mean_var()
        return (values.to(torch.float64) * var.sqrt() + mean).to(values.dtype)


class Critic(_AgentConditionedMLP):
    """Value function shared by all agents: critic input + agent one-hot -> one value.

    MAPPO: `input_dim` is the global state size (the same state for every agent);
    IPPO: the padded observation size. `forward` returns the raw head, on the normalised scale
    when `value_norm` is on; `values` returns returns-scale values for GAE.
    """

    def __init__(self, input_dim: int, n_agents: int, hidden: Sequence[int] = (64, 64),
                 value_norm: bool = True) -> None:
        super().__init__(input_dim, n_agents, hidden, 1, out_gain=1.0)
        self.value_normaliser = ValueNorm() if value_norm else None

    def forward(self, inputs: torch.Tensor, agent_index: torch.Tensor) -> torch.Tensor:
        """inputs (B, input_dim), agent_index (B,) -> (B,) raw (possibly normalised) values."""
        return super().forward(inputs, agent_index).squeeze(-1)

    def values(self, inputs: torch.Tensor, agent_index: torch.Tensor) -> torch.Tensor:
        """(B,) values in reward units (denormalised)."""
        raw = self.forward(inputs, agent_index)
        return raw if self.value_normaliser is None else self.value_normaliser.denormalise(raw)


def critic_input(algo: str, obs: np.ndarray, state: np.ndarray | None) -> np.ndarray:
    """What the critic sees: the global state (MAPPO) or the agent's padded observation (IPPO)."""
    if algo == "mappo":
        if state is None:
            raise ValueError("MAPPO's critic needs the global state; none was recorded")
        return state
    if algo == "ippo":
        return obs
    raise ValueError(f"algo={algo!r}: expected one of {ALGOS}")


@dataclass
class Optimisers:
    """The learner's mutable state besides the weights: one Adam per network (as in on-policy)
    and the generator that shuffles minibatches. A checkpoint saves the optimisers'
    state_dict() and shuffle.get_state() alongside the networks' state_dict()."""

    actor: torch.optim.Optimizer
    critic: torch.optim.Optimizer
    shuffle: torch.Generator


def build_models(cfg: PPOConfig, obs_dim: int, state_dim: int, n_agents: int, n_actions: int
                 ) -> tuple[Actor, Critic, Optimisers]:
    """Actor, critic (its input chosen by cfg.algo) and optimisers, initialised from cfg.seed.

    `state_dim` is ignored for IPPO. Initialisation uses a forked RNG, so the global torch
    random state is left untouched and two calls with the same cfg give identical networks.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        actor = Actor(obs_dim, n_agents, n_actions, cfg.hidden_sizes)
        critic_dim = state_dim if cfg.algo == "mappo" else obs_dim
        critic = Critic(critic_dim, n_agents, cfg.hidden_sizes, value_norm=cfg.value_norm)
    # foreach: one multi-tensor Adam step instead of a loop over these many small tensors
    optimisers = Optimisers(
        actor=torch.optim.Adam(actor.parameters(), lr=cfg.lr_actor, eps=cfg.adam_eps,
                               foreach=True),
        critic=torch.optim.Adam(critic.parameters(), lr=cfg.lr_critic, eps=cfg.adam_eps,
                                foreach=True),
        shuffle=torch.Generator().manual_seed(cfg.seed + 1),   # a stream apart from the init
    )
    return actor, critic, optimisers


# =============================================================================================
# Semi-MDP GAE (algorithm)
# =============================================================================================

def semi_mdp_gae(rewards: np.ndarray, values: np.ndarray, durations: np.ndarray,
                 dones: np.ndarray, last_value: float, gamma: float, lam: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation for one agent's event-driven trajectory.

    Shapes: rewards, values, durations, dones are (T,); last_value is a scalar; returns
    (advantages, returns), each (T,) float64, with returns = advantages + values.

    Transition k starts at the agent's decision k and lasts durations[k] > 0 simulated seconds
    until its next decision; rewards[k] is the reward accumulated over that interval; values[k]
    is V of decision k's critic input. With discount_k = gamma ** durations[k]:

        delta_k = rewards[k] + discount_k * V_{k+1} * (1 - dones[k]) - values[k]
        A_k     = delta_k + discount_k * lam * (1 - dones[k]) * A_{k+1}

    Flags: dones[k] = 1 means the interval ended in a terminal state: nothing is bootstrapped
    past it, and transition k + 1 (if any) starts a new episode. Truncation (the episode time
    limit, or the end of a rollout) is not a done: it may only happen after the last
    transition, and V_T = last_value, the value of the observation the agent would have acted
    on next, bootstraps the tail. last_value is ignored when dones[-1] = 1. A trajectory that
    spans a truncated episode and a later one must be split into two calls.
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    durations = np.asarray(durations, dtype=np.float64)
    dones = np.asarray(dones, dtype=np.float64)
    n = rewards.shape[0]
    for name, array in (("rewards", rewards), ("values", values), ("durations", durations),
                        ("dones", dones)):
        if array.shape != (n,):
            raise ValueError(f"semi_mdp_gae: {name} has shape {array.shape}, expected ({n},)")
        if not np.all(np.isfinite(array)):
            raise ValueError(f"semi_mdp_gae: {name} holds NaN or infinite values")
    if np.any(durations <= 0):
        raise ValueError("semi_mdp_gae: every duration must be > 0 simulated seconds")
    if not np.all((dones == 0) | (dones == 1)):
        raise ValueError("semi_mdp_gae: dones must be 0 or 1")
    if not math.isfinite(last_value):
        raise ValueError("semi_mdp_gae: last_value is not finite")

    discounts = gamma ** durations
    advantages = np.zeros(n, dtype=np.float64)
    next_value, next_advantage = float(last_value), 0.0
    for k in reversed(range(n)):
        nonterminal = 1.0 - dones[k]
        delta = rewards[k] + discounts[k] * next_value * nonterminal - values[k]
        next_advantage = delta + discounts[k] * lam * nonterminal * next_advantage
        advantages[k] = next_advantage
        next_value = values[k]
    return advantages, advantages + values


# =============================================================================================
# Rollout storage (plumbing)
# =============================================================================================

@dataclass
class AgentTransitions:
    """One agent's decisions from one worker's rollout, in time order (T transitions).

    agent_index  int          position of the intersection in the ordered intersection list
    obs          (T, obs_dim) padded observation at each decision
    action       (T,) int     chosen action index
    log_prob     (T,)         log-probability of that action under the rollout policy
    value        (T,)         critic value (reward units) of the decision's critic input
    reward       (T,)         reward accumulated until the agent's next decision
    duration     (T,)         simulated seconds until the agent's next decision, > 0
    done         (T,) 0/1     1 if the interval ended in a terminal state (see semi_mdp_gae)
    last_value   float        value of the observation after the last transition, used to
                              bootstrap a truncated trajectory; ignored if done[-1] = 1
    state        (T, state_dim) or None: global state at each decision (MAPPO's critic input)
    teacher_action (T,) int or None: a teacher's action at each decision (PPOConfig.bc_coef)
    mask         (T, n_actions) bool or None: the actions the policy could choose at each
                 decision (`tsc_ros.actions.action_aliases`: aliases of another action are
                 masked); the update recomputes log-probabilities under the same mask
    """

    agent_index: int
    obs: np.ndarray
    action: np.ndarray
    log_prob: np.ndarray
    value: np.ndarray
    reward: np.ndarray
    duration: np.ndarray
    done: np.ndarray
    last_value: float
    state: np.ndarray | None = None
    teacher_action: np.ndarray | None = None
    mask: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.obs = np.asarray(self.obs, dtype=np.float32)
        if self.obs.ndim != 2:
            raise ValueError(f"AgentTransitions.obs must be (T, obs_dim), got {self.obs.shape}")
        n = self.obs.shape[0]
        self.action = np.asarray(self.action, dtype=np.int64)
        for name in ("log_prob", "value", "reward", "duration", "done"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        for name in ("action", "log_prob", "value", "reward", "duration", "done"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"AgentTransitions.{name} has shape "
                                 f"{getattr(self, name).shape}, expected ({n},)")
        if self.state is not None:
            self.state = np.asarray(self.state, dtype=np.float32)
            if self.state.ndim != 2 or self.state.shape[0] != n:
                raise ValueError(f"AgentTransitions.state must be ({n}, state_dim), "
                                 f"got {self.state.shape}")
        if self.teacher_action is not None:
            self.teacher_action = np.asarray(self.teacher_action, dtype=np.int64)
            if self.teacher_action.shape != (n,):
                raise ValueError(f"AgentTransitions.teacher_action has shape "
                                 f"{self.teacher_action.shape}, expected ({n},)")
        if self.mask is not None:
            self.mask = np.asarray(self.mask, dtype=bool)
            if self.mask.ndim != 2 or self.mask.shape[0] != n or not self.mask.any(axis=1).all():
                raise ValueError(f"AgentTransitions.mask must be ({n}, n_actions) with an allowed "
                                 f"action in every row, got {self.mask.shape}")
            if not self.mask[np.arange(n), self.action].all():
                raise ValueError("AgentTransitions: an action was taken that its mask forbids")
        self.last_value = float(self.last_value)

    def __len__(self) -> int:
        return self.obs.shape[0]


@dataclass
class RolloutBatch:
    """All agents' transitions from all workers, flat (N rows), with advantages and returns.

    obs (N, obs_dim) float32; agent_index (N,) int64; state (N, state_dim) float32 or None;
    action (N,) int64; log_prob, value, reward, duration, done, advantage, returns (N,) float64;
    teacher_action (N,) int64 or None; mask (N, n_actions) bool or None.
    """

    obs: np.ndarray
    agent_index: np.ndarray
    state: np.ndarray | None
    action: np.ndarray
    log_prob: np.ndarray
    value: np.ndarray
    reward: np.ndarray
    duration: np.ndarray
    done: np.ndarray
    advantage: np.ndarray
    returns: np.ndarray
    teacher_action: np.ndarray | None = None
    mask: np.ndarray | None = None

    def __len__(self) -> int:
        return self.obs.shape[0]


def merge_trajectories(trajectories: Iterable[AgentTransitions], cfg: PPOConfig) -> RolloutBatch:
    """Compute semi-MDP GAE per trajectory, then concatenate them into one RolloutBatch.

    Trajectories may come from any number of workers and agents, in any order; GAE never
    crosses from one trajectory into another. Either all or none must carry a state, and
    either all or none teacher actions.
    """
    trajectories = [t for t in trajectories if len(t) > 0]
    if not trajectories:
        raise ValueError("merge_trajectories: no transitions to merge")
    with_state = {t.state is not None for t in trajectories}
    if len(with_state) != 1:
        raise ValueError("merge_trajectories: some trajectories carry a state and some do not")
    with_teacher = {t.teacher_action is not None for t in trajectories}
    if len(with_teacher) != 1:
        raise ValueError("merge_trajectories: some trajectories carry teacher actions and some do not")
    with_mask = {t.mask is not None for t in trajectories}
    if len(with_mask) != 1:
        raise ValueError("merge_trajectories: some trajectories carry action masks and some do not")
    advantages, returns = zip(*(
        semi_mdp_gae(t.reward, t.value, t.duration, t.done, t.last_value, cfg.gamma,
                     cfg.gae_lambda) for t in trajectories))

    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(t, name) for t in trajectories])

    return RolloutBatch(
        obs=cat("obs"),
        agent_index=np.concatenate([np.full(len(t), t.agent_index, np.int64)
                                    for t in trajectories]),
        state=cat("state") if with_state == {True} else None,
        action=cat("action"), log_prob=cat("log_prob"), value=cat("value"),
        reward=cat("reward"), duration=cat("duration"), done=cat("done"),
        advantage=np.concatenate(advantages), returns=np.concatenate(returns),
        teacher_action=cat("teacher_action") if with_teacher == {True} else None,
        mask=cat("mask") if with_mask == {True} else None,
    )


# =============================================================================================
# Acting (algorithm: sampling; plumbing: numpy in, numpy out)
# =============================================================================================

def _agent_index_tensor(agent_index: np.ndarray | int, batch: int) -> torch.Tensor:
    return torch.as_tensor(np.broadcast_to(np.asarray(agent_index, np.int64), (batch,)).copy())


MASKED_LOGIT = -1e9   # finite, so a masked action's probability is 0 and 0 * log p stays 0


def masked_log_softmax(logits: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """log-probabilities over the allowed actions (mask True); None: all allowed."""
    if mask is not None:
        logits = logits.masked_fill(~mask, MASKED_LOGIT)
    return torch.log_softmax(logits, dim=-1)


def numpy_actor(actor: Actor) -> NumpyActor:
    """The deployed forward pass (tsc_ros.policy.NumpyActor, float64 over the artifact's float32
    weights) with `actor`'s current weights and normalisation: what a rollout samples from, so
    the behaviour policy is exactly what the controllers run once the actor is exported."""
    return NumpyActor(actor_weights(actor), actor.input_mean.detach().cpu().numpy(),
                      actor.input_std.detach().cpu().numpy())


def sample_actions(policy: NumpyActor, obs_batch: np.ndarray, agent_index: np.ndarray, greedy: bool,
                   rng: np.random.Generator | None, mask: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """`act` on the numpy actor (a rollout's per-decision call: no torch): (action (B,) int64,
    log_prob (B,) float64). Sampling inverts the CDF at one uniform draw of `rng` per row;
    `mask` and greedy ties as `act`. `obs_batch` (B, obs_dim) and `agent_index` (B,) go to
    `NumpyActor.forward` unchecked: the rollout's observation builder makes them."""
    logits = policy.forward(obs_batch, agent_index)       # the rollout's own observations: no checks
    if mask is not None:
        logits = np.where(np.asarray(mask, dtype=bool), logits, MASKED_LOGIT)
    z = logits - logits.max(axis=-1, keepdims=True)
    log_probs = z - np.log(np.exp(z).sum(axis=-1, keepdims=True))
    if greedy:
        action = log_probs.argmax(axis=-1)
    else:
        if rng is None:
            raise ValueError("sample_actions: sampling needs a numpy Generator (pass greedy=True to argmax)")
        cdf = np.cumsum(np.exp(log_probs), axis=-1)
        u = rng.random(len(cdf)) * cdf[:, -1]
        action = (cdf > u[:, None]).argmax(axis=-1)     # a masked action adds 0 to the CDF: never chosen
    return action.astype(np.int64), log_probs[np.arange(len(action)), action]


@torch.no_grad()
def act(actor: Actor, obs_batch: np.ndarray, agent_index: np.ndarray | int, greedy: bool,
        generator: torch.Generator | None, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Choose actions for a batch of padded observations.

    obs_batch (B, obs_dim), agent_index int or (B,) -> (action (B,) int64, log_prob (B,)
    float64). Sampling draws from `generator` (required unless greedy), so a seeded generator
    makes rollouts reproducible; greedy takes the argmax and reports its log-probability.
    `mask` (B, n_actions) bool: only allowed actions are chosen (ties: the lowest index, as
    the numpy actor).
    """
    obs = torch.as_tensor(np.asarray(obs_batch, dtype=np.float32))
    if obs.ndim != 2:
        raise ValueError(f"act: obs_batch must be (B, obs_dim), got {tuple(obs.shape)}")
    log_probs = masked_log_softmax(actor(obs, _agent_index_tensor(agent_index, obs.shape[0])),
                                   None if mask is None else torch.as_tensor(np.asarray(mask, dtype=bool)))
    if greedy:
        action = log_probs.argmax(dim=-1)
    else:
        if generator is None:
            raise ValueError("act: sampling needs a torch.Generator (pass greedy=True to argmax)")
        action = torch.multinomial(log_probs.exp(), 1, generator=generator).squeeze(-1)
    chosen = log_probs.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    return action.numpy().astype(np.int64), chosen.numpy().astype(np.float64)


@torch.no_grad()
def evaluate_values(critic: Critic, critic_inputs: np.ndarray, agent_index: np.ndarray | int
                    ) -> np.ndarray:
    """Critic values in reward units: critic_inputs (B, input_dim) -> (B,) float64."""
    inputs = torch.as_tensor(np.asarray(critic_inputs, dtype=np.float32))
    values = critic.values(inputs, _agent_index_tensor(agent_index, inputs.shape[0]))
    return values.numpy().astype(np.float64)


# =============================================================================================
# PPO update (algorithm)
# =============================================================================================

def ppo_update(actor: Actor, critic: Critic, optimisers: Optimisers, batch: RolloutBatch,
               cfg: PPOConfig) -> dict[str, float]:
    """Clipped-surrogate PPO on one rollout batch: cfg.update_epochs passes of minibatch steps.

    Advantages are normalised over the whole batch. Actor and critic step with their own
    optimisers and gradient clipping. With value normalisation the running statistics first
    absorb this batch's returns, then the critic regresses the normalised returns.
    With cfg.bc_coef > 0 the actor loss adds bc_coef times the cross-entropy of the policy
    towards the batch's teacher actions (`losses/bc_loss`).
    Returns the logged scalars averaged over all minibatch steps, keyed like cleanrl's
    `losses/...` charts.
    """
    n = len(batch)
    if n == 0:
        raise ValueError("ppo_update: empty batch")
    if (critic.value_normaliser is not None) != cfg.value_norm:
        raise ValueError("ppo_update: the critic's value normalisation disagrees with cfg")
    if cfg.bc_coef > 0 and batch.teacher_action is None:
        raise ValueError("ppo_update: bc_coef > 0 needs the batch's teacher actions")

    # plumbing: numpy -> tensors
    obs = torch.as_tensor(batch.obs, dtype=torch.float32)
    agent_index = torch.as_tensor(batch.agent_index, dtype=torch.int64)
    inputs = torch.as_tensor(critic_input(cfg.algo, batch.obs, batch.state), dtype=torch.float32)
    actions = torch.as_tensor(batch.action, dtype=torch.int64)
    old_log_prob = torch.as_tensor(batch.log_prob, dtype=torch.float32)
    returns = torch.as_tensor(batch.returns, dtype=torch.float32)
    advantages = torch.as_tensor(batch.advantage, dtype=torch.float32)
    teacher = None if cfg.bc_coef == 0 else torch.as_tensor(batch.teacher_action, dtype=torch.int64)
    mask = None if batch.mask is None else torch.as_tensor(batch.mask, dtype=torch.bool)

    advantages = (advantages - advantages.mean()) / (advantages.std(unbiased=False) + 1e-8)
    if critic.value_normaliser is not None:
        critic.value_normaliser.update(returns)
        targets = critic.value_normaliser.normalise(returns)
    else:
        targets = returns

    minibatch_size = math.ceil(n / cfg.num_minibatches)
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}
    for epoch in range(max(cfg.update_epochs, cfg.critic_epochs)):
        order = torch.randperm(n, generator=optimisers.shuffle)
        for start in range(0, n, minibatch_size):
            mb = order[start:start + minibatch_size]
            step_stats = {}
            if epoch < cfg.update_epochs:
                # policy: clipped surrogate + entropy bonus
                log_probs = masked_log_softmax(actor(obs[mb], agent_index[mb]), None if mask is None else mask[mb])
                new_log_prob = log_probs.gather(-1, actions[mb].unsqueeze(-1)).squeeze(-1)
                entropy = -(log_probs.exp() * log_probs).sum(-1).mean()
                log_ratio = new_log_prob - old_log_prob[mb]
                ratio = log_ratio.exp()
                surrogate = torch.max(
                    -advantages[mb] * ratio,
                    -advantages[mb] * ratio.clamp(1 - cfg.clip_coef, 1 + cfg.clip_coef))
                policy_loss = surrogate.mean()
                actor_loss = policy_loss - cfg.ent_coef * entropy
                if teacher is not None:
                    bc_loss = F.nll_loss(log_probs, teacher[mb])
                    actor_loss = actor_loss + cfg.bc_coef * bc_loss
                optimisers.actor.zero_grad()
                actor_loss.backward()
                actor_grad_norm = nn.utils.clip_grad_norm_(actor.parameters(), cfg.max_grad_norm)
                optimisers.actor.step()
                # diagnostics (http://joschu.net/blog/kl-approx.html)
                with torch.no_grad():
                    step_stats.update({
                        "losses/policy_loss": policy_loss.item(),
                        "losses/entropy": entropy.item(),
                        "losses/approx_kl": ((ratio - 1) - log_ratio).mean().item(),
                        "losses/clipfrac": ((ratio - 1).abs() > cfg.clip_coef).float().mean().item(),
                        "losses/actor_grad_norm": actor_grad_norm.item(),
                    })
                    if teacher is not None:
                        step_stats["losses/bc_loss"] = bc_loss.item()
            if epoch < cfg.critic_epochs:
                # value: regression on (normalised) returns
                value_loss = 0.5 * (critic(inputs[mb], agent_index[mb]) - targets[mb]).pow(2).mean()
                optimisers.critic.zero_grad()
                (cfg.vf_coef * value_loss).backward()
                critic_grad_norm = nn.utils.clip_grad_norm_(critic.parameters(), cfg.max_grad_norm)
                optimisers.critic.step()
                step_stats["losses/value_loss"] = value_loss.item()
                step_stats["losses/critic_grad_norm"] = critic_grad_norm.item()
            for key, value in step_stats.items():
                sums[key] = sums.get(key, 0.0) + value
                counts[key] = counts.get(key, 0) + 1

    stats = {key: total / counts[key] for key, total in sums.items()}
    # explained variance of the values the rollout used: the critic had not been fitted to this
    # batch yet, so this is its held-out fit; `_fitted` is the same after this update's steps
    returns_var = float(np.var(batch.returns))
    with torch.no_grad():
        fitted = critic.values(inputs, agent_index).numpy().astype(np.float64)
    for key, values in (("losses/explained_variance", batch.value), ("losses/explained_variance_fitted", fitted)):
        stats[key] = float("nan") if returns_var == 0 else 1.0 - float(np.var(batch.returns - values)) / returns_var
    return stats


# =============================================================================================
# Export to the numpy artifact (plumbing)
# =============================================================================================

def actor_weights(actor: Actor) -> dict[str, np.ndarray]:
    """The actor's linear layers as float32 arrays named as in actor.npz / the state_dict."""
    weights = {name: tensor.detach().cpu().numpy().astype(np.float32).copy()
               for name, tensor in actor.state_dict().items() if name.startswith("layers.")}
    expected = layer_shapes(actor.obs_dim, actor.n_agents, actor.hidden_sizes, actor.n_actions)
    if {name: array.shape for name, array in weights.items()} != expected:
        raise RuntimeError("Actor parameters no longer match the actor.npz layout")
    return weights


def export_actor(actor: Actor, directory: Path | str, manifest: dict) -> Path:
    """Write the actor as a numpy artifact (tsc_ros.policy) into `directory`; return it.

    `manifest` describes the deployment (config_hash, algo, intersections, neighbours, scope,
    observation_layout, action_set, training_command, seed, git_revision, evaluation). The keys
    that describe the network itself (format_version, obs_dim, hidden_sizes, activation,
    normalisation) are filled from the actor; if the caller gives them they must agree.
    Raises ValueError when the manifest contradicts the actor (agents, actions, sizes).
    """
    derived = {
        "format_version": FORMAT_VERSION,
        "obs_dim": actor.obs_dim,
        "hidden_sizes": list(actor.hidden_sizes),
        "activation": "tanh",
        "normalisation": {"mean": actor.input_mean.tolist(), "std": actor.input_std.tolist()},
    }
    full = dict(manifest)
    for key, value in derived.items():
        if key in full and full[key] != value:
            raise ValueError(f"export_actor: manifest {key}={full[key]!r} contradicts the actor "
                             f"({value!r})")
        full[key] = value
    n_intersections = len(full.get("intersections", []))
    if n_intersections != actor.n_agents:
        raise ValueError(f"export_actor: {n_intersections} intersections for an actor trained "
                         f"with {actor.n_agents} agents")
    n_values = len(full.get("action_set", {}).get("values_s", []))
    if n_values != actor.n_actions:
        raise ValueError(f"export_actor: action set has {n_values} values, the actor "
                         f"{actor.n_actions} logits")
    return save_artifact(directory, actor_weights(actor), full)
