"""TD3+BC (Fujimoto and Gu, 2021): the reference implementation, PyTorch modules and autograd.

This is the algorithm as the published code writes it (sfujim/TD3_BC
``TD3_BC.py``, CORL ``algorithms/offline/td3_bc.py``), and the engine that
``ldt agents train`` uses unless told ``--engine fast``. The fast engine
(``testbed.rl.td3bc_fast``) computes the same step with hand-written passes;
``tests/rl/test_td3bc.py`` holds the two equal step by step.

Who does what: ``TD3BCConfig`` holds every hyper-parameter (and which engine
trains); ``Normalizer`` maps physical observations and actions to what the
networks see; ``ReplayBuffer`` holds a dataset as normalised tensors and
samples batches; ``Actor`` and ``Critic`` are the networks; ``TD3BC`` owns
them, their targets and Adam optimisers, and runs ``update``; ``NumpyPolicy``
is the trained actor in numpy, for the CAV.

One gradient step, as in the paper (actions scaled to [-1, 1]):

* twin critics ``Q_k(s, a)``, ``k = 1, 2``, MLP ``[S+A] -> 256 -> 256 -> 1``
  (ReLU); actor ``S -> 256 -> 256 -> A`` (ReLU, tanh output); the weights drawn
  from nn.Linear's distribution, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), with the
  agent's own generator, so that a seed fixes the run;
* target ``y = r + gamma * (1 - terminal) * min_k Q'_k(s', clip(pi'(s') +
  clip(N(0, 0.2), -0.5, 0.5), -1, 1))``;
* critic loss ``sum_k mean((Q_k(s, a) - y)^2)``, Adam lr 3e-4;
* every ``policy_freq`` (2) steps: actor loss ``-lambda_eff * mean Q_1(s,
  pi(s)) + mean((pi(s) - a)^2)``, Adam lr 3e-4, then soft target updates
  ``theta' <- tau * theta + (1 - tau) * theta'`` (tau 0.005) of both critics
  and the actor;
* ``form="raw"`` (default): ``lambda_eff = lambda``, the LDT paper's Eq. 9
  ``pi = argmax E[lambda * Q(s, pi(s)) - (pi(s) - a)^2]`` as printed, the form
  in which the paper's best values (0.05 at RSU #1, 0.5 at RSU #2) were found;
  ``form="normalized"``: ``lambda_eff = lambda / mean|Q_1(s, pi(s))|``
  (detached), where the paper's lambda plays TD3+BC's alpha (Fujimoto and Gu's
  normalisation). With Q of order 10-20 on this reward the normalised form at
  lambda 0.05 weighs Q about 300 times less than the raw form does.

Weights leave an agent (``actor_tensors``, ``critic_tensors``) in the bundle
layout ``x @ W + b`` with W shaped (in, out), whichever engine trained it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from testbed.errors import UserError

__all__ = [
    "FORMS",
    "ENGINES",
    "TD3BCConfig",
    "Normalizer",
    "ReplayBuffer",
    "Batch",
    "Actor",
    "Critic",
    "TD3BC",
    "NumpyPolicy",
    "actor_param_shapes",
    "critic_param_shapes",
]

FORMS = ("normalized", "raw")
ENGINES = ("reference", "fast")
PRECISIONS = ("fp32", "bf16")
N_CRITICS = 2  # TD3's twin critics
STAT_NAMES = ("critic_loss", "mean_q", "actor_loss", "lambda_eff", "bc_mse")


@dataclass(frozen=True)
class TD3BCConfig:
    """Hyper-parameters of TD3+BC; the defaults are the reference's."""

    obs_dim: int = 36
    """Observation size: the encoder's ``[s_ego, s_LF, s_MF, s_RF]``, 4 x 9."""

    act_dim: int = 3
    """Action size: ``[v_x, v_y, yaw_rate]`` in m/s, m/s, rad/s."""

    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the actor (ReLU), and of each critic unless
    ``critic_hidden_sizes`` says otherwise."""

    critic_hidden_sizes: tuple[int, ...] | None = None
    """Hidden layer widths of each twin critic (ReLU); None (default): the same as
    ``hidden_sizes``. Only the actor is shipped to a CAV, so its width sets the
    bundle's size; the critics are training-time only, and narrow ones let a wide
    actor train at a fraction of a wide critic's cost per step."""

    lambda_: float = 2.5
    """The paper's lambda. In form "raw" it multiplies Q directly (the LDT paper's
    Eq. 9; 0.05 / 0.5 there); in form "normalized" it plays TD3+BC's alpha
    (``lambda_eff = lambda_ / mean|Q|``; 2.5 in Fujimoto and Gu)."""

    form: Literal["normalized", "raw"] = "raw"
    """How lambda_ enters the actor loss: "raw" (default, the paper's Eq. 9) or
    "normalized" (TD3+BC's lambda / mean|Q|); see the module doc."""

    gamma: float = 0.99
    """Discount factor per control step (10 Hz), dimensionless."""

    tau: float = 0.005
    """Soft target update rate, dimensionless."""

    policy_noise: float = 0.2
    """Std of the target policy smoothing noise, in the scaled action space [-1, 1]."""

    noise_clip: float = 0.5
    """Clip of the target policy smoothing noise, in the scaled action space."""

    policy_freq: int = 2
    """Actor and target updates happen every ``policy_freq`` critic updates."""

    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""

    critic_lr: float = 3e-4
    """Adam learning rate of the critics."""

    batch_size: int = 256
    """Transitions per gradient step."""

    obs_eps: float = 1e-3
    """Added to the per-dimension observation std (the reference's ``std + eps``)."""

    action_scaling: Literal["minmax", "quantile"] = "minmax"
    """How physical actions map to [-1, 1] per dimension: "minmax" uses the
    dataset's min and max (every logged action is reachable by the tanh actor, the
    D4RL convention where actions already fill [-1, 1]); "quantile" uses the
    ``action_quantile`` and ``1 - action_quantile`` quantiles, robust to a few
    outliers, and clips the dataset's actions to that range."""

    action_quantile: float = 0.001
    """Lower quantile for ``action_scaling="quantile"`` (the upper is 1 minus it)."""

    engine: Literal["reference", "fast"] = "reference"
    """Which implementation trains: "reference" (``TD3BC`` here: nn.Module,
    autograd, torch.optim.Adam) or "fast" (``testbed.rl.td3bc_fast.TD3BCFast``:
    the same step with hand-written forward and backward passes, flat Adam).
    From the same seed both draw the same weights, batches and noise, and their
    steps agree to float32 rounding; ``testbed.rl.train.make_agent`` builds the
    one named. Recorded with the rest of the config in every run and bundle."""

    matmul_precision: Literal["fp32", "bf16"] = "fp32"
    """"fp32" (default): IEEE float32 products everywhere, the reference's
    arithmetic. "bf16": the fast engine's mixed precision (float32 master
    weights, bfloat16 products; see ``testbed.rl.td3bc_fast``); engine "fast" only."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
        if self.critic_hidden_sizes is not None:  # None stays None: replace(cfg, hidden_sizes=...) widens both
            object.__setattr__(self, "critic_hidden_sizes", tuple(int(h) for h in self.critic_hidden_sizes))
        problems = []
        if self.form not in FORMS:
            problems.append(f"form {self.form!r} is not one of {FORMS}")
        if self.engine not in ENGINES:
            problems.append(f"engine {self.engine!r} is not one of {ENGINES}")
        if self.matmul_precision not in PRECISIONS:
            problems.append(f"matmul_precision {self.matmul_precision!r} is not one of {PRECISIONS}")
        elif self.matmul_precision == "bf16" and self.engine != "fast":
            problems.append("matmul_precision 'bf16' is the fast engine's mixed precision: set engine 'fast'")
        if self.action_scaling not in ("minmax", "quantile"):
            problems.append(f"action_scaling {self.action_scaling!r} is not 'minmax' or 'quantile'")
        for name in ("obs_dim", "act_dim", "policy_freq", "batch_size"):
            if int(getattr(self, name)) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.hidden_sizes or min(self.hidden_sizes) < 1:
            problems.append(f"hidden_sizes must be positive, got {self.hidden_sizes}")
        if self.critic_hidden_sizes is not None and (not self.critic_hidden_sizes or min(self.critic_hidden_sizes) < 1):
            problems.append(f"critic_hidden_sizes must be positive, got {self.critic_hidden_sizes}")
        elif self.engine == "fast" and self.critic_widths != self.hidden_sizes:
            problems.append(f"critic_hidden_sizes {list(self.critic_widths)} differ from hidden_sizes "
                            f"{list(self.hidden_sizes)}: the fast engine has one width list for actor and critics; "
                            "use engine 'reference' for --critic-hidden")
        for name in ("lambda_", "actor_lr", "critic_lr", "obs_eps"):
            if not float(getattr(self, name)) > 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.gamma <= 1:
            problems.append(f"gamma must lie in [0, 1], got {self.gamma}")
        if not 0 < self.tau <= 1:
            problems.append(f"tau must lie in (0, 1], got {self.tau}")
        if self.policy_noise < 0 or self.noise_clip < 0:
            problems.append("policy_noise and noise_clip must be >= 0")
        if not 0 <= self.action_quantile < 0.5:
            problems.append(f"action_quantile must lie in [0, 0.5), got {self.action_quantile}")
        if problems:
            raise UserError("TD3BCConfig: " + "; ".join(problems))

    def to_dict(self) -> dict:
        """JSON-ready dict (tuples as lists)."""
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        d["critic_hidden_sizes"] = list(self.critic_widths)  # recorded as trained, never as "same"
        return d

    @property
    def critic_widths(self) -> tuple[int, ...]:
        """The twin critics' hidden widths: ``critic_hidden_sizes``, or ``hidden_sizes`` when None."""
        return self.hidden_sizes if self.critic_hidden_sizes is None else self.critic_hidden_sizes

    @classmethod
    def from_dict(cls, d: dict) -> TD3BCConfig:
        """Inverse of ``to_dict``; an unknown key is an error."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise UserError(f"TD3BCConfig: unknown keys {unknown}")
        d = dict(d)
        for key in ("hidden_sizes", "critic_hidden_sizes"):
            if d.get(key) is not None:
                d[key] = tuple(d[key])
        if d.get("critic_hidden_sizes") == d.get("hidden_sizes", cls.hidden_sizes):
            d["critic_hidden_sizes"] = None  # "as the actor", so from_dict(cfg.to_dict()) == cfg
        return cls(**d)


# --------------------------------------------------------------------------
# the bundle layout of the weights: layer i is ``x @ W + b``, W shaped (in, out);
# the critics' tensors carry the twin axis first


def actor_param_shapes(cfg: TD3BCConfig) -> list[tuple[str, tuple[int, ...]]]:
    """Names and shapes of the actor's tensors, input layer first."""
    sizes = [cfg.obs_dim, *cfg.hidden_sizes, cfg.act_dim]
    out: list[tuple[str, tuple[int, ...]]] = []
    for i in range(len(sizes) - 1):
        out.append((f"actor.{i}.weight", (sizes[i], sizes[i + 1])))
        out.append((f"actor.{i}.bias", (sizes[i + 1],)))
    return out


