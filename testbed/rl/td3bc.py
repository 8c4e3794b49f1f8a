"""TD3+BC (Fujimoto and Gu, 2021), written for speed on one or two CPU cores.

Who does what: ``TD3BCConfig`` holds every hyper-parameter; ``Normalizer``
holds the observation mean/std and the per-dimension action scaling that map
physical units to what the networks see; ``ReplayBuffer`` preloads a dataset as
normalised tensors and samples batches into preallocated buffers; ``TD3BC``
owns the networks, their targets and Adam states, and runs ``update``.

The math is the reference's (sfujim/TD3_BC ``TD3_BC.py``, CORL
``algorithms/offline/td3_bc.py``, d3rlpy ``TD3PlusBC``):

* twin critics ``Q_k(s, a)``, ``k = 1, 2``, MLP ``[S+A] -> 256 -> 256 -> 1``
  (ReLU); actor ``S -> 256 -> 256 -> A`` (ReLU, tanh output), PyTorch's
  ``nn.Linear`` initialisation, the same parameter counts as the reference;
* target ``y = r + gamma * (1 - terminal) * min_k Q'_k(s', clip(pi'(s') +
  clip(N(0, 0.2), -0.5, 0.5), -1, 1))`` in the scaled action space [-1, 1];
* critic loss ``sum_k mean((Q_k(s, a) - y)^2)``, Adam lr 3e-4;
* every ``policy_freq`` (2) steps: actor loss ``-lambda_eff * mean Q_1(s,
  pi(s)) + mean((pi(s) - a)^2)``, Adam lr 3e-4, then soft target updates
  ``theta' <- tau * theta + (1 - tau) * theta'`` (tau 0.005) of both critics
  and the actor;
* ``form="normalized"`` (default): ``lambda_eff = lambda / mean|Q_1(s,
  pi(s))|`` (detached), where the LDT paper's lambda plays the part of TD3+BC's
  alpha; ``form="raw"``: ``lambda_eff = lambda``, the paper's equation
  ``pi = argmax E[lambda * Q(s, pi(s)) - (pi(s) - a)^2]`` as written.

What makes it fast (the arithmetic is unchanged): the forward and backward
passes are written out by hand (an MLP's gradients are a few lines per layer)
into preallocated buffers, so there is no autograd graph and no allocation per
step; the actor step does not compute the critic weight gradients that the
reference computes and throws away; both critics live in one tensor per layer
(weights shaped ``(2, in, out)``), each member's product its own ``mm`` (as
fast as one ``bmm`` here, and the two members can run on two threads, see
``train_steps(workers=2)``); each network's parameters, gradients and Adam
moments live in one flat tensor, so Adam is one fused kernel
(``torch._fused_adam_``) and a soft target update is one ``lerp_``; batches
are drawn with ``torch.randint`` and ``index_select`` from preloaded tables;
losses are summed as tensors and read only when asked for. What is left is
the matrix products themselves: about 215 M multiply-adds per step at batch 256
(256 x 256 layers), 3.5 ms at the ~124 GFLOP/s one core of this machine's CPU
reaches in float32, so one core tops out near 280 steps/s whatever the
framework; ``matmul_precision="bf16"`` is standard mixed precision instead
(float32 master weights, Adam and losses; bf16 weight copies refreshed once
per optimizer step, bf16 activations and gradients through every layer but
the last, on the CPU's AMX / AVX512-BF16 units; not bit-faithful, see the
field). Either precision runs on one or two workers.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from testbed.errors import UserError

__all__ = [
    "FORMS",
    "bf16_native",
    "TD3BCConfig",
    "Normalizer",
    "ReplayBuffer",
    "Batch",
    "TD3BC",
    "NumpyPolicy",
    "actor_param_shapes",
    "critic_param_shapes",
]

FORMS = ("normalized", "raw")
PRECISIONS = ("fp32", "bf16")
BF16 = torch.bfloat16
# oneDNN's linear with the bias and ReLU fused (bf16 in, bf16 out, f32 accumulation):
# saves the bias broadcast and the ReLU pass over bf16 tensors, which are slow in aten
_MKLDNN = getattr(torch.ops, "mkldnn", None)


def bf16_native() -> bool:
    """Whether this CPU multiplies bfloat16 in hardware (AVX512-BF16 or AMX, as oneDNN
    sees it). Without it "bf16" still computes the same mixed-precision arithmetic,
    emulated: a 256 x 256 x 256 product then takes ~25 ms instead of ~0.4 ms in float32."""
    try:
        return bool(_MKLDNN._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


_LINEAR_RELU = _MKLDNN._linear_pointwise if bf16_native() else None
N_CRITICS = 2  # TD3's twin critics
_RELU_BWD = torch.ops.aten.threshold_backward.grad_input  # relu': grad where the output > 0
_TANH_BWD = torch.ops.aten.tanh_backward.grad_input  # tanh': grad * (1 - y^2)
ADAM_BETAS = (0.9, 0.999)  # torch.optim.Adam's defaults, as in the reference
ADAM_EPS = 1e-8


@dataclass(frozen=True)
class TD3BCConfig:
    """Hyper-parameters of TD3+BC; the defaults are the reference's."""

    obs_dim: int = 36
    """Observation size: the encoder's ``[s_ego, s_LF, s_MF, s_RF]``, 4 x 9."""

    act_dim: int = 3
    """Action size: ``[v_x, v_y, yaw_rate]`` in m/s, m/s, rad/s."""

    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the actor and of each critic (ReLU)."""

    lambda_: float = 2.5
    """The paper's lambda. In form "normalized" it plays TD3+BC's alpha
    (``lambda_eff = lambda_ / mean|Q|``; 2.5 in Fujimoto and Gu, 0.05 / 0.5 in the
    LDT paper); in form "raw" it multiplies Q directly."""

    form: Literal["normalized", "raw"] = "normalized"
    """How lambda_ enters the actor loss: "normalized" or "raw" (see module doc)."""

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

    matmul_precision: Literal["fp32", "bf16"] = "fp32"
    """"fp32" (default): IEEE float32 products everywhere, the reference's arithmetic.
    "bf16": standard mixed precision. Float32 master weights, Adam moments,
    targets and losses; a bfloat16 copy of each network's flat parameters,
    refreshed by one cast after every optimizer step and soft target update;
    every layer but the last runs on bfloat16 tensors (the batch's bf16 copy or
    the previous bf16 activation, bias and ReLU fused through oneDNN, float32
    accumulation on the CPU's AMX / AVX512-BF16 units), and so do the gradients
    below the last layer; the last layer (hidden -> Q or action), its input
    gradient and ReLU mask stay float32 (rounded once to bf16 below it); weight
    gradients come out of bf16 products and are widened into the float32 flat
    gradient. Same algorithm and parameter count, not bit-faithful (relative
    error ~3e-3 per product); ``critic_q``, ``policy`` and ``act`` always run in
    float32 on the master weights."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
        problems = []
        if self.form not in FORMS:
            problems.append(f"form {self.form!r} is not one of {FORMS}")
        if self.matmul_precision not in PRECISIONS:
            problems.append(f"matmul_precision {self.matmul_precision!r} is not one of {PRECISIONS}")
        if self.action_scaling not in ("minmax", "quantile"):
            problems.append(f"action_scaling {self.action_scaling!r} is not 'minmax' or 'quantile'")
        for name in ("obs_dim", "act_dim", "policy_freq", "batch_size"):
            if int(getattr(self, name)) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.hidden_sizes or min(self.hidden_sizes) < 1:
            problems.append(f"hidden_sizes must be positive, got {self.hidden_sizes}")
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
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TD3BCConfig":
        """Inverse of ``to_dict``; an unknown key is an error."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise UserError(f"TD3BCConfig: unknown keys {unknown}")
        d = dict(d)
        if "hidden_sizes" in d:
            d["hidden_sizes"] = tuple(d["hidden_sizes"])
        return cls(**d)


# --------------------------------------------------------------------------
# parameter layout: each network is one flat float32 tensor, layers are views.
# Weights are stored (in, out) so that a layer is ``x @ W + b`` (torch.addmm).


def actor_param_shapes(cfg: TD3BCConfig) -> list[tuple[str, tuple[int, ...]]]:
    """Names and shapes of the actor's tensors, in flat-buffer order."""
    sizes = [cfg.obs_dim, *cfg.hidden_sizes, cfg.act_dim]
    out: list[tuple[str, tuple[int, ...]]] = []
    for i in range(len(sizes) - 1):
        out.append((f"actor.{i}.weight", (sizes[i], sizes[i + 1])))
        out.append((f"actor.{i}.bias", (sizes[i + 1],)))
    return out


def critic_param_shapes(cfg: TD3BCConfig) -> list[tuple[str, tuple[int, ...]]]:
    """Names and shapes of the twin critics' tensors (ensemble axis first)."""
    sizes = [cfg.obs_dim + cfg.act_dim, *cfg.hidden_sizes, 1]
    out: list[tuple[str, tuple[int, ...]]] = []
    for i in range(len(sizes) - 1):
        out.append((f"critic.{i}.weight", (N_CRITICS, sizes[i], sizes[i + 1])))
        out.append((f"critic.{i}.bias", (N_CRITICS, 1, sizes[i + 1])))
    return out


def _views(flat: torch.Tensor, shapes: list[tuple[str, tuple[int, ...]]]) -> list[torch.Tensor]:
    views, off = [], 0
    for _, shape in shapes:
        n = math.prod(shape)
        views.append(flat[off : off + n].view(shape))
        off += n
    assert off == flat.numel()
    return views


def _numel(shapes: list[tuple[str, tuple[int, ...]]]) -> int:
    return sum(math.prod(s) for _, s in shapes)


def _init_linear_(weights: list[torch.Tensor], gen: torch.Generator) -> None:
    """nn.Linear's default init: weight and bias ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    for i in range(0, len(weights), 2):
        w, b = weights[i], weights[i + 1]
        fan_in = w.shape[-2]
        bound = 1.0 / math.sqrt(fan_in)
        w.uniform_(-bound, bound, generator=gen)
        b.uniform_(-bound, bound, generator=gen)


class _Adam:
    """Adam over one flat parameter tensor; the math of torch.optim.Adam (no weight decay).

    Its state (step, exp_avg, exp_avg_sq) is three plain tensors, so a
    checkpoint holds it in safetensors without pickling anything.
    """

    def __init__(self, param: torch.Tensor, grad: torch.Tensor, lr: float) -> None:
        self.param, self.grad, self.lr = param, grad, float(lr)
        self.exp_avg = torch.zeros_like(param)
        self.exp_avg_sq = torch.zeros_like(param)
        self.step_t = torch.zeros((), dtype=torch.float32)
        self._fused = hasattr(torch, "_fused_adam_")

    def step(self) -> None:
        b1, b2 = ADAM_BETAS
        if self._fused:
            self.step_t.add_(1)
            torch._fused_adam_(
                [self.param], [self.grad], [self.exp_avg], [self.exp_avg_sq], [], [self.step_t],
                lr=self.lr, beta1=b1, beta2=b2, weight_decay=0.0, eps=ADAM_EPS,
                amsgrad=False, maximize=False,
            )
            return
        # torch.optim.Adam's single-tensor path, for builds without the fused kernel
        self.step_t.add_(1)
        step = float(self.step_t)
        self.exp_avg.lerp_(self.grad, 1 - b1)
        self.exp_avg_sq.mul_(b2).addcmul_(self.grad, self.grad, value=1 - b2)
        bias1 = 1 - b1**step
        bias2_sqrt = math.sqrt(1 - b2**step)
        denom = (self.exp_avg_sq.sqrt() / bias2_sqrt).add_(ADAM_EPS)
        self.param.addcdiv_(self.exp_avg, denom, value=-self.lr / bias1)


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
    def fit(cls, observations: np.ndarray, actions: np.ndarray, cfg: TD3BCConfig) -> "Normalizer":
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
    def from_tensors(cls, t: dict[str, torch.Tensor]) -> "Normalizer":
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
    """A fixed dataset held as three float32 tables: [s | a], s', [r | 1 - terminal].

    Timeouts are not terminals: the target bootstraps through them, as in
    the reference (``not_done = 1 - terminals``).
    """

    def __init__(
        self,
        norm: Normalizer,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        terminals: np.ndarray,
    ) -> None:
        n = len(observations)
        if n == 0:
            raise UserError("ReplayBuffer: the dataset holds no transitions")
        s = norm.encode(observations)
        a = norm.scale(actions)
        s2 = norm.encode(next_observations)
        r = np.asarray(rewards, np.float32).reshape(n, 1)
        nd = 1.0 - np.asarray(terminals, np.float32).reshape(n, 1)
        self.sa = torch.from_numpy(np.ascontiguousarray(np.concatenate([s, a], 1)))
        # s' padded with A zero columns: sampled straight into the [s' | a'] buffer
        self.s2a = torch.from_numpy(np.ascontiguousarray(np.concatenate([s2, np.zeros_like(a)], 1)))
        self.rd = torch.from_numpy(np.ascontiguousarray(np.concatenate([r, nd], 1)))
        self.size = n
        self.obs_dim = s.shape[1]

    def sample_batch(self, batch_size: int, gen: torch.Generator) -> Batch:
        """A fresh Batch (allocating); the training loop samples in place instead."""
        idx = torch.randint(0, self.size, (batch_size,), generator=gen)
        sa = self.sa.index_select(0, idx)
        rd = self.rd.index_select(0, idx)
        S = self.obs_dim
        s2 = self.s2a.index_select(0, idx)[:, :S]
        return Batch(sa[:, :S], sa[:, S:], rd[:, :1], s2, rd[:, 1:])


# --------------------------------------------------------------------------
# the algorithm


class _Helper:
    """A second thread that runs one callable at a time for the main thread.

    torch releases the GIL inside its kernels, so the two threads' matrix
    products run at the same time; each thread uses one torch (OpenMP) thread.
    """

    def __init__(self) -> None:
        self._go = threading.Semaphore(0)
        self._done = threading.Semaphore(0)
        self._task = None
        self._exc: BaseException | None = None
        self._thread = threading.Thread(target=self._loop, name="td3bc-helper", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        torch.set_num_threads(1)  # per-thread OpenMP setting: one core each
        while True:
            self._go.acquire()
            task = self._task
            if task is None:
                self._done.release()
                return
            try:
                with torch.no_grad():
                    task()
            except BaseException as e:  # handed to the main thread
                self._exc = e
            self._done.release()

    def submit(self, fn) -> None:
        self._task = fn
        self._go.release()

    def wait(self) -> None:
        self._done.acquire()
        if self._exc is not None:
            e, self._exc = self._exc, None
            raise e

    def close(self) -> None:
        self._task = None
        self._go.release()
        self._thread.join()


class TD3BC:
    """TD3+BC with twin critics as one ensemble, hand-written gradients, flat Adam.

    ``update(batch)`` does one gradient step and returns floats;
    ``train_steps(buffer, n)`` does ``n`` steps drawing from a ReplayBuffer
    and returns the mean of each figure; ``act(obs)`` maps physical
    observations to physical actions.
    """

    STAT_NAMES = ("critic_loss", "mean_q", "actor_loss", "lambda_eff", "bc_mse")

    def __init__(self, cfg: TD3BCConfig, norm: Normalizer, seed: int = 0) -> None:
        self.cfg = cfg
        self.norm = norm
        self.seed = int(seed)
        S, A, B = cfg.obs_dim, cfg.act_dim, cfg.batch_size
        if norm.obs_mean.shape != (S,) or norm.act_low.shape != (A,):
            raise UserError(
                f"TD3BC: normaliser shapes {norm.obs_mean.shape}/{norm.act_low.shape} "
                f"do not match obs_dim {S} / act_dim {A}"
            )
        self._a_shapes = actor_param_shapes(cfg)
        self._c_shapes = critic_param_shapes(cfg)
        na, nc = _numel(self._a_shapes), _numel(self._c_shapes)
        self.actor_flat = torch.zeros(na)
        self.critic_flat = torch.zeros(nc)
        self.actor_grad_flat = torch.zeros(na)
        self.critic_grad_flat = torch.zeros(nc)
        self.actor = _views(self.actor_flat, self._a_shapes)
        self.critic = _views(self.critic_flat, self._c_shapes)
        self.actor_grad = _views(self.actor_grad_flat, self._a_shapes)
        self.critic_grad = _views(self.critic_grad_flat, self._c_shapes)
        init_gen = torch.Generator().manual_seed(self.seed)
        _init_linear_(self.actor, init_gen)
        # two critics initialised one after the other, like two nn.Linear stacks
        for k in range(N_CRITICS):
            _init_linear_([t[k] for t in self.critic], init_gen)
        self.actor_target_flat = self.actor_flat.clone()
        self.critic_target_flat = self.critic_flat.clone()
        self.actor_target = _views(self.actor_target_flat, self._a_shapes)
        self.critic_target = _views(self.critic_target_flat, self._c_shapes)
        self.actor_opt = _Adam(self.actor_flat, self.actor_grad_flat, cfg.actor_lr)
        self.critic_opt = _Adam(self.critic_flat, self.critic_grad_flat, cfg.critic_lr)
        self.gen = torch.Generator().manual_seed(self.seed + 1)
        self.total_it = 0
        self._bf16 = cfg.matmul_precision == "bf16"
        if self._bf16:
            # bfloat16 copies of the flat parameters (views per layer), refreshed
            # after every change of their float32 masters (_refresh_bf16)
            self.actor_bf = self.actor_flat.to(BF16)
            self.critic_bf = self.critic_flat.to(BF16)
            self.actor_target_bf = self.actor_target_flat.to(BF16)
            self.critic_target_bf = self.critic_target_flat.to(BF16)
        self._alloc(B)
        self._stats = torch.zeros(len(self.STAT_NAMES))
        self._n_critic = 0
        self._n_actor = 0
        self._np_policy: NumpyPolicy | None = None
        self._lam_raw = torch.tensor(float(cfg.lambda_))
        self._worker: _Helper | None = None

    # ---- construction helpers
    @classmethod
    def from_dataset(
        cls, cfg: TD3BCConfig, observations: np.ndarray, actions: np.ndarray, seed: int = 0
    ) -> "TD3BC":
        return cls(cfg, Normalizer.fit(observations, actions, cfg), seed)

    def make_buffer(self, observations, actions, rewards, next_observations, terminals) -> ReplayBuffer:
        return ReplayBuffer(self.norm, observations, actions, rewards, next_observations, terminals)

    def _alloc(self, B: int) -> None:
        cfg = self.cfg
        S, A, K = cfg.obs_dim, cfg.act_dim, N_CRITICS
        H = cfg.hidden_sizes
        z = torch.zeros
        self._idx = torch.zeros(B, dtype=torch.int64)
        self._sa = z(B, S + A)  # [s | a] of the batch
        self._s2a2 = z(B, S + A)  # [s' | a'] of the target
        self._rd = z(B, 2)  # [r | 1 - terminal]
        self._noise = z(B, A)
        self._y = z(B, 1)
        self._qmin = z(B, 1)
        # hidden activations and gradients: bfloat16 in mixed precision
        hd = {"dtype": BF16} if self._bf16 else {}
        # the last hidden activation feeds the float32 last layer: float32
        ha = [{} if i == len(H) - 1 else hd for i in range(len(H))]
        # activations: target actor, target critics, critics, actor, Q1 path
        self._ta_h = [z(B, h, **ha[i]) for i, h in enumerate(H)] + [z(B, A)]
        self._tc_h = [z(K, B, h, **ha[i]) for i, h in enumerate(H)] + [z(K, B, 1)]
        self._c_h = [z(K, B, h, **ha[i]) for i, h in enumerate(H)] + [z(K, B, 1)]
        self._a_h = [z(B, h, **ha[i]) for i, h in enumerate(H)] + [z(B, A)]
        self._q1_h = [z(B, h, **ha[i]) for i, h in enumerate(H)] + [z(B, 1)]
        # gradient scratch
        self._c_g = [z(K, B, h, **hd) for h in H]
        self._q1_g = [z(B, h, **hd) for h in H]
        self._a_g = [z(B, h, **hd) for h in H]
        if self._bf16:  # bf16 copies of the batch's inputs and of pi(s)
            self._sa_b, self._s2a2_b = z(B, S + A, **hd), z(B, S + A, **hd)
            self._s_b, self._s2_b = z(B, S, **hd), z(B, S, **hd)
            self._spi_b = z(B, S + A, **hd)  # [s | pi(s)] for Q_1(s, pi(s))
        self._gpi = z(B, A)
        self._tmp = z(B, A)
        self._B = B
        self._tcache: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self._bcache: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self._member_views()

    def _member_views(self) -> None:
        """Per-critic views (biases flattened to 1-D) into the ensemble tensors."""

        def member(ts: list[torch.Tensor], k: int) -> list[torch.Tensor]:
            return [t[k].view(-1) if i % 2 else t[k] for i, t in enumerate(ts)]

        K = N_CRITICS
        self._cP = [member(self.critic, k) for k in range(K)]
        self._cG = [member(self.critic_grad, k) for k in range(K)]
        self._ctP = [member(self.critic_target, k) for k in range(K)]
        self._c_hk = [[a[k] for a in self._c_h] for k in range(K)]
        self._tc_hk = [[a[k] for a in self._tc_h] for k in range(K)]
        self._c_gk = [[g[k] for g in self._c_g] for k in range(K)]
        # views the step uses, made once (a view costs a few microseconds per call)
        S, B = self.cfg.obs_dim, self._B
        sa, s2a2 = self._sa, self._s2a2
        self._s, self._a = sa[:, :S], sa[:, S:]
        self._s2, self._a2 = s2a2[:, :S], s2a2[:, S:]
        self._r, self._nd = self._rd[:, :1], self._rd[:, 1:]
        C = self._cP[0]
        self._c0_ws, self._c0_wa = C[0][:S], C[0][S:]  # Q_1's first layer: s rows, a rows
        self._c0_w_last = C[-2].view(1, -1)  # (1, H): W_last^T of Q_1
        pi = self._a_h[-1]
        half = B // 2
        # bfloat16 twins of the parameter lists (same layer views), keyed by the list
        self._bf_of: dict[int, list[torch.Tensor]] = {}
        if self._bf16:
            a_shapes, c_shapes = self._a_shapes, self._c_shapes

            def cmember(flat: torch.Tensor, k: int) -> list[torch.Tensor]:
                return [t[k].view(-1) if i % 2 else t[k] for i, t in enumerate(_views(flat, c_shapes))]

            self._bf_of[id(self.actor)] = _views(self.actor_bf, a_shapes)
            self._bf_of[id(self.actor_target)] = _views(self.actor_target_bf, a_shapes)
            for k in range(K):
                self._bf_of[id(self._cP[k])] = cmember(self.critic_bf, k)
                self._bf_of[id(self._ctP[k])] = cmember(self.critic_target_bf, k)
        if self._bf16:
            self._xb = {id(self._sa): self._sa_b, id(self._s): self._s_b, id(self._s2): self._s2_b,
                        id(self._s2a2): self._s2a2_b}
            self._c0_wa_b = self._bf_of[id(C)][0][S:]
            self._q1_halves_b = [self._spi_b[lo:hi] for lo, hi in ((0, B // 2), (B // 2, B))]
        self._q1_halves = [
            (lo, hi, self._s[lo:hi], pi[lo:hi], [t[lo:hi] for t in self._q1_h], [t[lo:hi] for t in self._q1_g],
             self._gpi[lo:hi], self._c0_w_last.expand(hi - lo, -1))
            for lo, hi in ((0, half), (half, B))
        ]

    def _t(self, x: torch.Tensor) -> torch.Tensor:
        """``x.t()`` of a persistent tensor, made once."""
        hit = self._tcache.get(id(x))
        if hit is None or hit[0] is not x:
            hit = self._tcache[id(x)] = (x, x.t())
        return hit[1]

    # ---- forward and backward passes (no autograd anywhere: nothing requires grad)
    def _twin(self, x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """A buffer of ``x``'s shape in ``dtype``, paired with the persistent tensor ``x``, made once."""
        key = (id(x), dtype)
        hit = self._bcache.get(key)
        if hit is None or hit[0] is not x:
            hit = self._bcache[key] = (x, torch.empty(x.shape, dtype=dtype))
        return hit[1]

    def _refresh_bf16(self, *which: str) -> None:
        """Re-cast the bfloat16 copies of the named flat parameters (all when none named)."""
        if not self._bf16:
            return
        for name in which or ("actor", "critic", "actor_target", "critic_target"):
            getattr(self, f"{name}_bf").copy_(getattr(self, f"{name}_flat"))

    def _mlp(self, x: torch.Tensor, params: list[torch.Tensor], outs: list[torch.Tensor],
             lowp: bool | None = None) -> torch.Tensor:
        """ReLU MLP into preallocated ``outs``; last layer linear. x @ W + b."""
        if self._bf16 if lowp is None else lowp:
            return self._mlp_lp(x, params, outs)
        h = x
        n = len(params) // 2
        for i in range(n):
            torch.addmm(params[2 * i + 1], h, params[2 * i], out=outs[i])
            h = outs[i]
            if i < n - 1:
                h.relu_()
        return h

    def _backward(self, x, g, P, G, acts, gs, top: int | None = None, stop: int = 0,
                  weights_at_stop: bool = True) -> torch.Tensor:
        """Backward through layers ``top`` (default the last) down to ``stop`` of a ReLU
        MLP: weight and bias gradients into ``G`` (at ``stop`` only if
        ``weights_at_stop``), starting from ``g`` = dL/d(pre-activation of layer
        ``top``); returns dL/d(pre-activation of layer ``stop``). x @ W + b layout."""
        if self._bf16:
            return self._backward_lp(x, g, P, G, acts, gs, top, stop, weights_at_stop)
        n = len(P) // 2
        top = n - 1 if top is None else top
        for i in range(top, stop - 1, -1):
            if i > stop or weights_at_stop:
                self._weight_grad(i, x, g, G, acts)
            if i > stop:
                gi = gs[i - 1]
                torch.mm(g, self._t(P[2 * i]), out=gi)
                _RELU_BWD(gi, acts[i - 1], 0.0, grad_input=gi)
                g = gi
        return g

    def _weight_grad(self, i: int, x, g, G, acts) -> None:
        """dW_i and db_i alone (the other half of a split layer)."""
        if self._bf16:
            return self._weight_grad_lp(i, x, g, G, acts)
        a_in = acts[i - 1] if i > 0 else x
        torch.mm(self._t(a_in), g, out=G[2 * i])
        torch.sum(g, 0, out=G[2 * i + 1])

    # ---- the same passes in mixed precision (matmul_precision "bf16")
    #
    # Every layer but the last runs on bfloat16 tensors: its input (the batch's
    # bf16 copy or the previous layer's bf16 activation), the bf16 weight copy,
    # a bf16 output with float32 accumulation inside the product; ReLU in place.
    # The last layer (hidden -> Q or action) is float32 on a float32 copy of the
    # last hidden activation. Backward: the last layer's input gradient and its
    # ReLU mask in float32 (its bias gradient summed there), then rounded once
    # to bf16; below it, bf16 gradients; each weight gradient comes out of a bf16
    # product and is widened into the float32 flat gradient. Conversions happen
    # only at those two boundaries (a few 256 x 256 casts per network and step).

    def _lin_relu(self, h: torch.Tensor, W: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """``relu(h @ W + b)`` on bf16 tensors, a new bf16 tensor (W stored (in, out))."""
        if _LINEAR_RELU is not None:
            return _LINEAR_RELU(h, self._t(W), b, "relu", [], "")
        return torch.addmm(b, h, W).relu_()

    def _hidden_lp(self, h: torch.Tensor, Pb: list[torch.Tensor], outs: list[torch.Tensor], first: int = 0) -> None:
        """Layers ``first`` .. n-2 in bf16 from the bf16 input ``h``: activations below the
        last hidden one are the bf16 results themselves (the list entries are rebound);
        the last hidden one is widened into its float32 buffer."""
        n = len(Pb) // 2
        for i in range(first, n - 1):
            h = self._lin_relu(h, Pb[2 * i], Pb[2 * i + 1])
            if i < n - 2:
                outs[i] = h
            else:
                outs[i].copy_(h)

    def _mlp_lp(self, x, P, outs) -> torch.Tensor:
        self._hidden_lp(self._xb[id(x)], self._bf_of[id(P)], outs)
        n = len(P) // 2
        torch.addmm(P[-1], outs[n - 2], P[-2], out=outs[n - 1])
        return outs[n - 1]

    def _backward_lp(self, x, g, P, G, acts, gs, top, stop, weights_at_stop) -> torch.Tensor:
        n = len(P) // 2
        top = n - 1 if top is None else top
        for i in range(top, stop - 1, -1):
            if i > stop or weights_at_stop:
                self._weight_grad_lp(i, x, g, G, acts)
            if i > stop:
                gi = gs[i - 1]
                if i == n - 1:  # float32 layer, then one rounding of its input gradient
                    gf = self._twin(gi, torch.float32)
                    torch.mm(g, self._t(P[2 * i]), out=gf)
                    _RELU_BWD(gf, acts[i - 1], 0.0, grad_input=gf)
                    gi.copy_(gf)
                else:
                    torch.mm(g, self._t(self._bf_of[id(P)][2 * i]), out=gi)
                    _RELU_BWD(gi, acts[i - 1], 0.0, grad_input=gi)
                g = gi
        return g

    def _weight_grad_lp(self, i: int, x, g, G, acts) -> None:
        n = len(G) // 2
        if i == n - 1:  # float32 layer on the float32 copy of its input
            torch.mm(self._t(acts[i - 1]), g, out=G[2 * i])
            torch.sum(g, 0, out=G[2 * i + 1])
            return
        a_in = acts[i - 1] if i > 0 else self._xb[id(x)]
        wb = self._twin(G[2 * i], BF16)
        torch.mm(self._t(a_in), g, out=wb)
        G[2 * i].copy_(wb)  # widened into the float32 flat gradient
        if i == n - 2:  # the float32 gradient this bf16 one was rounded from
            torch.sum(self._twin(g, torch.float32), 0, out=G[2 * i + 1])
        else:  # summed in bf16 (float accumulation inside), widened
            db = self._twin(G[2 * i + 1], BF16)
            torch.sum(g, 0, out=db)
            G[2 * i + 1].copy_(db)

    def critic_q(self, obs_n: torch.Tensor, act_s: torch.Tensor, target: bool = False) -> torch.Tensor:
        """Q of both critics, shape (2, B, 1), for normalised obs and scaled actions (allocates)."""
        x = torch.cat([obs_n, act_s], 1)
        members = self._ctP if target else self._cP
        out = []
        for P in members:
            outs = [torch.empty(x.shape[0], p.shape[-1]) for p in P[0::2]]
            out.append(self._mlp(x, P, outs, lowp=False).clone())
        return torch.stack(out)

    def policy(self, obs_n: torch.Tensor, target: bool = False) -> torch.Tensor:
        """Scaled action in [-1, 1] for normalised observations (B, S) (allocates)."""
        params = self.actor_target if target else self.actor
        outs = [torch.empty(obs_n.shape[0], p.shape[-1]) for p in params[0::2]]
        return self._mlp(obs_n, params, outs, lowp=False).tanh_().clone()

    # ---- one gradient step, in phases of two halves each
    #
    # Each phase has a main half and a helper half that touch disjoint buffers.
    # With one worker both halves run here, main first; with two workers the
    # helper half runs on a second thread at the same time. The values are the
    # same either way (same ops, same inputs), so the worker count is not part
    # of the configuration.

    def _run(self, main, helper) -> None:
        w = self._worker
        if w is None:
            main()
            helper()
        else:
            w.submit(helper)
            try:
                main()
            finally:
                w.wait()

    def _step(self, noise_given: bool = False) -> None:
        cfg = self.cfg
        B = self._B
        self.total_it += 1
        actor_step = self.total_it % cfg.policy_freq == 0
        sa, s2a2 = self._sa, self._s2a2
        s, a, s2, a2, r, nd = self._s, self._a, self._s2, self._a2, self._r, self._nd

        if self._bf16:  # bf16 copies of the inputs (a' columns once a' is known)
            self._sa_b.copy_(sa)
            self._s_b.copy_(s)
            self._s2_b.copy_(s2)
            self._s2a2_b[:, : cfg.obs_dim].copy_(s2)

        # phase 1: a' = clip(pi'(s') + clip(eps, -c, c), -1, 1) | Q_2(s, a)
        def target_action() -> None:
            pi2 = self._mlp(s2, self.actor_target, self._ta_h).tanh_()
            if not noise_given:
                torch.randn(self._noise.shape, generator=self.gen, out=self._noise)
                self._noise.mul_(cfg.policy_noise)
            self._noise.clamp_(-cfg.noise_clip, cfg.noise_clip)
            torch.add(pi2, self._noise, out=self._tmp)
            a2.copy_(self._tmp).clamp_(-1.0, 1.0)
            if self._bf16:
                self._s2a2_b[:, cfg.obs_dim :].copy_(a2)

        self._run(target_action, lambda: self._mlp(sa, self._cP[1], self._c_hk[1]))

        # phase 2: Q'_1(s', a'), Q_1(s, a) | Q'_2(s', a') and, on actor steps, pi(s)
        def main2() -> None:
            self._mlp(s2a2, self._ctP[0], self._tc_hk[0])
            self._mlp(sa, self._cP[0], self._c_hk[0])

        def helper2() -> None:
            self._mlp(s2a2, self._ctP[1], self._tc_hk[1])
            if actor_step:
                self._mlp(s, self.actor, self._a_h).tanh_()

        self._run(main2, helper2)

        # y = r + gamma * not_done * min_k Q'_k;  loss = sum_k mean((Q_k - y)^2)
        qt, q = self._tc_h[-1], self._c_h[-1]  # (K, B, 1)
        torch.amin(qt, 0, out=self._qmin)
        torch.addcmul(r, nd, self._qmin, value=cfg.gamma, out=self._y)
        st = self._stats
        st[1].add_(q.sum(), alpha=1.0 / q.numel())
        diff = q.sub_(self._y)  # Q no longer needed: reuse as (Q - y)
        st[0].add_(torch.dot(diff.view(-1), diff.view(-1)), alpha=1.0 / B)
        g = diff.mul_(2.0 / B)  # dL/dQ_k

        # phase 3: critic 1 gradients | critic 2 gradients
        self._run(
            lambda: self._backward(sa, g[0], self._cP[0], self._cG[0], self._c_hk[0], self._c_gk[0]),
            lambda: self._backward(sa, g[1], self._cP[1], self._cG[1], self._c_hk[1], self._c_gk[1]),
        )
        self.critic_opt.step()
        self._refresh_bf16("critic")
        self._n_critic += 1

        if actor_step:
            self._actor_step(s, a)
            self.actor_target_flat.lerp_(self.actor_flat, cfg.tau)
            self._refresh_bf16("actor_target")

    def _actor_step(self, s: torch.Tensor, a: torch.Tensor) -> None:
        cfg = self.cfg
        A, B = cfg.act_dim, self._B
        pi = self._a_h[-1]  # tanh(u), computed in phase 2
        C = self._cP[0]  # Q_1 after this step's critic update
        h = self._q1_h
        n = len(C) // 2
        st = self._stats
        gpi = self._gpi

        # phase 4a, by batch halves: Q_1(s, pi) and d(-mean Q_1 / 1)/dpi for rows [0, B/2)
        # | the same for rows [B/2, B), then the critic's soft target update.
        # dL/dQ = -lambda_eff / B on every row and the backward pass is linear in
        # it, so it runs with -1 / B and the result is scaled by lambda_eff once
        # both halves' |Q| are known.
        ws, wa, wa_t = self._c0_ws, self._c0_wa, self._t(self._c0_wa)

        def q1_half(part: int) -> None:
            lo, hi, s_r, pi_r, hh, gg, gpi_r, w_last = self._q1_halves[part]
            torch.addmm(C[1], s_r, ws, out=hh[0])  # first layer: s rows and a rows of W
            hh[0].addmm_(pi_r, wa)
            hh[0].relu_()
            for i in range(1, n):
                torch.addmm(C[2 * i + 1], hh[i - 1], C[2 * i], out=hh[i])
                if i < n - 1:
                    hh[i].relu_()
            torch.mul(w_last, -1.0 / B, out=gg[n - 2])
            for i in range(n - 1, 0, -1):
                gi = gg[i - 1]
                if i < n - 1:
                    torch.mm(gg[i], self._t(C[2 * i]), out=gi)
                _RELU_BWD(gi, hh[i - 1], 0.0, grad_input=gi)
            torch.mm(gg[0], wa_t, out=gpi_r)

        if self._bf16:
            q1_half = self._q1_half_lp
            self._spi_b[:, : cfg.obs_dim].copy_(self._s_b)
            self._spi_b[:, cfg.obs_dim :].copy_(pi)

        def helper4a() -> None:
            q1_half(1)
            self.critic_target_flat.lerp_(self.critic_flat, cfg.tau)
            self._refresh_bf16("critic_target")

        self._run(lambda: q1_half(0), helper4a)
        Q = h[n - 1]  # (B, 1)
        lam = cfg.lambda_ / Q.abs().mean() if cfg.form == "normalized" else self._lam_raw
        torch.sub(pi, a, out=self._tmp)  # pi - a
        bc = torch.dot(self._tmp.view(-1), self._tmp.view(-1)) / (B * A)
        st[2].add_(bc - lam * Q.mean())
        st[3].add_(lam)
        st[4].add_(bc)
        gpi.mul_(lam).add_(self._tmp, alpha=2.0 / (B * A))  # lambda_eff * dQ-term + the BC term
        _TANH_BWD(gpi, pi, grad_input=gpi)  # d/du tanh = 1 - pi^2
        # the actor's top layer(s); with two or more hidden layers the last
        # hidden x hidden layer is split over phase 4b
        split = n >= 3
        self._dz = self._backward(s, gpi, self.actor, self.actor_grad, self._a_h, self._a_g,
                                  stop=n - 2 if split else 0, weights_at_stop=not split)

        # phase 4b: the layers below | dW, db of the last hidden x hidden layer
        if n >= 3:
            k, dz = n - 2, self._dz
            Wk = self._bf_of[id(self.actor)][2 * k] if self._bf16 else self.actor[2 * k]

            def main4b() -> None:
                gi = self._a_g[k - 1]
                torch.mm(dz, self._t(Wk), out=gi)
                _RELU_BWD(gi, self._a_h[k - 1], 0.0, grad_input=gi)
                self._backward(s, gi, self.actor, self.actor_grad, self._a_h, self._a_g, top=k - 1, stop=0)

            self._run(main4b, lambda: self._weight_grad(k, s, dz, self.actor_grad, self._a_h))
        self.actor_opt.step()
        self._refresh_bf16("actor")
        self._n_actor += 1

    def _q1_half_lp(self, part: int) -> None:
        """Q_1(s, pi) and -(1/B) dQ_1/dpi on one half of the batch, in mixed precision."""
        B = self._B
        C = self._cP[0]
        Cb = self._bf_of[id(C)]
        n = len(C) // 2
        lo, hi, s_r, pi_r, hh, gg, gpi_r, w_last = self._q1_halves[part]
        self._hidden_lp(self._q1_halves_b[part], Cb, hh)  # first layer on [s | pi]
        hf = hh[n - 2]
        torch.addmm(C[-1], hf, C[-2], out=hh[n - 1])
        gf = self._twin(gg[n - 2], torch.float32)
        torch.mul(w_last, -1.0 / B, out=gf)
        _RELU_BWD(gf, hf, 0.0, grad_input=gf)
        gg[n - 2].copy_(gf)
        for i in range(n - 2, 0, -1):
            torch.mm(gg[i], self._t(Cb[2 * i]), out=gg[i - 1])
            _RELU_BWD(gg[i - 1], hh[i - 1], 0.0, grad_input=gg[i - 1])
        gpi_b = self._twin(gpi_r, BF16)
        torch.mm(gg[0], self._t(self._c0_wa_b), out=gpi_b)
        gpi_r.copy_(gpi_b)

    # ---- public training API
    def _load_batch(self, batch: Batch) -> None:
        S = self.cfg.obs_dim
        B = batch.observations.shape[0]
        if B != self._B:
            self._alloc(B)
        self._sa[:, :S].copy_(batch.observations)
        self._sa[:, S:].copy_(batch.actions)
        self._s2a2[:, :S].copy_(batch.next_observations)
        self._rd[:, :1].copy_(batch.rewards.reshape(B, 1))
        self._rd[:, 1:].copy_(batch.not_done.reshape(B, 1))

    def update(self, batch: Batch, noise: torch.Tensor | None = None) -> dict[str, float]:
        """One gradient step on ``batch``; ``noise`` (B, A), if given, is the
        unclipped target smoothing noise (already times policy_noise).

        Returns critic_loss, mean_q (mean over both critics of Q(s, a)), and on
        actor steps actor_loss, lambda_eff, bc_mse (NaN otherwise), plus
        ``actor_updated`` (1.0 or 0.0); ``self.cfg.form`` says which lambda form
        lambda_eff and actor_loss used.
        """
        self._load_batch(batch)
        if noise is not None:
            self._noise.copy_(noise)
        self._stats.zero_()
        self._n_critic = self._n_actor = 0
        self._step(noise_given=noise is not None)
        return self.read_stats(reset=True) | {"actor_updated": float(self.total_it % self.cfg.policy_freq == 0)}

    def train_steps(self, buffer: ReplayBuffer, n: int, read: bool = True, workers: int = 1) -> dict[str, float]:
        """``n`` gradient steps on batches drawn from ``buffer``.

        With ``read`` (default) returns the mean figures since the last read and
        resets them; with ``read=False`` the figures keep accumulating (as
        tensors, no Python float per step) and ``{}`` is returned.

        ``workers=2`` runs the helper half of every phase (the second critic,
        the target critic's second member, half of the actor's backward pass)
        on a second thread, each thread with one torch thread: up to ~1.7x on two
        free cores, about 1x when the second core is busy, and the same values as
        one worker, in either precision. Leave torch at one thread then
        (``torch.set_num_threads(1)``).
        """
        if workers not in (1, 2):
            raise UserError(f"workers must be 1 or 2, got {workers}")
        B = self.cfg.batch_size
        if self._B != B:
            self._alloc(B)
        idx, gen = self._idx, self.gen
        sa, s2a, rd = buffer.sa, buffer.s2a, buffer.rd
        if workers == 2 and n > 0:
            self._worker = _Helper()
        try:
            for _ in range(n):
                torch.randint(0, buffer.size, (B,), generator=gen, out=idx)
                torch.index_select(sa, 0, idx, out=self._sa)
                torch.index_select(s2a, 0, idx, out=self._s2a2)  # a' columns overwritten in _step
                torch.index_select(rd, 0, idx, out=self._rd)
                self._step()
        finally:
            if self._worker is not None:
                self._worker.close()
                self._worker = None
        return self.read_stats(reset=True) if read else {}

    def read_stats(self, reset: bool = True) -> dict[str, float]:
        """Means since the last reset: critic figures per step, actor figures per actor step."""
        vals = self._stats.tolist()
        nc, na = self._n_critic, self._n_actor
        out = {
            "critic_loss": vals[0] / nc if nc else float("nan"),
            "mean_q": vals[1] / nc if nc else float("nan"),
            "actor_loss": vals[2] / na if na else float("nan"),
            "lambda_eff": vals[3] / na if na else float("nan"),
            "bc_mse": vals[4] / na if na else float("nan"),
        }
        if reset:
            self._stats.zero_()
            self._n_critic = self._n_actor = 0
        return out

    # ---- inference
    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Physical action(s) ``[v_x, v_y, yaw_rate]`` for physical observation(s)."""
        if self._np_policy is None:
            self._np_policy = NumpyPolicy.from_tensors(self.actor_tensors())
            # share memory with the live weights so that act() follows training
            self._np_policy.rebind([t.numpy() for t in self.actor])
        return self._np_policy.act(obs)

    def actor_tensors(self) -> dict[str, torch.Tensor]:
        """Everything inference needs: actor weights, normalisation, action scaling."""
        out = {name: t.clone() for (name, _), t in zip(self._a_shapes, self.actor)}
        out.update(self.norm.tensors())
        return out

    def critic_tensors(self) -> dict[str, torch.Tensor]:
        return {name: t.clone() for (name, _), t in zip(self._c_shapes, self.critic)}

    # ---- state (tensors only; safetensors-ready)
    def state_dict(self) -> dict[str, torch.Tensor]:
        sd = {
            "actor.flat": self.actor_flat,
            "critic.flat": self.critic_flat,
            "actor_target.flat": self.actor_target_flat,
            "critic_target.flat": self.critic_target_flat,
            "adam.actor.exp_avg": self.actor_opt.exp_avg,
            "adam.actor.exp_avg_sq": self.actor_opt.exp_avg_sq,
            "adam.actor.step": self.actor_opt.step_t,
            "adam.critic.exp_avg": self.critic_opt.exp_avg,
            "adam.critic.exp_avg_sq": self.critic_opt.exp_avg_sq,
            "adam.critic.step": self.critic_opt.step_t,
            "total_it": torch.tensor(self.total_it, dtype=torch.int64),
            "rng.torch": self.gen.get_state(),
            "stats.sums": self._stats,
            "stats.counts": torch.tensor([self._n_critic, self._n_actor], dtype=torch.int64),
        }
        sd.update(self.norm.tensors())
        return {k: v.detach().clone().contiguous() for k, v in sd.items()}

    def load_state_dict(self, sd: dict[str, torch.Tensor]) -> None:
        mine = self.state_dict()
        missing = sorted(set(mine) - set(sd))
        extra = sorted(set(sd) - set(mine))
        if missing or extra:
            raise UserError(f"TD3BC state: missing {missing}, unexpected {extra}")
        for k, v in mine.items():
            if tuple(sd[k].shape) != tuple(v.shape) or sd[k].dtype != v.dtype:
                raise UserError(
                    f"TD3BC state: {k} is {tuple(sd[k].shape)} {sd[k].dtype}, expected {tuple(v.shape)} {v.dtype}"
                )
        self.actor_flat.copy_(sd["actor.flat"])
        self.critic_flat.copy_(sd["critic.flat"])
        self.actor_target_flat.copy_(sd["actor_target.flat"])
        self.critic_target_flat.copy_(sd["critic_target.flat"])
        self.actor_opt.exp_avg.copy_(sd["adam.actor.exp_avg"])
        self.actor_opt.exp_avg_sq.copy_(sd["adam.actor.exp_avg_sq"])
        self.actor_opt.step_t.copy_(sd["adam.actor.step"])
        self.critic_opt.exp_avg.copy_(sd["adam.critic.exp_avg"])
        self.critic_opt.exp_avg_sq.copy_(sd["adam.critic.exp_avg_sq"])
        self.critic_opt.step_t.copy_(sd["adam.critic.step"])
        self.total_it = int(sd["total_it"])
        self.gen.set_state(sd["rng.torch"].clone())
        self._stats.copy_(sd["stats.sums"])
        self._n_critic, self._n_actor = (int(x) for x in sd["stats.counts"].tolist())
        self.norm = Normalizer.from_tensors(sd)
        self._np_policy = None
        self._refresh_bf16()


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
    def from_tensors(cls, t: dict[str, torch.Tensor]) -> "NumpyPolicy":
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