def critic_param_shapes(cfg: TD3BCConfig) -> list[tuple[str, tuple[int, ...]]]:
    """Names and shapes of the twin critics' tensors (twin axis first)."""
    sizes = [cfg.obs_dim + cfg.act_dim, *cfg.critic_widths, 1]
    out: list[tuple[str, tuple[int, ...]]] = []
    for i in range(len(sizes) - 1):
        out.append((f"critic.{i}.weight", (N_CRITICS, sizes[i], sizes[i + 1])))
        out.append((f"critic.{i}.bias", (N_CRITICS, 1, sizes[i + 1])))
    return out


# --------------------------------------------------------------------------
# normalisation


@dataclass(frozen=True)
class Normalizer:
    """Observation normalisation and per-dimension action scaling.

    ``encode(obs) = (obs - obs_mean) / obs_std`` (``obs_std`` already includes
    ``obs_eps``); ``scale(a) = 2 * (a - act_low) / (act_high - act_low) - 1``
    maps physical actions to [-1, 1]; ``unscale`` is its inverse. A dimension
    whose range is under 1e-6 gets a half-range of 1 (its centre stays exact).
    """

    obs_mean: np.ndarray  # (S,) float32, observation units
    obs_std: np.ndarray  # (S,) float32, observation units, > 0
    act_low: np.ndarray  # (A,) float32: m/s, m/s, rad/s
    act_high: np.ndarray  # (A,) float32

    @classmethod
    def fit(cls, observations: np.ndarray, actions: np.ndarray, cfg: TD3BCConfig) -> Normalizer:
        obs = np.asarray(observations, dtype=np.float64)
        act = np.asarray(actions, dtype=np.float64)
        mean = obs.mean(0)
        std = obs.std(0) + cfg.obs_eps
        if cfg.action_scaling == "minmax":
            low, high = act.min(0), act.max(0)
        else:
            low = np.quantile(act, cfg.action_quantile, axis=0)
            high = np.quantile(act, 1 - cfg.action_quantile, axis=0)
        tiny = (high - low) < 1e-6
        centre = (high + low) / 2
        low = np.where(tiny, centre - 1.0, low)
        high = np.where(tiny, centre + 1.0, high)
        f = lambda x: np.ascontiguousarray(x, dtype=np.float32)  # noqa: E731
        return cls(f(mean), f(std), f(low), f(high))

    @property
    def act_centre(self) -> np.ndarray:
        return (self.act_high + self.act_low) / 2

    @property
    def act_half_range(self) -> np.ndarray:
        return (self.act_high - self.act_low) / 2

    def encode(self, obs: np.ndarray) -> np.ndarray:
        return ((np.asarray(obs, np.float32) - self.obs_mean) / self.obs_std).astype(np.float32)

    def scale(self, actions: np.ndarray) -> np.ndarray:
        a = (np.asarray(actions, np.float32) - self.act_centre) / self.act_half_range
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def unscale(self, scaled: np.ndarray) -> np.ndarray:
        return (np.asarray(scaled, np.float32) * self.act_half_range + self.act_centre).astype(np.float32)

    def tensors(self) -> dict[str, torch.Tensor]:
        return {
            "norm.obs_mean": torch.from_numpy(self.obs_mean.copy()),
            "norm.obs_std": torch.from_numpy(self.obs_std.copy()),
            "norm.act_low": torch.from_numpy(self.act_low.copy()),
            "norm.act_high": torch.from_numpy(self.act_high.copy()),
        }

    @classmethod
    def from_tensors(cls, t: dict[str, torch.Tensor]) -> Normalizer:
        g = lambda k: np.ascontiguousarray(t[k].detach().cpu().numpy(), dtype=np.float32)  # noqa: E731
        return cls(g("norm.obs_mean"), g("norm.obs_std"), g("norm.act_low"), g("norm.act_high"))


# --------------------------------------------------------------------------
# data


@dataclass
class Batch:
    """One mini-batch in network units: normalised observations, scaled actions.

    Shapes: observations (B, S), actions (B, A), rewards (B, 1),
    next_observations (B, S), not_done (B, 1) = 1 - terminal.
    """

    observations: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_observations: torch.Tensor
    not_done: torch.Tensor


class ReplayBuffer:
    """A fixed dataset as normalised float32 tensors, sampled uniformly with replacement.

    Timeouts are not terminals: the target bootstraps through them, as in
    the reference (``not_done = 1 - terminals``).
    """

    def __init__(self, norm: Normalizer, observations: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
                 next_observations: np.ndarray, terminals: np.ndarray) -> None:
        n = len(observations)
        if n == 0:
            raise UserError("ReplayBuffer: the dataset holds no transitions")
        self.observations = torch.from_numpy(norm.encode(observations))
        self.actions = torch.from_numpy(norm.scale(actions))
        self.rewards = torch.from_numpy(np.asarray(rewards, np.float32).reshape(n, 1).copy())
        self.next_observations = torch.from_numpy(norm.encode(next_observations))
        self.not_done = torch.from_numpy(1.0 - np.asarray(terminals, np.float32).reshape(n, 1))
        self.size = n

    def sample(self, batch_size: int, gen: torch.Generator) -> Batch:
        """``batch_size`` transitions drawn with ``torch.randint`` from ``gen`` (the fast engine
        draws the same indices from the same generator)."""
        idx = torch.randint(0, self.size, (batch_size,), generator=gen)
        return Batch(self.observations[idx], self.actions[idx], self.rewards[idx], self.next_observations[idx],
                     self.not_done[idx])


# --------------------------------------------------------------------------
# the networks


def _mlp(sizes: list[int]) -> nn.Sequential:
    """Linear layers of the given widths with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


class Actor(nn.Module):
    """pi(s) = tanh(MLP(s)): a scaled action in [-1, 1] for a normalised observation."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: tuple[int, ...]) -> None:
        super().__init__()
        self.net = _mlp([obs_dim, *hidden_sizes, act_dim])

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(state))


class Critic(nn.Module):
    """Q(s, a) = MLP([s | a]), one of the twin critics."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: tuple[int, ...]) -> None:
        super().__init__()
        self.net = _mlp([obs_dim + act_dim, *hidden_sizes, 1])

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([state, action], 1))


@torch.no_grad()
def _init_like_nn_linear(modules: list[nn.Module], gen: torch.Generator) -> None:
    """nn.Linear's default distribution, U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and bias,
    drawn from ``gen`` layer by layer (nn.Linear itself draws from the global generator). Each
    weight is drawn in the bundle layout (in, out) and transposed into nn.Linear's (out, in): the
    order every run of this project has drawn in, so a seed gives the weights it always gave."""
    for module in modules:
        for lin in _linears(module):
            bound = 1.0 / math.sqrt(lin.in_features)
            drawn = torch.empty(lin.in_features, lin.out_features).uniform_(-bound, bound, generator=gen)
            lin.weight.copy_(drawn.t())
            lin.bias.uniform_(-bound, bound, generator=gen)


@torch.no_grad()
def _soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """theta' <- tau * theta + (1 - tau) * theta'."""
    for t, s in zip(target.parameters(), source.parameters()):
        t.lerp_(s, tau)


def _adam_tensors(opt: torch.optim.Adam, prefix: str) -> dict[str, torch.Tensor]:
    """An Adam optimiser's state as plain tensors (zeros before its first step)."""
    out = {}
    for i, p in enumerate(opt.param_groups[0]["params"]):
        st = opt.state.get(p, {})
        out[f"{prefix}.{i}.step"] = st.get("step", torch.zeros((), dtype=torch.float32))
        out[f"{prefix}.{i}.exp_avg"] = st.get("exp_avg", torch.zeros_like(p))
        out[f"{prefix}.{i}.exp_avg_sq"] = st.get("exp_avg_sq", torch.zeros_like(p))
    return out


def _load_adam_tensors(opt: torch.optim.Adam, prefix: str, sd: dict[str, torch.Tensor]) -> None:
    for i, p in enumerate(opt.param_groups[0]["params"]):
        opt.state[p] = {k: sd[f"{prefix}.{i}.{k}"].clone() for k in ("step", "exp_avg", "exp_avg_sq")}


# --------------------------------------------------------------------------
# the algorithm


class TD3BC:
    """TD3+BC with autograd and torch.optim.Adam (see the module doc).

    ``update(batch)`` does one gradient step and returns its figures;
    ``train_steps(buffer, n)`` does ``n`` steps on batches drawn from a
    ReplayBuffer and returns the mean of each figure; ``act(obs)`` maps
    physical observations to physical actions.
    """

    ENGINE = "reference"
    STAT_NAMES = STAT_NAMES

    def __init__(self, cfg: TD3BCConfig, norm: Normalizer, seed: int = 0) -> None:
        if cfg.engine != self.ENGINE:
            raise UserError(f"TD3BC is the reference engine, the config names engine {cfg.engine!r}; "
                            "build agents with testbed.rl.train.make_agent")
        S, A, H, HC = cfg.obs_dim, cfg.act_dim, cfg.hidden_sizes, cfg.critic_widths
        if norm.obs_mean.shape != (S,) or norm.act_low.shape != (A,):
            raise UserError(f"TD3BC: normaliser shapes {norm.obs_mean.shape}/{norm.act_low.shape} "
                            f"do not match obs_dim {S} / act_dim {A}")
        self.cfg, self.norm, self.seed = cfg, norm, int(seed)
        self.actor = Actor(S, A, H)
        self.critics = nn.ModuleList([Critic(S, A, HC) for _ in range(N_CRITICS)])
        _init_like_nn_linear([self.actor, *self.critics], torch.Generator().manual_seed(self.seed))
        self.actor_target = Actor(S, A, H).requires_grad_(False)
        self.critics_target = nn.ModuleList([Critic(S, A, HC) for _ in range(N_CRITICS)]).requires_grad_(False)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critics_target.load_state_dict(self.critics.state_dict())
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.critic_optimizer = torch.optim.Adam(self.critics.parameters(), lr=cfg.critic_lr)
        self.gen = torch.Generator().manual_seed(self.seed + 1)  # batches and smoothing noise
        self.total_it = 0
        self._sums = dict.fromkeys(STAT_NAMES, 0.0)
        self._n_critic = self._n_actor = 0

    @classmethod
    def from_dataset(cls, cfg: TD3BCConfig, observations: np.ndarray, actions: np.ndarray, seed: int = 0) -> TD3BC:
        return cls(cfg, Normalizer.fit(observations, actions, cfg), seed)

    def make_buffer(self, observations, actions, rewards, next_observations, terminals) -> ReplayBuffer:
        return ReplayBuffer(self.norm, observations, actions, rewards, next_observations, terminals)

    # ---- training
    def _learn(self, batch: Batch, noise: torch.Tensor | None = None) -> None:
        """One gradient step; its figures are added to the running sums."""
        cfg = self.cfg
        self.total_it += 1
        state, action, reward = batch.observations, batch.actions, batch.rewards.reshape(-1, 1)
        next_state, not_done = batch.next_observations, batch.not_done.reshape(-1, 1)

        with torch.no_grad():
            if noise is None:
                noise = torch.randn(action.shape, generator=self.gen) * cfg.policy_noise
            noise = noise.clamp(-cfg.noise_clip, cfg.noise_clip)
            next_action = (self.actor_target(next_state) + noise).clamp(-1.0, 1.0)
            target_q = torch.min(*(c(next_state, next_action) for c in self.critics_target))
            target_q = reward + not_done * cfg.gamma * target_q

        qs = [c(state, action) for c in self.critics]
        critic_loss = sum(F.mse_loss(q, target_q) for q in qs)
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()
        self._sums["critic_loss"] += critic_loss.item()
        self._sums["mean_q"] += torch.stack(qs).mean().item()
        self._n_critic += 1

        if self.total_it % cfg.policy_freq == 0:
            pi = self.actor(state)
            q = self.critics[0](state, pi)
            lmbda = cfg.lambda_ / q.abs().mean().detach() if cfg.form == "normalized" else cfg.lambda_
            bc = F.mse_loss(pi, action)
            actor_loss = -lmbda * q.mean() + bc
            self.actor_optimizer.zero_grad()
            actor_loss.backward()
            self.actor_optimizer.step()
            _soft_update(self.critics_target, self.critics, cfg.tau)
            _soft_update(self.actor_target, self.actor, cfg.tau)
            self._sums["actor_loss"] += actor_loss.item()
            self._sums["lambda_eff"] += float(lmbda)
            self._sums["bc_mse"] += bc.item()
            self._n_actor += 1

    def update(self, batch: Batch, noise: torch.Tensor | None = None) -> dict[str, float]:
        """One gradient step on ``batch``; ``noise`` (B, A), if given, is the
        unclipped target smoothing noise (already times policy_noise).

        Returns critic_loss, mean_q (mean over both critics of Q(s, a)), and on
        actor steps actor_loss, lambda_eff, bc_mse (NaN otherwise), plus
        ``actor_updated`` (1.0 or 0.0).
        """
        self.read_stats(reset=True)
        self._learn(batch, noise)
        return self.read_stats(reset=True) | {"actor_updated": float(self.total_it % self.cfg.policy_freq == 0)}

    def train_steps(self, buffer: ReplayBuffer, n: int, read: bool = True, workers: int = 1) -> dict[str, float]:
        """``n`` gradient steps on batches drawn from ``buffer``. With ``read`` (default)
        returns the mean figures since the last read and resets them; with ``read=False``
        they keep accumulating and ``{}`` is returned. ``workers`` must be 1 (a second
        thread is the fast engine's)."""
        if workers != 1:
            raise UserError(f"workers={workers}: the reference engine runs on one thread; engine 'fast' takes 2")
        for _ in range(n):
            self._learn(buffer.sample(self.cfg.batch_size, self.gen))
        return self.read_stats(reset=True) if read else {}

    def read_stats(self, reset: bool = True) -> dict[str, float]:
        """Means since the last reset: critic figures per step, actor figures per actor step."""
        nc, na = self._n_critic, self._n_actor
        steps = {"critic_loss": nc, "mean_q": nc, "actor_loss": na, "lambda_eff": na, "bc_mse": na}
        out = {k: self._sums[k] / n if n else float("nan") for k, n in steps.items()}
        if reset:
            self._sums = dict.fromkeys(STAT_NAMES, 0.0)
            self._n_critic = self._n_actor = 0
        return out

    # ---- evaluation
    @torch.no_grad()
    def critic_q(self, obs_n: torch.Tensor, act_s: torch.Tensor, target: bool = False) -> torch.Tensor:
        """Q of both critics, shape (2, B, 1), for normalised observations and scaled actions."""
        critics = self.critics_target if target else self.critics
        return torch.stack([c(obs_n, act_s) for c in critics])

    @torch.no_grad()
    def policy(self, obs_n: torch.Tensor, target: bool = False) -> torch.Tensor:
        """Scaled action in [-1, 1] for normalised observations (B, S)."""
        return (self.actor_target if target else self.actor)(obs_n)

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Physical action(s) ``[v_x, v_y, yaw_rate]`` for physical observation(s) (S,) or (N, S)."""
        x = torch.from_numpy(self.norm.encode(obs))
        return self.norm.unscale(self.actor(x.reshape(-1, self.cfg.obs_dim)).numpy()).reshape(*x.shape[:-1], -1)

    # ---- weights in the bundle layout (x @ W + b, W (in, out))
    def actor_tensors(self) -> dict[str, torch.Tensor]:
        """Everything inference needs: actor weights, normalisation, action scaling."""
        out = {}
        for i, lin in enumerate(_linears(self.actor)):
            out[f"actor.{i}.weight"] = lin.weight.detach().t().contiguous()
            out[f"actor.{i}.bias"] = lin.bias.detach().clone()
        out.update(self.norm.tensors())
        return out

    def critic_tensors(self) -> dict[str, torch.Tensor]:
        """Both critics' weights, twin axis first."""
        out = {}
        for i, lins in enumerate(zip(*(_linears(c) for c in self.critics))):
            out[f"critic.{i}.weight"] = torch.stack([lin.weight.detach().t() for lin in lins]).contiguous()
            out[f"critic.{i}.bias"] = torch.stack([lin.bias.detach().reshape(1, -1) for lin in lins]).contiguous()
        return out

    # ---- state (tensors only, for safetensors)
    def state_dict(self) -> dict[str, torch.Tensor]:
        sd: dict[str, torch.Tensor] = {}
        for name, module in (("actor", self.actor), ("critics", self.critics), ("actor_target", self.actor_target),
                             ("critics_target", self.critics_target)):
            sd.update({f"{name}.{k}": v for k, v in module.state_dict().items()})
        sd.update(_adam_tensors(self.actor_optimizer, "adam.actor"))
        sd.update(_adam_tensors(self.critic_optimizer, "adam.critic"))
        sd["total_it"] = torch.tensor(self.total_it, dtype=torch.int64)
        sd["rng.torch"] = self.gen.get_state()
        sd["stats.sums"] = torch.tensor([self._sums[k] for k in STAT_NAMES], dtype=torch.float64)
        sd["stats.counts"] = torch.tensor([self._n_critic, self._n_actor], dtype=torch.int64)
        sd.update(self.norm.tensors())
        return {k: v.detach().clone().contiguous() for k, v in sd.items()}

    def load_state_dict(self, sd: dict[str, torch.Tensor]) -> None:
        mine = self.state_dict()
        missing, extra = sorted(set(mine) - set(sd)), sorted(set(sd) - set(mine))
        if missing or extra:
            raise UserError(f"TD3BC state: missing {missing}, unexpected {extra}")
        for k, v in mine.items():
            if tuple(sd[k].shape) != tuple(v.shape) or sd[k].dtype != v.dtype:
                raise UserError(f"TD3BC state: {k} is {tuple(sd[k].shape)} {sd[k].dtype}, "
                                f"expected {tuple(v.shape)} {v.dtype}")
        for name, module in (("actor", self.actor), ("critics", self.critics), ("actor_target", self.actor_target),
                             ("critics_target", self.critics_target)):
            module.load_state_dict({k[len(name) + 1:]: v for k, v in sd.items() if k.startswith(name + ".")})
        _load_adam_tensors(self.actor_optimizer, "adam.actor", sd)
        _load_adam_tensors(self.critic_optimizer, "adam.critic", sd)
        self.total_it = int(sd["total_it"])
        self.gen.set_state(sd["rng.torch"].clone())
        self._sums = dict(zip(STAT_NAMES, sd["stats.sums"].tolist()))
        self._n_critic, self._n_actor = (int(x) for x in sd["stats.counts"].tolist())
        self.norm = Normalizer.from_tensors(sd)


# --------------------------------------------------------------------------
# inference without torch


class NumpyPolicy:
    """The actor in float32 numpy, for one observation at a time (or a batch).

    ``act(obs) = unscale(tanh(MLP((obs - mean) / std)))``. Single observations
    run on preallocated row buffers, so a call allocates only its result.
    """

    def __init__(self, weights: list[np.ndarray], norm: Normalizer) -> None:
        self.weights = [np.ascontiguousarray(w, dtype=np.float32) for w in weights]
        self.norm = norm
        self._mean = norm.obs_mean.astype(np.float32)
        self._inv_std = (1.0 / norm.obs_std).astype(np.float32)
        self._centre = norm.act_centre.astype(np.float32)
        self._half = norm.act_half_range.astype(np.float32)
        self._x = np.zeros(self._mean.shape, np.float32)
        self._bufs = [np.zeros(w.shape[-1], np.float32) for w in self.weights[0::2]]

    @classmethod
    def from_tensors(cls, t: dict[str, torch.Tensor]) -> NumpyPolicy:
        names = sorted(
            (k for k in t if k.startswith("actor.")),
            key=lambda k: (int(k.split(".")[1]), k.split(".")[2] != "weight"),
        )
        weights = [np.ascontiguousarray(t[k].detach().cpu().numpy(), np.float32) for k in names]
        return cls(weights, Normalizer.from_tensors(t))

    def rebind(self, weights: list[np.ndarray]) -> None:
        self.weights = weights

    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim == 1:
            x = self._x
            np.subtract(obs, self._mean, out=x)
            np.multiply(x, self._inv_std, out=x)
            h = x
            n = len(self.weights) // 2
            for i in range(n):
                out = self._bufs[i]
                np.matmul(h, self.weights[2 * i], out=out)
                np.add(out, self.weights[2 * i + 1], out=out)
                if i < n - 1:
                    np.maximum(out, 0.0, out=out)
                h = out
            a = np.tanh(h)
            a *= self._half
            a += self._centre
            return a
        x = (obs - self._mean) * self._inv_std
        n = len(self.weights) // 2
        for i in range(n):
            x = x @ self.weights[2 * i] + self.weights[2 * i + 1]
            if i < n - 1:
                np.maximum(x, 0.0, out=x)
        return (np.tanh(x) * self._half + self._centre).astype(np.float32)
