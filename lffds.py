"""lffds: Learned Fourier Features + Deep Sets for automotive RL, with a compact SAC.

A re-implementation of Schier, Reinders and Rosenhahn, "Learned Fourier Bases for Deep Set Feature
Extractors in Automotive Reinforcement Learning" (ITSC 2023). Parking and Country Road are
parking.py and countryroad.py; importing lffds registers `lffds/Parking-v0` and
`lffds/CountryRoad-v0`.

The method reads top to bottom in one stretch, each name defined before it is used but two:
Config.resolved calls with_defaults, check_types and check_values (just after the method),
make_learner calls make_sac (after the method, beside the baseline extractors it chooses among).
    lines 75-168    the settings: Config (every hyper-parameter), ENV_FACTS (per task)
    lines 171-252   the extractor: LFF (eq. (4)-(5)), DeepSets (eq. (3)), phi of LFF-DS or DS
    lines 255-432   SAC: Actor, Critic, SAC.update, OUNoise
    lines 435-552   the replay buffer: ReplayBuffer
    lines 555-673   the training loop: Learner, make_learner, Hooks, train_sac
Then, not needed to follow the method: the settings' checks and make_env; the baseline extractors
(Flat, CNN, Positional, SIREN), make_extractor and make_sac; the run folder (Trainer, train_sac's
hooks: evaluations, CSV rows, checkpoints, signals, finite checks, progress); the command line; the
appendix (the highway-env adapter, the benchmark, the experiments). DeepSets lifts out with torch
alone: its imports and LFF, mlp and DeepSets (the README's "The extractor in other projects").

    python lffds.py --env parking                         # LFF-DS on Parking, the paper's settings
    python lffds.py --env countryroad --extractor ds --steps 200000
    python lffds.py --resume --out runs/parking-lffds-s0  # continue a stopped run
    python lffds.py --eval runs/parking-lffds-s0/agent.pt --video parking.gif
    python lffds.py --env parking --bench                 # env steps/s, updates/s, replay bytes
    python lffds.py --report runs --out report            # Tables II, IV, V, Fig. 4-6 of the runs
    python lffds.py --help                                # every option with its default
"""
import argparse
import contextlib
import copy
import csv
import ctypes
import dataclasses
import functools
import hashlib
import io
import json
import math
import numbers
import os
import platform
import signal
import socket
import subprocess
import sys
import time
import types
import typing
import warnings
from dataclasses import dataclass, field
from pathlib import Path

if __name__ == "__main__":  # Ctrl-C while the libraries below load: exit 130, no traceback
    signal.signal(signal.SIGINT, lambda signum, frame: sys.exit(130))

import gymnasium
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import countryroad  # registers lffds/CountryRoad-v0; numpy and gymnasium only
import parking  # registers lffds/Parking-v0

ENVS = ("parking", "countryroad", "highway")
EXTRACTORS = ("lffds", "ds", "flat", "cnn", "positional", "siren")
DEVICES = ("auto", "cpu", "cuda")
CHOICES = {"env": ENVS, "extractor": EXTRACTORS, "device": DEVICES}
# SIREN's omega_0 (Sitzmann et al. 2020): of its first layer, and the default of the others
SIREN_FIRST_OMEGA, SIREN_OMEGA = 30.0, 30.0


# -------------------------------------------------------------------------------------------------
# The settings: every hyper-parameter in Config, what differs per task in ENV_FACTS
# -------------------------------------------------------------------------------------------------

# Table III: the networks of the cone tasks (Parking, Country Road) and of Highway. CNN: convs
# (out channels, kernel (rows, cols), stride (rows, cols)) + ReLU, no padding, then Flatten,
# FC(cnn_fc) + ReLU; rows run along y, columns along x, so highway's 1 x 7 kernels slide along
# the road.
CONES_ARCH = dict(phi=(64, 32, 128), rho=(128, 128), flat=(512, 256), state_fc=None, cnn_fc=256,
                  conv=((32, (8, 8), (4, 4)), (64, (4, 4), (2, 2)), (64, (3, 3), (1, 1))))
HIGHWAY_ARCH = dict(phi=(128, 64, 256), rho=(256, 256), flat=(256, 256), state_fc=64, cnn_fc=256,
                    conv=((32, (1, 7), (1, 3)), (16, (1, 7), (1, 3)), (16, (2, 3), (1, 2))))


@dataclass(frozen=True, kw_only=True)
class EnvFacts:
    """What differs between the tasks: Config's per-env defaults and the extractors' sizes."""

    arch: dict  # Table III's networks
    b_cut: float  # LFF cut-off frequency of eq. (5) (Section V-A)
    box: tuple  # m, the object sensor's box (x_lo, x_hi, y_lo, y_hi)
    scale: tuple  # m, what the object table's x and y columns are divided by
    grid_cell: float  # m, the CNN's occupancy-grid cell
    grid_max: tuple  # object columns whose per-cell maximum is a CNN channel (occupancy)
    grid_nearest: tuple  # object columns copied from the cell's nearest object (signed features)
    ou: bool  # Ornstein-Uhlenbeck action noise
    eval_episodes: int  # episodes per evaluation
    final_eval_episodes: int | None  # episodes of the final evaluation; None: eval_episodes


# One row per task. CNN channels: the cone envs' type 1, type 2 columns give the original's images
# (Parking (2, 60, 60), every cone in channel 0; Country Road (2, 70, 75), one channel per cone
# type); highway: presence, then dx, dy, dv_x, dv_y, heading of the nearest vehicle.
ENV_FACTS = {
    "parking": EnvFacts(arch=CONES_ARCH, b_cut=30.0, box=(-30, 30, -30, 30), scale=(30, 30),
                        grid_cell=1.0, grid_max=(3, 4), grid_nearest=(), ou=False,
                        eval_episodes=100, final_eval_episodes=None),
    "countryroad": EnvFacts(arch=CONES_ARCH, b_cut=30.0, box=(-15, 60, -35, 35), scale=(60, 60),
                            grid_cell=1.0, grid_max=(3, 4), grid_nearest=(), ou=True,
                            eval_episodes=100, final_eval_episodes=None),
    "highway": EnvFacts(arch=HIGHWAY_ARCH, b_cut=3.0, box=(-80, 80, -20, 20), scale=(80, 20),
                        grid_cell=3.0, grid_max=(0,), grid_nearest=(1, 2, 3, 4, 5), ou=False,
                        eval_episodes=200, final_eval_episodes=500),
}


def _opt(default, help):
    return field(default=default, metadata={"help": help})


@dataclass
class Config:
    env: str = _opt("parking", "environment: " + ", ".join(ENVS))
    extractor: str = _opt("lffds", "feature extractor: " + ", ".join(EXTRACTORS))
    steps: int = _opt(1_000_000, "environment steps to train (one gradient step each)")
    seed: int = _opt(0, "seed of the networks, the replay sampling and the training env")
    b_cut: float | None = _opt(None, "LFF cut-off frequency of eq. (5)")
    grid_cell: float | None = _opt(None, "CNN occupancy-grid cell in m, with --extractor cnn")
    siren_omega: float | None = _opt(None, "omega_0 of SIREN+DS's sine layers after the first "
                                     f"(the first keeps {SIREN_FIRST_OMEGA:g}), with --extractor "
                                     f"siren; default: {SIREN_OMEGA:g}")
    gamma: float = _opt(0.95, "discount factor")
    lr: float = _opt(3e-4, "Adam learning rate of actor, critics and entropy coefficient")
    batch_size: int = _opt(256, "transitions per gradient step")
    buffer_size: int = _opt(1_000_000, "replay buffer capacity in transitions")
    tau: float = _opt(0.005, "Polyak factor of the target critics")
    learning_starts: int = _opt(100, "initial steps of uniform random actions, no updates")
    hidden: tuple[int, ...] = _opt((256, 256), "hidden sizes of the actor and critic heads")
    init_alpha: float = _opt(1.0, "initial entropy coefficient (tuned towards -dim(A))")
    ou: bool | None = _opt(None, "Ornstein-Uhlenbeck action noise")
    ou_sigma: float = _opt(0.2, "OU noise sigma")
    ou_theta: float = _opt(0.15, "OU noise theta")
    ou_dt: float = _opt(0.1, "OU noise time step")
    eval_every: int = _opt(100_000, "environment steps between evaluations")
    eval_episodes: int | None = _opt(None, "episodes per evaluation")
    final_eval_episodes: int | None = _opt(None, "episodes of the final evaluation")
    eval_seed: int = _opt(0, "seed of the first evaluation episode (+1 each); 0 = the original's")
    checkpoint_every: int = _opt(10_000, "steps between checkpoints (taken at episode ends)")
    save_buffer: bool = _opt(False, "store the replay buffer in checkpoints (large)")
    device: str = _opt("auto", "auto (CUDA when present), cpu or cuda")
    threads: int | None = _opt(None, "torch CPU threads; default: torch's choice")
    out: str | None = _opt(None, "run folder; default runs/<env>-<extractor>-s<seed>")
    env_kw: tuple[str, ...] = _opt((), "environment keyword override KEY=VALUE (repeatable)")

    def resolved(self):
        """The config with b_cut, ou, eval_episodes, final_eval_episodes left None taken from
        ENV_FACTS (final_eval_episodes: the env's, else eval_episodes), siren_omega from
        SIREN_OMEGA (with_defaults). Refuses unknown names, and values that cannot run or would
        fail hours in (a crash, non-finite actions, a size that cannot be allocated): check_types
        and check_values. All three follow the method."""
        check_types(self)  # first: an env not in ENV_FACTS is refused by name, not a KeyError
        cfg = with_defaults(self)
        check_values(cfg)
        return cfg


# -------------------------------------------------------------------------------------------------
# The extractor: LFF (eq. (4)-(5)) as phi's first layer, Deep Sets (eq. (3)); torch alone
# -------------------------------------------------------------------------------------------------

class LFF(nn.Module):
    """Learned Fourier features, eq. (4): LFF(x)_j = sin(pi sum_i W_ji x_i + pi b_j)."""

    def __init__(self, in_features, out_features, b_cut):
        super().__init__()
        self.linear = nn.Linear(in_features, out_features)
        # eq. (5) writes W ~ N(0, b_cut / d) as if b_cut / d were the variance; the original
        # code (and so this one) uses it as the standard deviation.
        nn.init.normal_(self.linear.weight, std=b_cut / in_features)
        nn.init.uniform_(self.linear.bias, -1.0, 1.0)

    def forward(self, x):                                                 # (..., in_features)
        # pi folded into the small weights, not multiplied into the (rows, out) activations
        weight = math.pi * self.linear.weight                             # (out, in)
        bias = math.pi * self.linear.bias                                 # (out,)
        return torch.sin(F.linear(x, weight, bias))                       # (..., out_features)


def mlp(in_features, sizes):
    """FC + ReLU layers of the given widths (Table III: every layer but LFF uses ReLU)."""
    layers = []
    for n in sizes:
        layers += [nn.Linear(in_features, n), nn.ReLU(inplace=True)]  # in place: one copy less
        in_features = n
    return nn.Sequential(*layers)


class DeepSets(nn.Module):
    """Deep Sets, eq. (3) and Fig. 2: z = concat(rho(sum over present objects of phi(x_i)),
    state').

    Input {"objects": (B, N, 1 + F), "state": (B, S)}: each object row is a presence flag (1 for
    an object, 0 for an empty slot), then its F features. Output z: (B, features_dim). A row is
    present when its flag is > 0, the original's rule (so -1, 0 and NaN are absent, 0.3 present).
    phi sees each present object's features (not its flag); the sum runs over present objects
    only, because zero padding is not neutral for LFF (sin(pi b) != 0 for a zero row).

    From plain sizes: phi = LFF(F -> phi_sizes[0]) then FC + ReLU layers phi_sizes[1:] (LFF-DS);
    `phi` may be any other module from (..., F) to (..., phi_sizes[-1]) (b_cut is then unused),
    such as DS's, phi_from_sizes(F, phi_sizes, b_cut, lff=False).
    rho: FC + ReLU layers rho_sizes; state' = FC(state_fc) + ReLU of the state (None: the state).
    """

    def __init__(self, n_features, phi_sizes, rho_sizes, state_dim, b_cut=30.0, state_fc=None,
                 phi=None):
        super().__init__()
        self.phi = self.phi_from_sizes(n_features, phi_sizes, b_cut) if phi is None else phi
        self.rho = mlp(phi_sizes[-1], rho_sizes)
        self.state_net = mlp(state_dim, (state_fc,)) if state_fc else nn.Identity()
        self.features_dim = rho_sizes[-1] + (state_fc or state_dim)  # the name SB3 reads
        self.n_features, self.state_dim = n_features, state_dim

    @staticmethod
    def phi_from_sizes(in_features, sizes, b_cut, lff=True):
        """The item encoder phi of LFF-DS, or of DS (lff=False), the one part in which the two
        differ (Table II; widths `sizes`, Table III): LFF-DS's first layer is LFF(in_features ->
        sizes[0]), eq. (4)-(5), its others FC + ReLU; DS's are FC + ReLU throughout."""
        if not lff:
            return mlp(in_features, sizes)
        return nn.Sequential(LFF(in_features, sizes[0], b_cut), *mlp(sizes[0], tuple(sizes[1:])))

    def forward(self, obs):
        objects = obs["objects"]                                          # (B, N, 1 + F)
        # a wider state would pass into z unseen, one wider or narrower than features_dim
        if (objects.dim() != 3 or objects.shape[2] != 1 + self.n_features
                or obs["state"].shape != (len(objects), self.state_dim)):
            raise ValueError(f"DeepSets: expected objects (B, N, {1 + self.n_features}) and state "
                             f"(B, {self.state_dim}), given objects {tuple(objects.shape)} and "
                             f"state {tuple(obs['state'].shape)}")
        # eq. (3): phi of each present object's features, added into its own sample's sum
        # = the masked sum over all N slots, sum_i m_i phi(x_i) with m_i = [flag_i > 0]
        sample, slot = (objects[..., 0] > 0).nonzero(as_tuple=True)       # (P,) each: present rows
        phi_x = self.phi(objects[sample, slot, 1:])                       # (P, D)
        pooled = phi_x.new_zeros(len(objects), phi_x.shape[1])            # (B, D)
        pooled.index_add_(0, sample, phi_x)                               # row p into sample[p]
        z_objects = self.rho(pooled)                                      # (B, rho_sizes[-1])
        z_state = self.state_net(obs["state"])                            # (B, state_fc or S)
        return torch.cat([z_objects, z_state], dim=-1)                    # (B, features_dim)


# -------------------------------------------------------------------------------------------------
# Soft Actor-Critic (Haarnoja et al. 2018) and Ornstein-Uhlenbeck noise, with the settings of
# Stable-Baselines3 (the original's) where the paper is silent
# -------------------------------------------------------------------------------------------------

LOG_STD_MIN = -20.0
LOG_STD_MAX = 2.0


class Actor(nn.Module):
    """pi(a | s): a tanh-squashed Gaussian on an MLP head over its own feature extractor."""

    def __init__(self, extractor, action_dim, hidden):
        super().__init__()
        self.extractor = extractor
        self.trunk = mlp(extractor.features_dim, hidden)
        self.mean = nn.Linear(hidden[-1], action_dim)
        self.log_std = nn.Linear(hidden[-1], action_dim)

    def forward(self, obs, deterministic=False):
        """Action in [-1, 1]^A and its log-probability (None when deterministic: tanh(mean))."""
        h = self.trunk(self.extractor(obs))                               # (B, hidden[-1])
        mean = self.mean(h)                                               # (B, A)
        if deterministic:
            return torch.tanh(mean), None
        std = self.log_std(h).clamp(LOG_STD_MIN, LOG_STD_MAX).exp()       # (B, A)
        u = mean + torch.randn_like(mean) * std                           # (B, A): as rsample
        action = torch.tanh(u)                                            # (B, A)
        # log pi(a) = log N(u; mean, std) - sum log(1 - tanh(u)^2 + 1e-6): SB3's squashed
        # Gaussian, written as torch's Normal.log_prob and SB3 compute it; the 1e-6 keeps
        # saturated actions finite (see the README's decisions)
        log_normal = (-((u - mean) ** 2) / (2 * std**2) - std.log()
                      - math.log(math.sqrt(2 * math.pi)))                 # (B, A)
        log_prob = log_normal.sum(-1)                                     # (B,)
        log_prob = log_prob - torch.log(1 - action**2 + 1e-6).sum(-1)     # (B,)
        return action, log_prob


class Critic(nn.Module):
    """Twin soft Q-functions Q_1, Q_2 (s, a) on one feature extractor, as in SB3 (the original)."""

    def __init__(self, extractor, action_dim, hidden):
        super().__init__()
        self.extractor = extractor
        in_features = extractor.features_dim + action_dim
        self.q = nn.ModuleList(nn.Sequential(mlp(in_features, hidden), nn.Linear(hidden[-1], 1))
                               for _ in range(2))

    def heads(self, features, action):
        """(2, B): both Q values of the actions, from already extracted features."""
        x = torch.cat([features, action], dim=-1)                         # (B, features_dim + A)
        return torch.stack([q(x).squeeze(-1) for q in self.q])            # (2, B)

    def forward(self, obs, action):
        return self.heads(self.extractor(obs), action)


@contextlib.contextmanager
def frozen(module):
    """Build the graph without the module's parameters: no gradient reaches them."""
    params = [p for p in module.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


def adam_step(optimizer, loss):
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


@torch.no_grad()
def soft_update(target, source, tau):
    """Polyak averaging theta' <- (1 - tau) theta' + tau theta, in SB3's arithmetic (scale, then
    add), fused."""
    target_params = list(target.parameters())
    torch._foreach_mul_(target_params, 1.0 - tau)
    torch._foreach_add_(target_params, list(source.parameters()), alpha=tau)


class SAC(nn.Module):
    """Actor, twin critics, target critics and the entropy coefficient, with one update rule.

    new_extractor(): a fresh feature extractor (a module with features_dim, e.g. DeepSets), called
    once for the actor and once for the critic (make_sac gives cfg.extractor's)."""

    def __init__(self, cfg, action_dim, new_extractor):
        super().__init__()
        self.gamma = cfg.gamma
        self.tau = cfg.tau
        self.actor = Actor(new_extractor(), action_dim, cfg.hidden)
        self.critic = Critic(new_extractor(), action_dim, cfg.hidden)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(cfg.init_alpha)))
        self.target_entropy = -float(action_dim)
        fused = {"fused": True} if torch.__version__ >= "2.4" else {}
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr, **fused)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr, **fused)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr)

    def optimizers(self):
        return {"actor": self.actor_opt, "critic": self.critic_opt, "alpha": self.alpha_opt}

    def critic_target_value(self, reward, next_obs, terminated, alpha):
        """y = r + (1 - terminated) gamma (min_j Q'_j(s', a') - alpha log pi(a' | s')), a' ~ pi.

        A time-limit truncation still bootstraps from s'; only termination (failure) stops it.
        """
        with torch.no_grad():
            next_action, next_log_prob = self.actor(next_obs)             # (B, A), (B,)
            next_q = self.critic_target(next_obs, next_action).amin(0)    # (B,)
            next_value = next_q - alpha * next_log_prob                   # (B,)
            return reward + (1.0 - terminated) * self.gamma * next_value

    def update(self, batch):
        """One gradient step, exactly as Stable-Baselines3's SAC.train() (the original's): entropy
        coefficient, critic, actor, targets, each loss with its own backward and step.
        Batch: (obs, action (B, A), reward (B,), next_obs, terminated (B,))."""
        obs, action, reward, next_obs, terminated = batch
        # 1. a ~ pi(. | s) from the actor before its step; its noise is drawn first
        new_action, log_prob = self.actor(obs)                            # (B, A), (B,)
        # 2. the entropy coefficient: alpha as before its step, then its step towards the target
        # entropy -dim(A)
        alpha = self.log_alpha.detach().exp()
        alpha_loss = -(self.log_alpha * (log_prob + self.target_entropy).detach()).mean()
        adam_step(self.alpha_opt, alpha_loss)
        # 3. the soft Bellman target with that alpha; a' ~ pi(. | s') draws the second noise
        target = self.critic_target_value(reward, next_obs, terminated, alpha)  # (B,)
        # 4. the critic: both Q heads regress on the target, 0.5 x the sum of the two MSEs
        q = self.critic(obs, action)                                      # (2, B)
        critic_loss = 0.5 * sum(F.mse_loss(q_j, target) for q_j in q)
        adam_step(self.critic_opt, critic_loss)
        # 5. the actor: alpha log pi(a | s) - min_j Q_j(s, a) through the critic after its step.
        # Only a needs a gradient (SB3's backward also fills the critic's, which its next step
        # discards): the features without one, the heads frozen.
        with torch.no_grad():
            features = self.critic.extractor(obs)                         # (B, features_dim)
        with frozen(self.critic.q):
            q_new = self.critic.heads(features, new_action).amin(0)       # (B,)
        actor_loss = (alpha * log_prob - q_new).mean()
        adam_step(self.actor_opt, actor_loss)
        # 6. Polyak averaging of the target critics
        soft_update(self.critic_target, self.critic, self.tau)
        return {"critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach(),
                "alpha": alpha}

    @torch.no_grad()
    def act(self, obs, deterministic=False):
        action, _ = self.actor(obs, deterministic)
        return action                                                     # (B, A)


class OUNoise:
    """Ornstein-Uhlenbeck noise dx = theta (mu - x) dt + sigma dW, Euler-Maruyama as SB3's; reset
    to mu. Stationary variance sigma^2 / (2 theta) (exactly sigma^2 dt / (1 - (1 - theta dt)^2)
    for the discrete recursion)."""

    def __init__(self, dim, rng, mu=0.0, sigma=0.2, theta=0.15, dt=0.1):
        self.dim = dim
        self.rng = rng
        self.mu = mu
        self.sigma = sigma
        self.theta = theta
        self.dt = dt
        self.reset()

    def reset(self):
        self.x = np.full(self.dim, self.mu)

    def __call__(self):
        self.x = (self.x + self.theta * (self.mu - self.x) * self.dt
                  + self.sigma * math.sqrt(self.dt) * self.rng.standard_normal(self.dim))
        return self.x


# -------------------------------------------------------------------------------------------------
# Replay buffer: every observation stored once
# -------------------------------------------------------------------------------------------------

def to_torch(x, device):
    if isinstance(x, dict):
        return {k: to_torch(v, device) for k, v in x.items()}
    tensor = torch.as_tensor(x, dtype=torch.float32)
    if torch.device(device).type == "cuda":  # from pinned memory the copy does not stall the host
        tensor = tensor.pin_memory()
    return tensor.to(device, non_blocking=True)


def rng_state(rng):
    """A numpy Generator's state in types that torch.load(weights_only=True) accepts."""
    return json.dumps(rng.bit_generator.state)


def set_rng_state(rng, state):
    rng.bit_generator.state = json.loads(state)


class ReplayBuffer:
    """A ring of observation slots; transition i goes from slot i to slot i + 1, so each
    observation is stored once. An episode's final observation starts no transition (valid[i]
    False): the ring has 1 % more slots, plus two."""

    def __init__(self, capacity, observation_space, action_dim, seed=0):
        self.slots = capacity + capacity // 100 + 2
        self.capacity = capacity
        self.keys = tuple(observation_space.spaces)
        self.obs = {k: np.zeros((self.slots,) + observation_space[k].shape, np.float32)
                    for k in self.keys}                                   # (slots, ...) each
        self.action = np.zeros((self.slots, action_dim), np.float32)
        self.reward = np.zeros(self.slots, np.float32)
        self.terminated = np.zeros(self.slots, np.float32)
        self.valid = np.zeros(self.slots, bool)
        self.pos = 0  # the slot of the next transition
        self.filled = 0  # slots below it have been written
        self.episode_start = True  # the next add begins an episode
        self.rng = np.random.default_rng(seed)

    def _arrays(self):
        return {**{"obs." + k: v for k, v in self.obs.items()}, "action": self.action,
                "reward": self.reward, "terminated": self.terminated, "valid": self.valid}

    @property
    def nbytes(self):
        return sum(a.nbytes for a in self._arrays().values())

    def __len__(self):
        return int(self.valid.sum())

    def _write_obs(self, slot, obs):
        for k in self.keys:
            self.obs[k][slot] = obs[k]
        self.valid[slot] = False  # a fresh slot starts no transition until its action arrives

    def add(self, obs, action, reward, terminated, next_obs, episode_end):
        """Store one step; `episode_end` = terminated or truncated."""
        if self.episode_start:
            self._write_obs(self.pos, obs)
        i = self.pos
        self.action[i] = action
        self.reward[i] = reward
        self.terminated[i] = terminated
        self.valid[i] = True
        next_slot = (i + 1) % self.slots
        self._write_obs(next_slot, next_obs)
        # The final observation keeps its slot; the next episode starts in the slot after it.
        self.pos = (next_slot + 1) % self.slots if episode_end else next_slot
        self.episode_start = episode_end
        self.filled = max(self.filled, next_slot + 1) if next_slot > i else self.slots

    def end_episode(self):
        """End the stored episode here (training stopped mid-episode): the next add starts anew."""
        if not self.episode_start:
            self.pos = (self.pos + 1) % self.slots
            self.episode_start = True

    def sample_indices(self, n):
        """n slot indices of stored transitions, uniformly, with replacement."""
        idx = np.empty(0, np.int64)
        while idx.size < n:
            draw = self.rng.integers(0, self.filled, size=2 * n)
            idx = np.concatenate([idx, draw[self.valid[draw]]])
        return idx[:n]

    def get(self, idx):
        """(obs, action, reward, next_obs, terminated) of the transitions starting at idx."""
        next_slots = (idx + 1) % self.slots
        obs = {k: self.obs[k][idx] for k in self.keys}
        next_obs = {k: self.obs[k][next_slots] for k in self.keys}
        return obs, self.action[idx], self.reward[idx], next_obs, self.terminated[idx]

    def sample(self, n, device):
        """A batch as tensors on `device`:
        (obs, action (n, A), reward (n,), next_obs, terminated (n,))."""
        obs, action, reward, next_obs, terminated = self.get(self.sample_indices(n))
        return (to_torch(obs, device), to_torch(action, device), to_torch(reward, device),
                to_torch(next_obs, device), to_torch(terminated, device))

    def state_dict(self, with_data):
        state = {"pos": self.pos, "filled": self.filled, "episode_start": self.episode_start,
                 "rng": rng_state(self.rng)}
        if with_data:  # the slots past `filled` are zeros
            state["data"] = {name: torch.from_numpy(array[:self.filled])
                             for name, array in self._arrays().items()}
        return state

    def load_state_dict(self, state):
        set_rng_state(self.rng, state["rng"])
        if "data" in state:  # without the data the buffer refills from an empty ring
            self.pos = state["pos"]
            self.filled = state["filled"]
            self.episode_start = state["episode_start"]
            for name, array in self._arrays().items():
                array[:self.filled] = state["data"][name].numpy()


# -------------------------------------------------------------------------------------------------
# The training loop: what it trains (Learner, make_learner), the run's hooks (Hooks), the loop
# -------------------------------------------------------------------------------------------------

class Episode:
    """What one episode returned: its return, length, summed speed and last info (failure, final
    pose)."""

    def __init__(self):
        self.ret, self.length, self.speed_sum, self.info = 0.0, 0, 0.0, {}

    def add(self, reward, info):
        self.ret += float(reward)
        self.length += 1
        self.speed_sum += float(info.get("speed", 0.0))
        self.info = info


@dataclass(eq=False)
class Learner:
    """What the loop trains and steps, all of it in a checkpoint (Trainer, below, saves it)."""

    env: gymnasium.Env  # the training env
    agent: SAC
    buffer: ReplayBuffer
    rng: np.random.Generator  # uniform random actions and OU noise
    noise: OUNoise | None  # OU noise on the policy's actions (cfg.ou), or None
    obs: dict  # the current observation
    device: torch.device
    warmup_end: int  # random actions before this step, one gradient step a step after it
    step: int = 0  # environment steps taken
    episode: Episode = field(default_factory=Episode)  # the current episode, for train.csv
    losses: dict | None = None  # the last update's

    @property
    def action_dim(self):
        return self.env.action_space.shape[0]


def make_learner(cfg, env, device="cpu"):
    """A new run's Learner: `env` (make_env(cfg.env, ...)) at its first observation (seed
    cfg.seed), the agent (torch seeded with cfg.seed), an empty replay buffer, the rng
    (cfg.seed + 1) and the noise."""
    space, action_dim = env.observation_space, env.action_space.shape[0]
    torch.manual_seed(cfg.seed)
    agent = make_sac(cfg, space, action_dim).to(device)
    buffer = ReplayBuffer(cfg.buffer_size, space, action_dim, seed=cfg.seed)
    rng = np.random.default_rng(cfg.seed + 1)
    noise = (OUNoise(action_dim, rng, 0.0, cfg.ou_sigma, cfg.ou_theta, cfg.ou_dt) if cfg.ou
             else None)
    obs, _ = env.reset(seed=cfg.seed)
    return Learner(env, agent, buffer, rng, noise, obs, torch.device(device), cfg.learning_starts)


class Hooks:
    """What a run does around the loop's steps, by name. These do nothing but stop a diverged
    loop, so that train_sac(cfg, make_learner(cfg, env), Hooks()) trains in memory; Trainer
    (below) writes the run folder: evals.csv, train.csv, checkpoints, the rate line, signals."""

    stop = None  # a reason to end the loop after the current step (Trainer: a signal's name)

    def evaluation_due(self, step):
        return False

    def evaluate(self):
        pass

    def end_episode(self, episode, info):  # the ended Episode and its last step's info
        pass

    def show_progress(self):
        pass

    def require_finite(self, what, *values):
        if not all(np.isfinite(v).all() for v in values):
            raise FloatingPointError(f"non-finite {what}")


def train_sac(cfg, learner, hooks):
    """SAC's training loop (Haarnoja et al. 2018, Algorithm 1, one gradient step per env step),
    from learner.step to cfg.steps, the run's hooks at their points."""
    while True:
        # evaluate every eval_every steps and after the last: deterministic episodes
        if hooks.evaluation_due(learner.step):
            hooks.evaluate()
        if hooks.stop or learner.step >= cfg.steps:
            return
        # 1. act: uniform random actions until warmup_end (learning_starts), then a ~ pi(. | s)
        if learner.step < learner.warmup_end:
            action = learner.rng.uniform(-1.0, 1.0, learner.action_dim).astype(np.float32)  # (A,)
        else:
            obs = {k: torch.as_tensor(v, device=learner.device)[None]
                   for k, v in learner.obs.items()}
            action = learner.agent.act(obs)[0].cpu().numpy()              # (A,)
            if learner.noise is not None:  # OU noise on the sampled action, clipped to the box
                action = np.clip(action + learner.noise(), -1.0, 1.0).astype(np.float32)
        hooks.require_finite("action", action)
        # 2. step the env
        next_obs, reward, terminated, truncated, info = learner.env.step(action)
        hooks.require_finite("observation or reward", reward, *next_obs.values())
        # 3. store the transition (terminated, not truncated, ends the bootstrap)
        learner.buffer.add(learner.obs, action, reward, terminated, next_obs,
                           terminated or truncated)
        learner.episode.add(reward, info)
        learner.step += 1
        # 4. sample a batch, one gradient step (SAC.update)
        if learner.step > learner.warmup_end:
            batch = learner.buffer.sample(cfg.batch_size, learner.device)
            learner.losses = learner.agent.update(batch)
        # 5. the next state: a new episode after a terminal or truncated step
        if terminated or truncated:
            hooks.end_episode(learner.episode, info)
            learner.episode = Episode()
            learner.obs, _ = learner.env.reset()
            if learner.noise is not None:
                learner.noise.reset()
        else:
            learner.obs = next_obs
        hooks.show_progress()


# === End of the method ===========================================================================


# -------------------------------------------------------------------------------------------------
# The settings' defaults and checks: what Config.resolved fills in (with_defaults) and refuses
# (check_types, check_values), with the helpers the command line shares; the envs the settings
# name (env_overrides, make_env)
# -------------------------------------------------------------------------------------------------

# the networks compute in float32: a float setting outside its normal range under- or overflows
FLOAT32_TINY = float(np.finfo(np.float32).tiny)
FLOAT32_MAX = float(np.finfo(np.float32).max)


def _check(name, value, ok, accepted):
    if not ok:
        raise ValueError(f"{name}={value!r} is not accepted: expected {accepted}")


def _check_choice(name, value, choices):
    _check(name, value, value in choices, "one of " + ", ".join(choices))


TYPE_WORDS = {int: "an integer", float: "a number", str: "a string", bool: "True or False",
              type(None): "None", tuple[int, ...]: "a list of integers",
              tuple[str, ...]: "a list of strings"}


def _check_type(name, value, kind):
    """Refuse a value not of Config's type `kind` (X, X | None or tuple[X, ...]); an integer is
    a number, a bool is neither."""
    def of(value, kind):
        if typing.get_origin(kind) is tuple:
            item = typing.get_args(kind)[0]
            return isinstance(value, (tuple, list)) and all(of(v, item) for v in value)
        if kind in (int, float):
            number = numbers.Integral if kind is int else numbers.Real
            return isinstance(value, number) and not isinstance(value, bool)
        return isinstance(value, kind)
    kinds = typing.get_args(kind) if isinstance(kind, types.UnionType) else (kind,)
    _check(name, value, any(of(value, k) for k in kinds), " or ".join(map(TYPE_WORDS.get, kinds)))


def _check_fits(name, value, nbytes, what):
    """Refuse a value for which `what` alone would take nbytes, more than this machine's memory:
    refused at start, not a failed allocation (or the OOM killer) later."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # the OS does not tell
        return
    _check(name, value, nbytes <= total, f"a value for which {what} fits in this machine's memory "
           f"({nbytes / 2**30:,.3g} GiB of {total / 2**30:,.1f} GiB)")


def with_defaults(cfg):
    """Config.resolved's config: the None settings of cfg given their defaults (ENV_FACTS'
    per-env ones; siren_omega SIREN_OMEGA with --extractor siren, so that config.json names it)."""
    facts = ENV_FACTS[cfg.env]
    eval_episodes = facts.eval_episodes if cfg.eval_episodes is None else cfg.eval_episodes
    final_eval_episodes = cfg.final_eval_episodes
    if final_eval_episodes is None:
        final_eval_episodes = facts.final_eval_episodes or eval_episodes
    siren_omega = cfg.siren_omega
    if cfg.extractor == "siren" and siren_omega is None:
        siren_omega = SIREN_OMEGA
    return dataclasses.replace(
        cfg, hidden=tuple(cfg.hidden), env_kw=tuple(cfg.env_kw),
        b_cut=facts.b_cut if cfg.b_cut is None else cfg.b_cut,
        ou=facts.ou if cfg.ou is None else cfg.ou, siren_omega=siren_omega,
        eval_episodes=eval_episodes, final_eval_episodes=final_eval_episodes,
        out=cfg.out or os.path.join("runs", f"{cfg.env}-{cfg.extractor}-s{cfg.seed}"))


def check_types(cfg):
    """Refuse a setting not of Config's type, and an env, extractor or device not among
    CHOICES."""
    for f in dataclasses.fields(cfg):
        _check_type(f.name, getattr(cfg, f.name), f.type)
    for name, choices in CHOICES.items():
        _check_choice(name, getattr(cfg, name), choices)


def check_values(cfg):
    """Refuse a resolved config's values that cannot run or would fail hours in (a crash,
    non-finite actions, a size that cannot be allocated), and a malformed --env-kw."""
    _check("grid_cell", cfg.grid_cell, cfg.grid_cell is None or cfg.extractor == "cnn",
           "only with --extractor cnn")
    _check("siren_omega", cfg.siren_omega,
           cfg.siren_omega is None or cfg.extractor == "siren", "only with --extractor siren")
    positive = ("steps", "batch_size", "buffer_size", "eval_every", "eval_episodes",
                "final_eval_episodes", "checkpoint_every", "threads")
    float32_normal = ("b_cut", "grid_cell", "siren_omega", "lr", "ou_sigma", "ou_theta",
                      "ou_dt", "init_alpha")
    for names, ok, accepted in (
            (positive, lambda v: v > 0, "a positive integer"),
            (("eval_episodes", "final_eval_episodes"), lambda v: v <= 10**6,
             "at most 1,000,000 episodes"),
            (("threads",), lambda v: v <= 1024, "at most 1,024 threads"),
            (("steps",), lambda v: v < 2**63, "at most 2^63 - 1 steps (the report's int64)"),
            (float32_normal, lambda v: FLOAT32_TINY <= v < FLOAT32_MAX,
             f"a number from {FLOAT32_TINY:.3g} to {FLOAT32_MAX:.3g}"),
            (("gamma", "tau"), lambda v: 0 < v <= 1, "a number in (0, 1]"),
            (("learning_starts",), lambda v: v >= 0, "an integer >= 0"),
            (("seed", "eval_seed"), lambda v: 0 <= v < 2**63,
             "an integer from 0 to 2^63 - 1 (torch's seeds)")):
        for name in names:
            value = getattr(cfg, name)
            _check(name, value, value is None or ok(value), accepted)
    _check("hidden", cfg.hidden, cfg.hidden and min(cfg.hidden) > 0, "positive sizes")
    # at least: float32 weights of 3 heads (actor, twin critics) with gradients and Adam's 2
    # moments, and of 2 target heads
    h = cfg.hidden
    _check_fits("hidden", h, 4 * 14 * (sum(map(math.prod, zip(h, h[1:]))) + h[0] + h[-1]),
                "the networks")
    env_overrides(cfg)  # its KEY=VALUE checks, at start


def env_overrides(cfg):
    """`--env-kw KEY=VALUE` strings to keyword arguments (values parsed as JSON where they can)."""
    overrides = {}
    for item in cfg.env_kw:
        key, sep, text = item.partition("=")
        _check("env_kw", item, sep == "=" and key.isidentifier(), "KEY=VALUE")
        _check("env_kw", item, key != "render_mode", "an env setting (--video or --render choose "
               "render_mode)")
        try:
            overrides[key] = json.loads(text)
        except json.JSONDecodeError:
            overrides[key] = text
    return overrides


def make_env(env_name, render_mode=None, **overrides):
    """The paper's three tasks as gymnasium envs with the set observation {state, objects}."""
    _check_choice("env", env_name, ENVS)
    env_class = {"parking": parking.ParkingEnv, "countryroad": countryroad.CountryRoadEnv,
                 "highway": HighwayEnv}[env_name]
    # the cone envs' keyword-only arguments; HighwayEnv names the highway-env keys it takes itself
    keywords = env_class.__init__.__kwdefaults__
    if keywords:
        for key in overrides:
            _check("env_kw", key, key in keywords,
                   f"a keyword of {env_name}, one of {', '.join(keywords)}")
    return env_class(render_mode=render_mode, **overrides)


# -------------------------------------------------------------------------------------------------
# The baseline extractors (Table II, V): Flat, CNN, Positional+DS, SIREN+DS; make_extractor,
# make_sac
# -------------------------------------------------------------------------------------------------

class FlatExtractor(nn.Module):
    """Flat of Table II: FC + ReLU layers `sizes` on the flattened object table, presence flags
    included, in the env's row order (the cone envs' array order, Highway's nearest first: the
    fixed ordering Flat depends on), concatenated with state' as in DeepSets."""

    def __init__(self, observation_space, sizes, state_fc=None):
        super().__init__()
        state_dim = observation_space["state"].shape[0]
        self.net = mlp(math.prod(observation_space["objects"].shape), sizes)
        self.state_net = mlp(state_dim, (state_fc,)) if state_fc else nn.Identity()
        self.features_dim = sizes[-1] + (state_fc or state_dim)

    def forward(self, obs):
        return torch.cat([self.net(obs["objects"].flatten(1)), self.state_net(obs["state"])],
                         dim=-1)


class CNNExtractor(nn.Module):
    """CNN of Table II: Table III's convolutions, Flatten, FC(256) + ReLU on an occupancy grid of
    the objects, concatenated with state' as in DeepSets.

    The grid (`grid()`, built in forward) cuts the env's sensor box (ENV_FACTS) into square cells
    of `cell` m (default the env's grid_cell). grid[b, c, i, j]: row i covers y in [y_lo + i cell,
    y_lo + (i + 1) cell), column j covers x likewise, ego frame, so i grows to the left and j
    forward. An object at exactly x_hi or y_hi falls in the last cell, one outside the box is
    dropped; any number may share a cell. Channels: the per-cell maximum of the env's grid_max
    columns, then its grid_nearest columns of the cell's nearest object. A row is an object when
    its flag is > 0, DeepSets' rule (-1, 0 and NaN are absent); Highway's flag column is itself a
    grid_max channel, so there a flag of 0.3 reads 0.3.
    """

    def __init__(self, observation_space, env_name, cell=None):
        super().__init__()
        facts, state_dim = ENV_FACTS[env_name], observation_space["state"].shape[0]
        self.max_cols, self.nearest_cols = facts.grid_max, facts.grid_nearest
        self.cell = facts.grid_cell if cell is None else float(cell)  # m
        self.x_lo, self.x_hi, self.y_lo, self.y_hi = facts.box  # m
        self.scale_x, self.scale_y = facts.scale  # m per normalised unit
        # round() keeps e.g. 60 m / 1 m at 60 cells despite float error.
        self.height = math.ceil(round((self.y_hi - self.y_lo) / self.cell, 9))
        self.width = math.ceil(round((self.x_hi - self.x_lo) / self.cell, 9))

        arch, layers = facts.arch, []
        rows, cols, channels = self.height, self.width, len(self.max_cols) + len(self.nearest_cols)
        need = (1, 1)  # the fewest (rows, cols) for which the stack gives one output
        for _, kernel, stride in reversed(arch["conv"]):
            need = tuple((n - 1) * s + k for n, k, s in zip(need, kernel, stride))
        if rows < need[0] or cols < need[1]:
            raise ValueError(
                f"grid cell {self.cell} m gives a {rows} x {cols} (y x x) grid on {env_name}, but "
                f"the Table III convolutions need at least {need[0]} x {need[1]} cells: use a "
                "cell of at most "
                f"{min((self.y_hi - self.y_lo) / need[0], (self.x_hi - self.x_lo) / need[1]):.4g}"
                " m")
        for out_channels, kernel, stride in arch["conv"]:
            layers += [nn.Conv2d(channels, out_channels, kernel, stride), nn.ReLU()]
            rows, cols = (rows - kernel[0]) // stride[0] + 1, (cols - kernel[1]) // stride[1] + 1
            channels = out_channels
        self.net = nn.Sequential(*layers, nn.Flatten(),
                                 *mlp(channels * rows * cols, (arch["cnn_fc"],)))
        self.state_net = mlp(state_dim, (arch["state_fc"],)) if arch["state_fc"] else nn.Identity()
        self.features_dim = arch["cnn_fc"] + (arch["state_fc"] or state_dim)

    def grid(self, objects):
        """Occupancy grid (B, C, H, W) of an object table (B, N, 1 + F), on its device and
        dtype."""
        batch, n_slots, _ = objects.shape
        cells = self.height * self.width
        x = objects[..., 1] * self.scale_x  # m, ego frame
        y = objects[..., 2] * self.scale_y  # m
        inside = ((objects[..., 0] > 0) & (x >= self.x_lo) & (x <= self.x_hi)
                  & (y >= self.y_lo) & (y <= self.y_hi))
        col = ((x - self.x_lo) / self.cell).floor().clamp(0, self.width - 1).long()
        row = ((y - self.y_lo) / self.cell).floor().clamp(0, self.height - 1).long()
        batch_offset = torch.arange(batch, device=objects.device).unsqueeze(1) * cells
        # Dropped objects go to one spare cell past the end, cut off below: no masking, no sync.
        target = torch.where(inside, batch_offset + row * self.width + col,
                             batch * cells)  # (B, N)

        n_max = len(self.max_cols)
        flat = objects.new_zeros(batch * cells + 1,
                                 n_max + len(self.nearest_cols))  # (B * H * W + 1, C)
        if self.max_cols:
            values = objects[..., list(self.max_cols)].reshape(batch * n_slots, n_max)
            flat[:, :n_max].scatter_reduce_(0, target.reshape(-1, 1).expand_as(values), values,
                                            "amax")
        if self.nearest_cols:
            # The nearest object of each cell wins: rank objects by distance (unique ranks break
            # ties), take each cell's lowest rank, write only the winners' features.
            distance = torch.where(inside, torch.hypot(x, y), torch.inf)  # m
            order = distance.argsort(dim=1)
            ranks = torch.arange(n_slots, device=objects.device).expand(batch, -1)
            rank = torch.empty_like(order).scatter_(1, order, ranks)
            best = torch.full((batch * cells + 1,), n_slots, dtype=rank.dtype,
                              device=objects.device)
            best.scatter_reduce_(0, target.reshape(-1), rank.reshape(-1), "amin")
            winner = inside & (best.gather(0, target.reshape(-1)).view_as(rank) == rank)
            values = objects[..., list(self.nearest_cols)].reshape(batch * n_slots, -1)
            flat[:, n_max:].index_put_((torch.where(winner, target, batch * cells).reshape(-1),),
                                       values)
        return flat[:-1].reshape(batch, self.height, self.width, -1).permute(0, 3, 1, 2)

    def forward(self, obs):
        return torch.cat([self.net(self.grid(obs["objects"])), self.state_net(obs["state"])],
                         dim=-1)


class PositionalEncoding(nn.Module):
    """Positional+DS of Table V puts this fixed, parameter-free sinusoidal encoding of each feature
    in place of LFF-DS's LFF layer (Tancik et al. 2020 with sigma = b_cut):

    PE(x) = (sin(pi f_k x_i), cos(pi f_k x_i)) with K frequencies f_k = b_cut^(k / (K - 1)),
    log-spaced from 1 to b_cut (the band of LFF's initial spectrum, eq. (5), in LFF's phase
    convention). Ordered by frequency k, then sin before cos, then feature i; the first
    out_features are kept (the last frequency may be partial).
    """

    def __init__(self, in_features, out_features, b_cut):
        super().__init__()
        self.in_features, self.out_features = in_features, out_features
        n_freq = math.ceil(out_features / (2 * in_features))
        exponents = torch.arange(n_freq, dtype=torch.float64) / max(n_freq - 1, 1)
        self.register_buffer("freqs", (b_cut ** exponents).float())

    def forward(self, x):
        phase = math.pi * x.unsqueeze(-2) * self.freqs.to(x.dtype).unsqueeze(-1)  # (..., K, F) rad
        return torch.cat([phase.sin(), phase.cos()], dim=-1).flatten(-2)[..., : self.out_features]


class SirenLayer(nn.Module):
    """Sine layer sin(omega_0 (W x + b)) of SIREN (Sitzmann et al. 2020); SIREN+DS of Table V
    builds all of phi from them. W ~ U(-1/in, 1/in) in the first layer, U(-sqrt(6/in)/omega_0,
    sqrt(6/in)/omega_0) after it; b as nn.Linear."""

    def __init__(self, in_features, out_features, omega_0=SIREN_FIRST_OMEGA, is_first=False):
        super().__init__()
        self.omega_0 = omega_0
        self.linear = nn.Linear(in_features, out_features)
        # keeps the pre-activations of unit order at every depth
        bound = 1.0 / in_features if is_first else math.sqrt(6.0 / in_features) / omega_0
        nn.init.uniform_(self.linear.weight, -bound, bound)

    def forward(self, x):
        return torch.sin(self.omega_0 * self.linear(x))


def make_phi(name, in_features, sizes, b_cut, siren_omega=None):
    """Item encoder phi of a Deep Sets variant (Tables II, III and V), layers of the widths
    `sizes`: LFF-DS's and DS's as DeepSets.phi_from_sizes builds them in the method (lffds, ds),
    the PositionalEncoding then FC + ReLU (positional), SIREN layers throughout (siren: omega_0 30
    in the first, siren_omega in the others, default 30, each initialised by SIREN's rule for its
    omega_0). b_cut sets LFF's initial band (lffds) or the positional encoding's."""
    if name in ("lffds", "ds"):
        return DeepSets.phi_from_sizes(in_features, sizes, b_cut, lff=name == "lffds")
    first, rest = sizes[0], tuple(sizes[1:])
    if name == "positional":
        return nn.Sequential(PositionalEncoding(in_features, first, b_cut), *mlp(first, rest))
    if name == "siren":
        widths = (in_features, *sizes)
        hidden = SIREN_OMEGA if siren_omega is None else siren_omega
        omegas = (SIREN_FIRST_OMEGA, *[hidden] * (len(widths) - 2))
        return nn.Sequential(*(SirenLayer(i, o, omegas[k], is_first=k == 0)
                               for k, (i, o) in enumerate(zip(widths, widths[1:]))))
    raise ValueError(f"no Deep Sets item encoder named {name!r}")


def make_extractor(name, observation_space, env_name, b_cut=None, grid_cell=None,
                   siren_omega=None):
    """The feature extractor `name` for `env_name`'s observation space, Table III's sizes (None:
    the default of each setting)."""
    _check_choice("extractor", name, EXTRACTORS)
    _check_choice("env", env_name, ENVS)
    facts = ENV_FACTS[env_name]
    arch = facts.arch
    if name == "flat":
        return FlatExtractor(observation_space, arch["flat"], arch["state_fc"])
    if name == "cnn":
        return CNNExtractor(observation_space, env_name, grid_cell)
    n_features = observation_space["objects"].shape[1] - 1  # less the presence flag
    b_cut = facts.b_cut if b_cut is None else b_cut
    phi = make_phi(name, n_features, arch["phi"], b_cut, siren_omega)
    return DeepSets(n_features, arch["phi"], arch["rho"], observation_space["state"].shape[0],
                    b_cut, state_fc=arch["state_fc"], phi=phi)


def make_sac(cfg, observation_space, action_dim):
    """SAC with cfg.extractor's extractors (one for the actor, one for the critic) for the
    observation space."""
    return SAC(cfg, action_dim, lambda: make_extractor(cfg.extractor, observation_space, cfg.env,
                                                       cfg.b_cut, cfg.grid_cell, cfg.siren_omega))


def count_parameters(module):
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


# -------------------------------------------------------------------------------------------------
# The run folder around the loop: evaluation, files, checkpoints, the lock, Trainer (train_sac's
# hooks)
# -------------------------------------------------------------------------------------------------

EVAL_HEADER = ("step", "episodes", "return_mean", "return_std", "failure_rate", "speed_mean", "dx",
               "dy", "dyaw", "r_pose", "returns")
TRAIN_HEADER = ("step", "episode", "return", "length", "failure")
# evaluation episodes run in lockstep, one batched forward of this many rows per step
EVAL_WAVE = 100
RESUMABLE = ("steps", "device", "threads", "out", "checkpoint_every",
             "save_buffer")  # may change on --resume
# what each kind of file holds
FILE_KEYS = {"lffds-checkpoint": ("config", "step", "episodes", "last_eval", "eval_step",
                                  "warmup_end", "action_dim", "model", "optimizers", "buffer",
                                  "rng"),
             "lffds-agent": ("config", "step", "action_dim", "model"),
             "lffds-actor": ("config", "step", "action_dim", "actor")}
FILE_KINDS = tuple(FILE_KEYS)
FILE_COUNTS = {"step": 0, "action_dim": 1, "episodes": 0, "eval_step": 0,
               "warmup_end": 0}  # the lowest of each


def pick_device(cfg):
    """The torch device of cfg.device, with cfg.threads set as torch's CPU thread count."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    name = cfg.device
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("device='cuda' is not accepted: torch sees no CUDA device here")
    return torch.device(name)


def summarise(step, episodes):
    """One evals.csv row: mean and per-episode returns, failure rate, mean speed, final pose."""
    returns, last = np.array([e.ret for e in episodes]), [e.info for e in episodes]
    row = {"step": step, "episodes": len(episodes), "return_mean": returns.mean(),
           "return_std": returns.std(),
           "failure_rate": np.mean([bool(i.get("failure")) for i in last]),
           "speed_mean": "", "dx": "", "dy": "", "dyaw": "", "r_pose": "",
           "returns": " ".join(f"{r:.6g}" for r in returns)}
    if "speed" in last[0]:
        # Fig. 5's velocity, as the original measures it: the mean over every step of an episode
        # but its last
        row["speed_mean"] = np.mean([(e.speed_sum - e.info["speed"]) / max(e.length - 1, 1)
                                     for e in episodes])
    if "offroad" in last[0]:  # Highway's failures split in their two causes (for --eval only)
        row["collision_rate"] = np.mean([i["crashed"] for i in last])
        row["offroad_rate"] = np.mean([i["failure"] and not i["crashed"] for i in last])
    if "pose_error" in last[0]:  # Table IV: errors of the final pose, absolute, averaged
        row["dx"], row["dy"], row["dyaw"] = np.abs(np.array([i["pose_error"] for i in last],
                                                            dtype=float)).mean(0)
        row["r_pose"] = np.mean([i["r_pose"] for i in last])
    return row


@torch.no_grad()
def evaluate(agent, envs, n_episodes, first_seed, device, step=0, frames=None):
    """n_episodes deterministic episodes (the mean action) on seeds first_seed, first_seed + 1,
    ..., up to len(envs) in lockstep with one batched forward per step. With `frames` (a list), the
    first env's frames go to it.

    The batch keeps EVAL_WAVE rows however many episodes run (an ended or unused episode's row
    stays as it was): matrix products round otherwise for other batch sizes (other kernels, on the
    CPU below about 4 rows), and the closed loop grows those last-bit differences into other
    episodes. With one shape, an episode's actions depend on its seed alone, not on the episodes
    beside it: `--eval --eval-episodes 1` replays the evaluations' episode 0."""
    agent.eval()
    episodes = []
    for first in range(0, n_episodes, len(envs)):
        wave = envs[:min(len(envs), n_episodes - first)]
        obs = [env.reset(seed=first_seed + first + i)[0] for i, env in enumerate(wave)]
        batch = {k: np.zeros((max(EVAL_WAVE, len(envs)), *v.shape), np.float32)
                 for k, v in obs[0].items()}
        stats = [Episode() for _ in wave]
        alive = list(range(len(wave)))
        while alive:
            if frames is not None and first == 0 and 0 in alive:
                frames.append(wave[0].render())
            for i in alive:
                for k, rows in batch.items():
                    rows[i] = obs[i][k]
            actions = agent.act(to_torch(batch, device), deterministic=True).cpu().numpy()
            for i in list(alive):
                obs[i], reward, terminated, truncated, info = wave[i].step(actions[i])
                stats[i].add(reward, info)
                if terminated or truncated:
                    alive.remove(i)
        episodes += stats
    agent.train()
    return summarise(step, episodes)


class RunFolder:
    """The run folder: config.json, evals.csv, train.csv, checkpoint.pt, agent.pt."""

    FILES = ("config.json", "evals.csv", "train.csv", "checkpoint.pt", "agent.pt")

    def __init__(self, folder):
        self.config, self.evals, self.train, self.checkpoint, self.agent = (
            os.path.join(folder, f) for f in self.FILES)

    def start(self, cfg, step, eval_step, origin):
        """config.json with the current settings and the `origin` of the run (see provenance), and
        the CSVs cut to the rows the checkpoint has seen (a killed run writes the later ones
        again), read by name and written back in lffds's column order. The CSVs are read before
        any file is written: one that is not ours, or a row that cannot be read, is refused,
        naming it, and changes nothing (no row is dropped but those after the checkpoint)."""
        kept = {}
        for path, header, last_step in ((self.train, TRAIN_HEADER, step),
                                        (self.evals, EVAL_HEADER, eval_step)):
            records = csv_records(path, header) if os.path.exists(path) else []
            records = [(csv_step(path, r["step"]), r) for r in records]
            records = [(s, r) for s, r in records if s <= last_step]  # those the checkpoint saw
            for (before, _), (after, _) in zip(records, records[1:]):  # the report refuses these
                if after <= before:
                    raise ValueError(f"{path}: a row of step {after} after one of step {before}: "
                                     "expected one row a step, in order, as lffds writes them")
            kept[path] = [header, *([r[c] for c in header] for _, r in records)]
        write_atomic(self.config, json.dumps({**config_dict(cfg), **origin}, indent=2).encode())
        for path, rows in kept.items():
            text = io.StringIO()
            csv.writer(text).writerows(rows)
            write_atomic(path, text.getvalue().encode())

    def append(self, path, row):
        with open(path, "a", newline="") as f:
            csv.writer(f).writerow(row)


def csv_records(path, columns):
    """The rows of a CSV that this program appends to (evals.csv: EVAL_HEADER, train.csv:
    TRAIN_HEADER) as dicts {column: text}, read by the header's names, less blank lines and a torn
    last line (its writer was killed); [] for an empty file. A header of other `columns` (in any
    order, each once) or a row of another number of cells is refused, never skipped: a one-line
    ValueError names the file and the line."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            text = f.read()
        reader = csv.reader(io.StringIO(text[:text.rfind("\n") + 1]))
        lines = [(reader.line_num, row) for row in reader if row]  # line numbers as an editor's
    except (UnicodeDecodeError, csv.Error) as e:  # binary, or a NUL byte
        raise ValueError(f"{path}: not a CSV file of lffds ({e})") from None
    if not lines:
        return []
    (_, header), *rows = lines
    if sorted(header) != sorted(columns):
        raise ValueError(f"{path}: columns {','.join(header)}: expected {','.join(columns)}, "
                         "each once, in any order")
    for line, row in rows:
        if len(row) != len(header):
            raise ValueError(f"{path}: line {line} has {len(row)} cells: expected {len(header)}, "
                             "one a column")
    return [dict(zip(header, row)) for _, row in rows]


def csv_step(path, text):
    """The step of an evals.csv or train.csv row (the text of its step column), a whole number
    read exactly (earlier evals.csv files wrote 1,000,000 as 1e+06), or a one-line ValueError
    naming the file."""
    if text.isascii() and text.isdigit():  # not through a float, which rounds beyond 2^53
        return int(text)
    with contextlib.suppress(ValueError):
        step = float(text)
        if step >= 0 and step.is_integer():  # not nan, inf, 300.7 or -1
            return int(step)
    raise ValueError(f"{path}: step={text!r} in a row: expected a whole number of steps, as "
                     "lffds writes")


CODE_FILES = ("lffds.py", "parking.py", "countryroad.py")  # the code a run's commit names
PROVENANCE = ("commit", "torch", "hardware")  # config.json's keys that are not settings


def provenance(device):
    """What ran a run, for its config.json (not settings: --resume does not match them): the git
    commit of this code ("-dirty" when one of CODE_FILES differs from it; None outside a git
    checkout or without git), torch's version and the hardware (the device setting keeps its own
    key)."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        head, changes = (subprocess.run(["git", "-C", here, *args], capture_output=True, text=True,
                                        timeout=30, check=True).stdout.strip()
                         for args in (["rev-parse", "HEAD"],
                                      ["status", "--porcelain", "--", *CODE_FILES]))
        commit = head + "-dirty" * bool(changes)
    except (OSError, subprocess.SubprocessError):
        commit = None
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name()
    return {"commit": commit, "torch": torch.__version__, "hardware": f"{device.type}: {name}"}


def cpu_name(cpuinfo="/proc/cpuinfo"):
    """The CPU's model name with, where Linux gives them, its family and model numbers, and the
    instruction set of torch's kernels. A seeded run replays only where the kernels round alike,
    and one name can cover several CPUs: the 2-vCPU "AMD EPYC" machines our runs had were of four
    generations (a Zen 3 and a Zen 5 trained a seed alike for 1,500 steps, an Intel Xeon did
    not)."""
    fields = {}
    with contextlib.suppress(OSError), open(cpuinfo) as f:
        for line in f:
            if not line.strip():  # the first processor's block ends
                break
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
    name = fields.get("model name") or platform.processor() or platform.machine()
    if "cpu family" in fields and "model" in fields:
        name += f", family {fields['cpu family']} model {fields['model']}"
    return f"{name}, torch {torch.backends.cpu.get_cpu_capability()}"


def config_dict(cfg):
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}


def config_from_dict(values, source=None):
    """The Config of config_dict's values (lists back to tuples, whole numbers of number settings
    to floats). Those of a file (`source`: its path) are checked at once (Config.resolved), and a
    one-line ValueError names the file."""
    if values.get("extractor") == "siren" and "siren_omega" not in values:
        # written before the setting: every sine layer had omega_0 30, whatever the default is now
        values = {**values, "siren_omega": 30.0}
    try:
        cfg = Config(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})
    except TypeError as e:  # a file of another lffds version
        raise ValueError(f"{source or 'the command line'}: not the settings of this lffds "
                         f"version ({e})") from None
    if source:
        try:
            cfg.resolved()
        except ValueError as e:
            raise ValueError(f"{source}: {e}") from None
    # a whole number of a number setting as the command line reads it (b_cut 30 as 30.0): one
    # value, one type, one group in the report, whoever wrote the file
    return dataclasses.replace(cfg, **{
        f.name: float(value) for f in dataclasses.fields(cfg) for value in [getattr(cfg, f.name)]
        if type(value) is int and float in (f.type, *typing.get_args(f.type))})


def write_atomic(path, *chunks):
    """Write the byte chunks to `path` whole or not at all: a temp file, fsync, os.replace."""
    tmp = f"{path}.{os.getpid()}.tmp"  # two processes never share one
    try:
        with open(tmp, "wb") as f:
            for chunk in chunks:
                f.write(chunk)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:  # a full disk, Ctrl-C (KeyboardInterrupt): no temp file left behind
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def save_atomic(state, path, kind):
    """torch.save `state` behind a one-line JSON header: its kind, length and SHA-256."""
    payload = io.BytesIO()
    torch.save(state, payload)
    payload = payload.getbuffer()
    header = {"format": kind, "bytes": len(payload), "sha256": hashlib.sha256(payload).hexdigest()}
    write_atomic(path, json.dumps(header).encode() + b"\n", payload)


def load_file(path, kinds=FILE_KINDS):
    """The state save_atomic wrote to `path`, once its kind, length and SHA-256 check out; else a
    one-line ValueError naming the file. torch.load(weights_only=True): loading never runs code."""
    try:
        with open(path, "rb") as f:
            header, payload = f.readline(1024), f.read()
    except OSError as e:
        raise ValueError(f"{path}: cannot be read ({e.strerror})") from None
    try:
        meta = json.loads(header)
        kind, size, digest = meta["format"], meta["bytes"], meta["sha256"]
    except (ValueError, TypeError, KeyError):
        raise ValueError(f"{path}: not an lffds checkpoint or agent file") from None
    if kind not in kinds:
        raise ValueError(f"{path}: an {kind} file, expected {' or '.join(kinds)}")
    if len(payload) != size or hashlib.sha256(payload).hexdigest() != digest:
        raise ValueError(f"{path}: truncated or corrupted: its length or SHA-256 differs from the "
                         "one written with it")
    try:
        state = torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)
    except Exception as e:  # a hand-made file behind a valid header, e.g. a pickle of code
        raise ValueError(f"{path}: not loadable as weights ({type(e).__name__})") from None
    missing = [k for k in FILE_KEYS[kind] if not isinstance(state, dict) or k not in state]
    if missing or not isinstance(state["config"], dict):
        raise ValueError(f"{path}: not a whole {kind} file: {', '.join(missing) or 'config'} "
                         "missing or not a dict")
    for key, lowest in FILE_COUNTS.items():
        if key in state and not (type(state[key]) is int and state[key] >= lowest):
            raise ValueError(f"{path}: {key}={state[key]!r} is not accepted: expected an integer "
                             f">= {lowest}")
    last_eval = state.get("last_eval")
    if not (last_eval is None or type(last_eval) is float and math.isfinite(last_eval)):
        raise ValueError(f"{path}: last_eval={last_eval!r} is not accepted: expected None or a "
                         "finite number")
    return state


def read_config(path):
    """A run's config.json as a dict, or a one-line ValueError naming the file."""
    try:
        with open(path, encoding="utf-8") as f:
            config = json.load(f)
    except OSError as e:
        raise ValueError(f"{path}: cannot be read ({e.strerror})") from None
    except ValueError as e:  # truncated or not JSON
        raise ValueError(f"{path}: not a run's settings ({e})") from None
    if not isinstance(config, dict):
        raise ValueError(f"{path}: not a run's settings (a JSON {type(config).__name__}, expected "
                         "an object)")
    return config


def load_weights(module, weights, path):
    """module.load_state_dict(weights), or a one-line ValueError naming the file that holds them:
    weights that do not fit, or that are not finite (lffds never saves a diverged state)."""
    try:
        module.load_state_dict(weights)
    except (RuntimeError, TypeError, AttributeError) as e:
        # a weight missing, unexpected or of another shape
        raise ValueError(f"{path}: its weights do not fit its settings "
                         f"({' '.join(str(e).split())})") from None
    if not all(torch.isfinite(w).all() for w in module.state_dict().values()
               if w.is_floating_point()):
        raise ValueError(f"{path}: its weights are not all finite (NaN or inf): not a state that "
                         "lffds saves")


@contextlib.contextmanager
def run_lock(folder, new):
    """Hold the run folder's lock file while the command writes the folder, so no two processes
    write one run: `lock`, created exclusively, holding this process's PID and host; removed when
    the command ends (an error, Ctrl-C or SIGTERM included). A lock of a PID that has ended on this
    host (a killed run) is taken over with a note. A new run makes its folder first, and removes
    the folders it made if they are left empty (a refused command)."""
    made, parent = [], os.path.abspath(folder)
    while new and not os.path.lexists(parent):
        made.append(parent)
        parent = os.path.dirname(parent)
    if new:
        os.makedirs(folder, exist_ok=True)
    elif not os.path.isdir(folder):
        raise ValueError(f"{os.path.join(folder, 'checkpoint.pt')}: cannot be read "
                         f"({folder} is no folder)")
    path, pid = os.path.join(folder, "lock"), os.getpid()
    mine = f"{pid} {socket.gethostname()} {_process_identity(pid)}".strip() + "\n"
    try:
        _take_lock(path, mine)
        yield
    finally:
        # ValueError: a folder named lock, refused
        with _signals_ignored(), contextlib.suppress(ValueError):
            if _read_lock(path) == mine:  # ours, if _take_lock got that far
                os.unlink(path)
            for made_folder in made:
                with contextlib.suppress(OSError):  # not empty: a run's files are in it
                    os.rmdir(made_folder)


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _interrupt(signum, frame):
    """SIGINT or SIGTERM while a command runs, outside training (main's handler): unwind as Ctrl-C
    does, the finally blocks on the way removing the lock; from then on both signals are ignored,
    so that no second one cuts that short or, in the interpreter's shutdown, changes the exit
    code."""
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    raise KeyboardInterrupt


@contextlib.contextmanager
def _signals_ignored():
    """SIGINT and SIGTERM ignored while the block runs (one that comes then is lost): none cuts it
    in two."""
    previous = {s: signal.signal(s, signal.SIG_IGN) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _read_lock(path):
    """The text of the lock file `path`; None if there is none (its holder has just removed it)."""
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            return f.read(1024)
    except FileNotFoundError:
        return None
    except IsADirectoryError:
        raise ValueError(f"{path}: a folder, not a lock file: remove it if no process uses the "
                         "run folder") from None


def _take_lock(path, mine):
    """Create the lock file `path` holding `mine`, or refuse in one line naming its holder, or
    saying what the file is and how to clear it. A lock of a PID that has ended on this host is
    taken over with a note."""
    host = socket.gethostname()
    for attempt in range(2):
        with _signals_ignored(), contextlib.suppress(FileExistsError):  # whole, or not at all
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            with os.fdopen(fd, "w") as f:
                f.write(mine)
            return
        text = _read_lock(path)
        if text is None:  # its holder has just removed it
            continue
        pid, holder_host, identity = (text.split() + ["", "", ""])[:3]
        if not text.strip():
            raise ValueError(f"{path}: an empty lock: a process is taking the folder now, or was "
                             "killed as it did; remove the lock if no process uses the folder")
        if not (pid.isascii() and pid.isdigit() and 0 < int(pid) < 2**31 and holder_host):
            raise ValueError(f"{path}: not a lock of lffds ({text.strip()[:60]!r}: expected a "
                             "process ID and a host); remove it if no process uses the folder")
        if attempt or holder_host != host or (int(pid) != os.getpid()
                                              and _alive(int(pid), identity)):
            raise ValueError(f"{path}: the folder is in use by PID {pid} on {holder_host}: one "
                             "process per run folder (remove the lock if that process is not an "
                             "lffds run)")
        print(f"{path}: taking over the lock of PID {pid}, which has ended", file=sys.stderr)
        with contextlib.suppress(FileNotFoundError):  # another process took it over first
            _remove_stale_lock(path, text)
    raise ValueError(f"{path}: another process took the folder's lock at the same moment")


def _process_identity(pid):
    """The boot and start time of process `pid` ("" where /proc does not tell): a PID that a reboot
    or a later process reuses is not the lock's holder."""
    try:
        with open("/proc/sys/kernel/random/boot_id") as f:
            boot = f.read().strip()
        with open(f"/proc/{pid}/stat") as f:
            # field 22, the start time in clock ticks since boot
            start = f.read().rpartition(")")[2].split()[19]
    except (OSError, IndexError):
        return ""
    return f"{boot}:{start}"


def _alive(pid, identity=""):
    # /proc tells: alive only if it is the same process
    if identity and _process_identity(os.getpid()):
        return _process_identity(pid) == identity
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _remove_stale_lock(path, text):
    """Remove the lock file `path` if it still holds `text`: of two processes taking over one stale
    lock, the second must not remove the lock the first has just created."""
    aside = f"{path}.{os.getpid()}.stale"
    os.rename(path, aside)  # atomic: one process moves the stale lock
    if _read_lock(aside) != text:  # the lock of a process faster than this one: put it back
        os.link(aside, path)
    os.unlink(aside)


def check_sizes(space, action_dim, batch_size, buffer_size=None):
    """Refuse, naming the setting, a batch or a replay buffer (of observations of `space`) that
    alone would not fit this machine's memory."""
    obs_bytes = sum(4 * math.prod(s.shape) for s in space.spaces.values())  # float32
    _check_fits("batch_size", batch_size, 2 * batch_size * obs_bytes, "a batch's observations")
    # ReplayBuffer's slots: an observation, action, reward, terminated and valid each
    if buffer_size is not None:
        slots = buffer_size + buffer_size // 100 + 2
        _check_fits("buffer_size", buffer_size, slots * (obs_bytes + 4 * action_dim + 9),
                    "the replay buffer")


class Trainer(Hooks):
    """The run folder around train_sac: its Learner (self.learner), its hooks (evaluations, episode
    rows, checkpoints, finite checks, progress), signals, resume."""

    # a new run in cfg.out, or the one a loaded checkpoint.pt continues
    def __init__(self, cfg, checkpoint=None):
        self.cfg = cfg = cfg.resolved()
        self.device = pick_device(cfg)
        self.files = RunFolder(cfg.out)
        # a new run never replaces a folder that holds any run's file, finished or not
        if checkpoint is None:
            run_files = [name for name in RunFolder.FILES
                         if os.path.lexists(os.path.join(cfg.out, name))]
            if run_files:
                raise ValueError(f"{cfg.out} holds a run ({', '.join(run_files)}): continue it "
                                 "with --resume, or choose another --out")
        overrides = env_overrides(cfg)
        env = make_env(cfg.env, **overrides)
        check_sizes(env.observation_space, env.action_space.shape[0], cfg.batch_size,
                    cfg.buffer_size)
        n_eval = min(EVAL_WAVE, max(cfg.eval_episodes, cfg.final_eval_episodes))
        self.eval_envs = [make_env(cfg.env, **overrides) for _ in range(n_eval)]
        self.learner = make_learner(cfg, env, self.device)
        self.episodes = 0  # episodes ended
        self.last_eval = None  # the last evaluation's mean return
        self.eval_step = 0  # the step of the last evaluation written
        self.last_checkpoint = None  # the step of the checkpoint on disk
        self.evaluating = False
        self.progress = None  # the rate line, while training
        if checkpoint is None:
            os.makedirs(cfg.out, exist_ok=True)
            self.save()  # step 0: a run killed at any moment has a checkpoint to resume
            self.files.start(cfg, 0, 0, provenance(self.device))
        else:
            self.resume(checkpoint)

    # -- checkpoints ------------------------------------------------------------------------------
    def state_dict(self):
        learner = self.learner
        rng = {"torch": torch.get_rng_state(), "numpy": rng_state(learner.rng),
               "env": rng_state(learner.env.unwrapped.np_random)}
        if torch.cuda.is_available():
            rng["cuda"] = torch.cuda.get_rng_state_all()
        return {"config": config_dict(self.cfg), "step": learner.step, "episodes": self.episodes,
                "last_eval": self.last_eval, "eval_step": self.eval_step,
                "warmup_end": learner.warmup_end,
                "action_dim": learner.action_dim, "model": learner.agent.state_dict(),
                "optimizers": {k: o.state_dict() for k, o in learner.agent.optimizers().items()},
                "buffer": learner.buffer.state_dict(self.cfg.save_buffer), "rng": rng}

    def save(self):
        """checkpoint.pt, never of a diverged state: the one on disk is the last good one."""
        self.check_weights_finite()
        save_atomic(self.state_dict(), self.files.checkpoint, "lffds-checkpoint")
        self.last_checkpoint = self.learner.step

    def resume(self, state):
        """Continue from a loaded checkpoint.pt; nothing is written before all of it has been taken
        in."""
        learner = self.learner
        load_weights(learner.agent, state["model"], self.files.checkpoint)
        try:
            for name, opt in learner.agent.optimizers().items():
                opt.load_state_dict(state["optimizers"][name])
            learner.buffer.load_state_dict(state["buffer"])
            torch.set_rng_state(state["rng"]["torch"])
            if "cuda" in state["rng"] and torch.cuda.is_available():
                torch.cuda.set_rng_state_all(state["rng"]["cuda"])
            set_rng_state(learner.rng, state["rng"]["numpy"])
            env_rng = state["rng"]["env"]
        except (RuntimeError, ValueError, KeyError, TypeError, IndexError) as e:
            # a hand-made or foreign checkpoint
            raise ValueError(f"{self.files.checkpoint}: its optimiser, buffer or RNG state does "
                             "not fit its settings "
                             f"({type(e).__name__}: {' '.join(str(e).split())})") from None
        learner.buffer.end_episode()  # saved mid-episode, that episode ends there
        learner.step = state["step"]
        self.episodes = state["episodes"]
        self.last_eval = state["last_eval"]
        self.eval_step = state["eval_step"]
        learner.warmup_end = state["warmup_end"]
        self.last_checkpoint = learner.step
        # step 0 starts as a new run (make_learner's first observation); later the env's RNG
        # continues (exactly, if saved at an episode end)
        if learner.step:
            set_rng_state(learner.env.unwrapped.np_random, env_rng)
            learner.obs, _ = learner.env.reset()
        refill = learner.step and "data" not in state["buffer"]
        if refill:
            learner.warmup_end = learner.step + self.cfg.learning_starts
        now = provenance(self.device)
        started = read_config(self.files.config) if os.path.exists(self.files.config) else now
        # what started the run (None: a run of an earlier lffds)
        origin = {k: started.get(k) for k in now}
        # refuses CSVs that are not ours
        self.files.start(self.cfg, learner.step, self.eval_step, origin)
        if refill:
            print(f"the replay buffer was not saved (no --save-buffer): "
                  f"{self.cfg.learning_starts:,} steps of random actions refill it before the "
                  "updates go on", file=sys.stderr)
        if origin["commit"] != now["commit"]:
            print(f"{self.files.config}: the run started at commit {origin['commit']} and goes on "
                  f"at {now['commit']}; config.json keeps the first", file=sys.stderr)

    # -- around the loop --------------------------------------------------------------------------
    def train(self):
        """train_sac up to cfg.steps, then the last checkpoint and agent.pt. SIGINT or SIGTERM
        stops it after the current step with a checkpoint (an evaluation at once; it is redone on
        resume); once stopped, both signals are left ignored, so that none cuts the stop short
        (main restores its caller's handlers). Returns the last evaluation's mean return, or None
        when stopped before."""
        cfg, learner = self.cfg, self.learner
        self.progress = Progress(cfg.steps, learner.step)
        self.progress.show(learner.step, self.last_eval, self.episodes)
        handlers = {s: signal.signal(s, self.on_signal) for s in STOP_SIGNALS}
        try:
            train_sac(cfg, learner, self)
            self.save()
            finished = learner.step >= cfg.steps and not self.evaluation_due(learner.step)
            if finished:
                save_atomic({"config": config_dict(cfg), "step": learner.step,
                             "action_dim": learner.action_dim,
                             "model": learner.agent.state_dict()}, self.files.agent, "lffds-agent")
        finally:
            for s, handler in handlers.items():
                signal.signal(s, signal.SIG_IGN if self.stop else handler)
        if finished:
            return self.last_eval
        redo = ", its evaluation is redone on resume" if self.evaluation_due(learner.step) else ""
        print(f"{self.stop}: stopped at step {learner.step:,}{redo}; saved "
              f"{self.files.checkpoint}; continue with: python lffds.py --resume --out {cfg.out}",
              file=sys.stderr)
        return None

    def on_signal(self, signum, frame):
        """Stop after this step, an evaluation at once; a second signal only repeats it
        (checkpoints stay whole)."""
        self.stop = signal.Signals(signum).name
        if self.evaluating:
            self.evaluating = False
            raise KeyboardInterrupt

    # -- the loop's hooks -------------------------------------------------------------------------
    def evaluation_due(self, step):
        """Whether this step's evaluation is still to be written (or a signal cut it short)."""
        return self.eval_step < step and (step % self.cfg.eval_every == 0
                                          or step == self.cfg.steps)

    def evaluate(self):
        """One evals.csv row of cfg.eval_episodes episodes (final_eval_episodes at the last step);
        a signal cuts it short, unwritten."""
        self.check_weights_finite()
        step = self.learner.step
        n = self.cfg.final_eval_episodes if step == self.cfg.steps else self.cfg.eval_episodes
        self.evaluating, t0 = True, time.perf_counter()
        with contextlib.suppress(KeyboardInterrupt):
            row = evaluate(self.learner.agent, self.eval_envs, n, self.cfg.eval_seed, self.device,
                           step)
            self.evaluating = False
            self.files.append(self.files.evals,
                              [f"{v}" if isinstance(v, (str, int)) else f"{v:.6g}"
                               for v in map(row.get, EVAL_HEADER)])  # steps exact
            self.last_eval = float(row["return_mean"])
            self.eval_step = step
            # what the evaluation cost, so that a log splits a run's time into training and it
            seconds = time.perf_counter() - t0
            episodes = f"{n:,} episode{'s' * (n != 1)}"
            print(f"evaluation at step {step:,}: {episodes} in {seconds:.1f} s, return "
                  f"{self.last_eval:.2f}", file=sys.stderr, flush=True)

    def end_episode(self, episode, info):
        """The ended episode's train.csv row; a checkpoint when checkpoint_every steps have passed
        since the last."""
        self.episodes += 1
        step = self.learner.step
        self.files.append(self.files.train, (step, self.episodes, f"{episode.ret:.6g}",
                                             episode.length, int(bool(info.get("failure")))))
        if step - self.last_checkpoint >= self.cfg.checkpoint_every:
            self.save()

    def show_progress(self):
        self.progress.show(self.learner.step, self.last_eval, self.episodes)

    # -- divergence -------------------------------------------------------------------------------
    def require_finite(self, what, *values):
        """Stop the run (diverged) unless every value (arrays, numbers) is finite."""
        if not all(np.isfinite(v).all() for v in values):
            raise self.diverged(what)

    def check_weights_finite(self):
        """Raise unless the last losses and the parameters are finite (a host sync: only before
        saves, evaluations)."""
        learner = self.learner
        values = ([torch.as_tensor(v) for v in (learner.losses or {}).values()]
                  + list(learner.agent.parameters()))
        if not torch.stack([torch.isfinite(v).all() for v in values]).all():
            raise self.diverged("loss or weight")

    def diverged(self, what):
        """The error that stops a run whose `what` went non-finite, naming the likely settings."""
        c = self.cfg
        cause = (f"the env's settings (env_kw {list(c.env_kw)})" if what == "observation or reward"
                 else f"a setting too large: b_cut={c.b_cut:g}, init_alpha={c.init_alpha:g}, "
                      f"lr={c.lr:g}")
        kept = ("nothing was saved" if self.last_checkpoint is None else
                f"{self.files.checkpoint} keeps step {self.last_checkpoint:,}, the last good "
                "state")
        return FloatingPointError(f"non-finite {what} at step {self.learner.step:,}, likely from "
                                  f"{cause}: training stopped; {kept}")


class Progress:
    """The rate line on stderr: one as training starts, then one every 60 s (on a tty as in a
    file). Its rate is that of the minute since the line before (an evaluation in it included, as
    its own line says), so that a pause (SIGSTOP) or a slow stretch shows in one line and is gone
    by the next; the ETA is the steps left at that rate."""

    def __init__(self, total, start):
        self.total, self.last, self.shown = total, start, -math.inf

    def show(self, step, last_eval, episodes):
        now = time.time()
        if now - self.shown < 60.0:
            return
        rate = (step - self.last) / max(now - self.shown, 1e-9)  # 0 at the first line
        self.last, self.shown = step, now
        speed = (f"{rate:.1f} steps/s | ETA {(self.total - step) / rate / 60:,.0f} min" if rate > 0
                 else "starting")
        ev = "-" if last_eval is None else f"{last_eval:.2f}"
        print(f"step {step:,}/{self.total:,} | {speed} | eval {ev} | episodes {episodes:,}",
              file=sys.stderr, flush=True)


def load_agent(path, render_mode=None, env_kw=(), **changes):
    """The agent (on the CPU) of a checkpoint, agent or actor file, its config (env_kw added to its
    env keywords, other fields replaced by `changes`, e.g. device) and its env. An actor file holds
    the policy alone: its critics keep their initial weights."""
    return agent_of_state(load_file(path), path, render_mode, env_kw, **changes)


def agent_of_state(state, path, render_mode=None, env_kw=(), **changes):
    """load_agent's work on a state already loaded from `path`."""
    saved = config_from_dict(state["config"], path)
    cfg = dataclasses.replace(saved, env_kw=saved.env_kw + tuple(env_kw), **changes).resolved()
    env = make_env(cfg.env, render_mode=render_mode, **env_overrides(cfg))
    if state["action_dim"] != env.action_space.shape[0]:
        raise ValueError(f"{path}: action_dim={state['action_dim']} does not fit {cfg.env}, whose "
                         f"actions have {env.action_space.shape[0]} dimensions")
    agent = make_sac(cfg, env.observation_space, state["action_dim"])
    if "actor" in state:
        load_weights(agent.actor, state["actor"], path)
    else:
        load_weights(agent, state["model"], path)
    return agent, cfg, env


def export_actor(path, out):
    """--export-actor: the policy of a checkpoint or agent file alone (what --eval, --video and
    --activations use), a quarter of an agent file's size, to `out`, which must not exist yet."""
    check_output_file("out", out)
    state = load_file(path, ("lffds-checkpoint", "lffds-agent"))
    agent, _, _ = agent_of_state(state, path)  # the file is read and verified once
    actor = {"config": state["config"], "step": state["step"], "action_dim": state["action_dim"],
             "actor": agent.actor.state_dict()}
    save_atomic(actor, out, "lffds-actor")
    print(f"{out}: the actor of {path} at step {state['step']:,}, {os.path.getsize(out):,} bytes")
    return out


# -------------------------------------------------------------------------------------------------
# Command line
# -------------------------------------------------------------------------------------------------

COMMANDS = ("resume", "eval", "bench", "report", "activations", "list_extractors", "export_actor")
SETTINGS = tuple(f.name for f in dataclasses.fields(Config))
ENV_FACT_NAMES = {f.name for f in dataclasses.fields(EnvFacts)}
OPTIONS = {  # the options each command reads besides its own; training reads every setting
    None: SETTINGS, "resume": SETTINGS, "bench": SETTINGS + ("bench_seconds",),
    "eval": ("env", "env_kw", "eval_episodes", "eval_seed", "device", "threads", "video",
             "render"),
    "report": ("out", "n_boot"), "activations": ("out",), "list_extractors": (),
    "export_actor": ("out",)}


def flag(name):
    return "--" + name.replace("_", "-")


# no "(default: None)": those helps say their fallback
class _Help(argparse.ArgumentDefaultsHelpFormatter):
    def _get_help_string(self, action):
        return action.help if action.default is None else super()._get_help_string(action)


def build_parser():
    parser = argparse.ArgumentParser(prog="lffds.py", description=__doc__.split("\n\n")[0],
                                     formatter_class=_Help)
    settings = parser.add_argument_group("settings (paper defaults)")
    for f in dataclasses.fields(Config):
        kind = f.type  # X, X | None or tuple[X, ...]
        if isinstance(kind, types.UnionType):
            kind = next(a for a in typing.get_args(kind) if a is not type(None))
        help = f.metadata["help"]
        if f.name in ENV_FACT_NAMES:  # the per-env default, from ENV_FACTS
            per_env = (f"{env} {getattr(facts, f.name)}" for env, facts in ENV_FACTS.items())
            help += f" (default: {', '.join(per_env)})".replace("None", "as --eval-episodes")
        if kind is bool:
            settings.add_argument(flag(f.name), action=argparse.BooleanOptionalAction,
                                  default=f.default, help=help)
        elif kind == tuple[str, ...]:
            settings.add_argument(flag(f.name), action="append", default=None, metavar="KEY=VALUE",
                                  help=help)
        elif typing.get_origin(kind) is tuple:
            settings.add_argument(flag(f.name), nargs="+", type=typing.get_args(kind)[0],
                                  default=f.default, help=help)
        else:
            settings.add_argument(flag(f.name), type=kind, default=f.default, help=help,
                                  choices=CHOICES.get(f.name))
    commands = parser.add_argument_group("commands (default: train)")
    commands.add_argument("--resume", action="store_true", help="continue the run in --out from "
                          "its checkpoint, with its settings; only "
                          f"{', '.join(flag(k) for k in RESUMABLE if k != 'out')} may change")
    commands.add_argument("--eval", metavar="CHECKPOINT", help="evaluate a saved agent "
                          "(checkpoint.pt, agent.pt or an actor file) on its env with its "
                          "settings; --env must match, --env-kw adds to its env keywords, "
                          "--eval-episodes, --eval-seed, --device, --threads replace its own")
    commands.add_argument("--bench", action="store_true",
                          help="measure env steps/s, SAC updates/s, replay bytes per transition")
    commands.add_argument("--bench-seconds", type=float, default=10.0,
                          help="with --bench: its duration")
    commands.add_argument("--list-extractors", action="store_true",
                          help="print each extractor's parameters per env")
    commands.add_argument("--video", metavar="GIF",
                          help="with --eval: record the first episode as an animated gif")
    commands.add_argument("--render", action="store_true",
                          help="with --eval: show the episodes in a window")
    commands.add_argument("--report", nargs="+", metavar="RUNS_DIR",
                          help="tables (report.md) and figures of the runs below these folders, "
                          "written to --out (default: report)")
    commands.add_argument("--n-boot", type=int, default=50_000,
                          help="with --report: bootstrap resamples per cell")
    commands.add_argument("--export-actor", metavar="CHECKPOINT",
                          help="write the actor alone of a checkpoint.pt or agent.pt (enough for "
                          "--eval, --video, --activations) to --out (default: actor.pt)")
    commands.add_argument("--activations", nargs="+", metavar="CHECKPOINT",
                          help="Fig. 7: the item encoder phi of agents on a grid of object "
                          "positions, saved to --out (default: activations.png)")
    return parser


def parse_command_line(parser, argv):
    """(args, given_options): every option, defaults filled in; only those the command line
    gave."""
    defaults = vars(parser.parse_args([]))
    unset = object()  # no default can be it: tells an option given its default from an omitted one
    parsed = parser.parse_args(argv, argparse.Namespace(
        **{k: unset for k in defaults if k != "env_kw"}))  # env_kw appends: its default is None
    given_options = {k: v for k, v in vars(parsed).items() if v is not unset and v is not None}
    return argparse.Namespace(**{**defaults, **given_options}), given_options


def resume_config(settings, folder):
    """The config and checkpoint of the run in `folder` to continue: its saved settings, with the
    RESUMABLE ones given in `settings`. The checkpoint's settings but the RESUMABLE ones must equal
    those of the folder's config.json, and a given setting of any other kind the saved one."""
    run = RunFolder(folder)
    state = load_file(run.checkpoint, ("lffds-checkpoint",))
    saved = state["config"]
    config_from_dict(saved, run.checkpoint)  # its settings, checked
    # absent only when the run was killed before it wrote its first rows
    if os.path.exists(run.config):
        written = read_config(run.config)
        foreign = [f"{k} (checkpoint: {saved.get(k)!r}, config.json: {written.get(k)!r})"
                   for k in SETTINGS if k not in RESUMABLE and saved.get(k) != written.get(k)]
        if foreign:
            raise ValueError(f"{run.checkpoint} is not the checkpoint of the run in {run.config}: "
                             f"{', '.join(foreign)}")
    differ = [f"{flag(k)} (run: {saved.get(k)!r}, now: {v!r})" for k, v in settings.items()
              if k not in RESUMABLE and saved.get(k) != v]
    if differ:
        raise ValueError(f"{folder} is a run of other settings: {', '.join(differ)}; on --resume "
                         f"only {', '.join(map(flag, RESUMABLE))} may change")
    resumable = {k: v for k, v in settings.items() if k in RESUMABLE}
    cfg = config_from_dict({**saved, **resumable, "out": folder}).resolved()
    if state["step"] > cfg.steps:
        raise ValueError(f"steps={cfg.steps} is not accepted: {folder} is at step "
                         f"{state['step']:,}")
    return cfg, state


def list_extractors():
    for env_name in ENVS:
        env = make_env(env_name)
        counts = (f"{name} "
                  f"{count_parameters(make_extractor(name, env.observation_space, env_name)):,}"
                  for name in EXTRACTORS)
        print(f"{env_name}: {', '.join(counts)}")
        env.close()


def check_output_file(name, path, suffixes=()):
    """Refuse, before any work, an output file `path` that does not end in one of `suffixes` (when
    given), is a folder, exists (a file of the user's is never written over), or cannot be
    written: a file named as write_atomic's temporary ones is made beside it and removed."""
    if suffixes:
        _check(name, path, path.lower().endswith(suffixes),
               "a path ending in " + ", ".join(suffixes))
    _check(name, path, not os.path.isdir(path), "a file, not a folder")
    _check(name, path, not os.path.lexists(path), "a path where no file is yet")
    probe = f"{path}.{os.getpid()}.tmp"
    try:
        open(probe, "wb").close()
        os.unlink(probe)
    except OSError:
        folder = os.path.dirname(os.path.abspath(path))
        _check(name, path, False, f"a file in a folder that exists and can be written ({folder})")


def eval_command(args, given_options):
    """--eval: the saved agent on its env with its settings, changed by the options given (see
    build_parser)."""
    if args.render and args.video:
        raise ValueError("--render and --video cannot be combined: a window or a gif")
    if args.video:  # checked before the evaluation, not after it
        check_output_file("video", args.video, (".gif",))
    render_mode = "human" if args.render else "rgb_array" if args.video else None
    changes = {k: given_options[k] for k in ("eval_episodes", "eval_seed", "device", "threads")
               if k in given_options}
    agent, cfg, env = load_agent(args.eval, render_mode, given_options.get("env_kw", ()),
                                 **changes)
    if given_options.get("env", cfg.env) != cfg.env:
        raise ValueError(f"{args.eval} holds a {cfg.env} agent: --env {given_options['env']} does "
                         "not match")
    device = pick_device(cfg)
    agent.to(device)
    n, frames, envs = cfg.eval_episodes, [] if args.video else None, [env]
    if render_mode is None:  # episodes in lockstep, as in training
        envs += [make_env(cfg.env, **env_overrides(cfg)) for _ in range(min(n, EVAL_WAVE) - 1)]
    row = evaluate(agent, envs, n, cfg.eval_seed, device, frames=frames)
    # training stops on a non-finite observation or reward; such an evaluation is no result either
    not_finite = [k for k, v in row.items()
                  if isinstance(v, numbers.Real) and not math.isfinite(v)]
    if not_finite:
        raise FloatingPointError(f"{args.eval}: non-finite {', '.join(not_finite)} in {n} "
                                 f"episodes on {cfg.env}, likely from the env's settings (env_kw "
                                 f"{list(cfg.env_kw)}): no result")
    if args.video:
        from PIL import Image  # Pillow comes with matplotlib

        images = [Image.fromarray(frame) for frame in frames]
        gif = io.BytesIO()  # encoded in memory, then written whole or not at all
        images[0].save(gif, format="GIF", save_all=True, append_images=images[1:], loop=0,
                       duration=round(1000 / env.metadata.get("render_fps", 10)))
        write_atomic(args.video, gif.getbuffer())
        print(f"{args.video}: {len(frames)} frames of the first episode")
    print(f"{args.eval}: {cfg.env}/{cfg.extractor}, {n} episodes from seed {cfg.eval_seed}: "
          f"return {row['return_mean']:.3f} +- {row['return_std']:.3f}, failure rate "
          f"{row['failure_rate']:.2f}"
          + (f" (collisions {row['collision_rate']:.2f}, off the road {row['offroad_rate']:.2f})"
             if "collision_rate" in row else "")
          + (f", mean speed {row['speed_mean']:.2f} m/s" if row["speed_mean"] != "" else "")
          + (f", final pose |dx| {row['dx']:.3f} m |dy| {row['dy']:.3f} m |dyaw| "
             f"{row['dyaw']:.2f} deg r_pose {row['r_pose']:.3f}" if row["dx"] != "" else ""))
    return row


def run_command(args, given_options):
    commands = [c for c in COMMANDS if c in given_options]
    if len(commands) > 1:
        raise ValueError(f"{' and '.join(map(flag, commands))}: one command at a time")
    command = commands[0] if commands else None
    foreign_options = [flag(k) for k in given_options
                       if k not in COMMANDS and k not in OPTIONS[command]]
    if foreign_options:
        raise ValueError(f"{', '.join(foreign_options)}: not an option of "
                         f"{flag(command) if command else 'training'}")
    _check("out", given_options.get("out"), given_options.get("out") != "", "a path")
    if command == "list_extractors":
        return list_extractors()
    if command == "eval":
        return eval_command(args, given_options)
    if command == "report":
        out = args.out or "report"
        _check("out", out, os.path.isdir(out) or not os.path.lexists(out),
               "a folder for report.md and the figures, not a file")
        text = report(args.report, out, n_boot=args.n_boot)
        print(text)
        return text
    if command == "activations":
        return activations_command(args.activations, args.out or "activations.png")
    if command == "export_actor":
        return export_actor(args.export_actor, args.out or "actor.pt")
    settings = {k: v for k, v in given_options.items() if k in SETTINGS}
    if command == "bench":
        return bench(config_from_dict(settings), args.bench_seconds)
    folder = settings["out"] if "out" in settings else config_from_dict(settings).resolved().out
    # the folder's state is read and written under its lock
    with run_lock(folder, new=command != "resume"):
        cfg, state = (resume_config(settings, folder) if command == "resume"
                      else (config_from_dict(settings), None))
        if (state and state["step"] == state["eval_step"] == cfg.steps
                and os.path.exists(RunFolder(cfg.out).agent)):
            print(f"{cfg.out} is finished: {cfg.steps:,} steps, evaluated, agent.pt written; a "
                  "larger --steps trains it on", file=sys.stderr)
            return None
        trainer = Trainer(cfg, state)
        cfg = trainer.cfg
        print(f"training {cfg.extractor} on {cfg.env} for {cfg.steps:,} steps on {trainer.device}"
              + (f", resumed at step {trainer.learner.step:,}" if state else "")
              + f"; run folder {cfg.out}", file=sys.stderr)
        result = trainer.train()
    if result is None:  # stopped by a signal: the shell's code for an interrupt
        sys.exit(130)
    return result


def keep_freed_pages():
    """Let glibc keep the pages of freed tensors: by default it returns them to the OS, and each
    update faults them in again (the README's Speed section gives the cost). Other C libraries:
    nothing changes."""
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return
    # M_MMAP_THRESHOLD: blocks up to 32 MiB (glibc's largest) come from the heap,
    # M_TRIM_THRESHOLD: whose free top goes back to the OS only past 1 GiB
    mallopt(-3, 32 << 20)
    mallopt(-1, 1 << 30)


def main(argv=None):
    """The command line: the command's result, or SystemExit with the README's exit code: 2 refused
    (one line), 1 a diverged run, 130 SIGINT or SIGTERM. While it runs, those signals are its own
    (_interrupt, Trainer.on_signal); then its caller's handlers are back."""
    handlers = {s: signal.signal(s, _interrupt) for s in STOP_SIGNALS}
    try:
        try:
            keep_freed_pages()
            parser = build_parser()
            args, given_options = parse_command_line(parser, sys.argv[1:] if argv is None
                                                     else list(argv))
            try:
                return run_command(args, given_options)
            except (ValueError, TypeError, OSError, MemoryError) as e:
                # values, files, env keywords
                parser.exit(2, f"{parser.prog}: error: {e}\n")
            except FloatingPointError as e:  # a diverged run
                parser.exit(1, f"{parser.prog}: {e}\n")
        finally:
            for s, handler in handlers.items():
                signal.signal(s, handler)
    except KeyboardInterrupt:
        # outside training: nothing to save (a signal that cut an error's line short too)
        sys.exit(130)


# =================================================================================================
# === Appendix: not the method ===
# The highway-env adapter, the benchmark and the experiments (report tables, figures, Fig. 7).
# =================================================================================================

# -------------------------------------------------------------------------------------------------
# Highway (Section IV-A, eq. (6)): highway-env's `highway-v0`, adapted, not reimplemented.
# highway-env moves the traffic and the ego (its loops over all vehicles in numpy, the same
# decisions: highway_sim_class); the adapter sets the original's configuration, maps the action,
# builds the original's observation in numpy (highway-env's Kinematics goes through pandas) and
# gives the original's reward, closeness penalty included, or eq. (6).
# -------------------------------------------------------------------------------------------------

HIGHWAY_CONFIG = {  # the original's highway-env configuration (its LFF-DS repository, c112213)
    "lanes_count": 4, "vehicles_count": 50, "vehicles_density": 3, "offroad_terminal": True,
    "simulation_frequency": 10, "policy_frequency": 10, "duration": 40,  # Hz, Hz, s
    "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": True,
               "acceleration_range": (-6.0, 6.0),  # m/s^2
               "steering_range": (-math.pi / 20, math.pi / 20)},  # rad
    # The original's observation (LFF-DS c112213, Wrappers/): Kinematics' defaults otherwise
    # (normalize, clip, relative, sorted, see_behind=False). HighwayEnv builds the same table in
    # numpy (Kinematics goes through pandas).
    "observation": {"type": "Kinematics", "vehicles_count": 100,
                    "features": ["presence", "x", "y", "vx", "vy", "heading"],
                    "features_range": {"x": [-80, 80], "y": [-20, 20], "vx": [-30, 30],
                                       "vy": [-15, 15]}},
}
# highway-env's cheapest; never read
HIGHWAY_NULL_OBSERVATION = {"type": "AttributesObservation", "attributes": []}
# highway-env's reward with the original's settings: -1 per collision plus
# 0.2 clip((v cos(heading) - 5 m/s) / 25 m/s, 0, 1), times 0 off the road.
HIGHWAY_ORIGINAL_REWARD = {"collision_reward": -1.0, "high_speed_reward": 0.2,
                           "right_lane_reward": 0.0,
                           "reward_speed_range": [5.0, 30.0], "normalize_reward": False}
HIGHWAY_OWN_KEYS = {"observation", *HIGHWAY_ORIGINAL_REWARD,
                    "lane_change_reward"}  # would do nothing, or change r
HIGHWAY_REWARDS = ("original", "eq6")
# IDMVehicle and its subclasses
HIGHWAY_VEHICLE_TYPES = tuple(f"highway_env.vehicle.behavior.{name}Vehicle"
                              for name in ("IDM", "Linear", "Aggressive", "Defensive"))
# key: (type, lowest, highest): highway-env fails below; above, a step or a reset would crawl
HIGHWAY_VALUES = {
    "lanes_count": (int, 1, 100), "vehicles_count": (int, 0, 10_000),
    "controlled_vehicles": (int, 1, 1),  # one ego
    "simulation_frequency": (int, 1, 1000), "policy_frequency": (int, 1, 1000),  # Hz
    # the road is 10 km long: at 30 m/s the ego leaves it after 333 s
    "duration": (float, 0.1, 3600.0),  # s
    "vehicles_density": (float, 0.01, 100.0), "ego_spacing": (float, 0.0, 100.0)}


def highway_config(sim_defaults, overrides):
    """HIGHWAY_CONFIG with `overrides` applied, validated against highway-env's config keys."""
    config = copy.deepcopy({**sim_defaults, **HIGHWAY_CONFIG, **HIGHWAY_ORIGINAL_REWARD})
    for key, value in overrides.items():
        if key in HIGHWAY_OWN_KEYS:
            raise ValueError(f"{key}={value!r}: expected no such key, HighwayEnv computes its own "
                             "observation and reward (the original's or eq. (6))")
        if key not in sim_defaults:
            raise ValueError(f"{key}={value!r}: expected a highway-env config key, one of "
                             f"{', '.join(sorted(set(sim_defaults) - HIGHWAY_OWN_KEYS))}")
        # highway-env imports it by name: only its own classes, never a module
        if key == "other_vehicles_type":
            _check_choice(key, value, HIGHWAY_VEHICLE_TYPES)
        if key == "action":
            _check(key, value, isinstance(value, dict),
                   "a JSON object of ContinuousAction settings")
            value = dict(config["action"], **value)
            if (value.get("type") != "ContinuousAction"
                    or not (value.get("longitudinal") and value.get("lateral"))):
                raise ValueError(f"action={value!r}: expected a ContinuousAction with "
                                 "longitudinal and lateral control")
        if key in HIGHWAY_VALUES:
            kind, low, high = HIGHWAY_VALUES[key]
            number = (isinstance(value, (int, float) if kind is float else int)
                      and not isinstance(value, bool))
            if not (number and low <= value <= high):
                raise ValueError(f"{key}={value!r}: expected "
                                 f"{'an integer' if kind is int else 'a number'} from {low} "
                                 f"to {high}")
        config[key] = value
    # highway-env would skip the simulation
    if config["policy_frequency"] > config["simulation_frequency"]:
        raise ValueError(f"policy_frequency={config['policy_frequency']!r}: expected at most "
                         f"simulation_frequency={config['simulation_frequency']!r}")
    lane = config["initial_lane_id"]
    if lane is not None and not (type(lane) is int and 0 <= lane < config["lanes_count"]):
        raise ValueError(f"initial_lane_id={lane!r}: expected None or a lane index below "
                         f"lanes_count={config['lanes_count']}")
    return config


@functools.cache
def highway_sim_class():
    """highway-env's `highway-v0` env (highway-env 1.12.1, `envs.highway_env.HighwayEnv`) on a
    FastRoad and a FastNetwork: the same simulation, decision for decision, in well under half the
    time. Built on first use, as highway-env is imported only when a Highway env is made."""
    from highway_env import utils
    from highway_env.envs.highway_env import HighwayEnv as HighwaySim
    from highway_env.road.lane import StraightLane
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.objects import Landmark

    def along_x(lane):
        """Whether `lane.local_coordinates(p)` is exactly p - lane.start, numpy over many p at
        once: on a StraightLane along world x (highway-v0's), its dot products with direction
        (1, 0) and direction_lateral (-0, 1) add an exact zero, whatever order or fused
        multiply-add BLAS uses."""
        return (type(lane) is StraightLane and tuple(lane.direction) == (1.0, 0.0)
                and tuple(lane.direction_lateral) == (0.0, 1.0))

    class FastNetwork(RoadNetwork):
        """highway-env's `road.road.RoadNetwork`, with get_closest_lane_index, which every vehicle
        calls once a simulation step, over all lanes at once. highway-v0 builds its lanes once,
        before the first call."""

        # (lane indexes, starts (L, 2) m, lengths (L,) m, headings (L,) rad), or () off
        # highway-v0's lanes
        lanes = None

        def get_closest_lane_index(self, position, heading=None):
            """`RoadNetwork.get_closest_lane_index`: the first lane, in the graph's order, of the
            least `distance_with_heading`, |lateral| + the distance beyond either end
            (+ |heading - the lane's|, heading weight 1, when a heading is given), summed in its
            order."""
            if self.lanes is None:
                lanes = self.lanes_dict()
                self.lanes = () if not all(map(along_x, lanes.values())) else (
                    list(lanes), np.array([lane.start for lane in lanes.values()],
                                          dtype=np.float64).reshape(-1, 2),
                    np.array([lane.length for lane in lanes.values()]),
                    np.array([lane.heading for lane in lanes.values()]))
            if not self.lanes:
                return super().get_closest_lane_index(position, heading)
            indexes, start, length, lane_heading = self.lanes
            s, lateral = (position - start).T  # (L,) m each: local_coordinates
            distance = np.abs(lateral) + np.maximum(s - length, 0) + np.maximum(0 - s, 0)  # (L,) m
            if heading is not None:
                # local_angle
                distance = distance + np.abs(utils.wrap_to_pi(heading - lane_heading))
            return indexes[int(np.argmin(distance))]

    class FastRoad(Road):
        """highway-env's `road.road.Road`, with its two loops over all vehicles, neighbour_vehicles
        and step's collision checks (3/4 of a step), over numpy arrays of all the road's vehicles
        and objects at once."""

        # while the road acts: entities, their index by id, their positions (n, 2) m, a cache by
        # lane
        table = None

        @contextlib.contextmanager
        def tabled(self):
            """The positions of the vehicles and non-Landmark objects, tabled once for every
            neighbour_vehicles call within: the vehicles decide in act and move only in step."""
            entities = [v for v in self.vehicles + self.objects if not isinstance(v, Landmark)]
            position = np.array([v.position for v in entities],
                                dtype=np.float64).reshape(-1, 2)  # (n, 2) m
            self.table = entities, {id(v): i for i, v in enumerate(entities)}, position, {}
            try:
                yield
            finally:
                self.table = None

        def act(self):
            with self.tabled():
                super().act()

        def neighbour_vehicles(self, vehicle, lane_index=None):
            """`Road.neighbour_vehicles`: of the entities but the vehicle itself on the lane
            (within 1 m of its width, from 5 m before its start to 5 m after its end), the nearest
            ahead (s_v >= s; of equal ones the last, as the loop replaces on s_v <= s_front) and
            behind (s_v < s; the first of equal ones, s_v > s_rear). highway-env's own loop outside
            `tabled`, on connected lanes, off highway-v0's lanes."""
            lane_index = lane_index or vehicle.lane_index
            if not lane_index or self.table is None or self.neighbour_vehicles_connected_lanes:
                return super().neighbour_vehicles(vehicle, lane_index)
            entities, index, position, lanes = self.table
            lane = self.network.get_lane(lane_index)
            if lane_index not in lanes:
                lanes[lane_index] = None
                if along_x(lane):
                    s_v, lateral = (position - lane.start).T  # (n,) m each: local_coordinates
                    on_lane = ((np.abs(lateral) <= lane.width / 2 + 1)  # on_lane(margin=1)
                               & (-lane.VEHICLE_LENGTH <= s_v)
                               & (s_v < lane.length + lane.VEHICLE_LENGTH))
                    # NaN: off the lane, in no comparison
                    lanes[lane_index] = np.where(on_lane, s_v, np.nan)
            s_v = lanes[lane_index]
            if s_v is None:
                return super().neighbour_vehicles(vehicle, lane_index)
            s = lane.local_coordinates(vehicle.position)[0]  # m
            ahead, behind = (np.where(s <= s_v, s_v, np.inf),
                             np.where(s_v < s, s_v, -np.inf))  # (n,) m
            if id(vehicle) in index:
                # `v is vehicle`; it is not behind itself, s_v = s
                ahead[index[id(vehicle)]] = np.inf
            # argmin keeps the first: the last of equal ones
            front = len(s_v) - 1 - int(np.argmin(ahead[::-1]))
            rear = int(np.argmax(behind))  # the first of equal ones
            return ((entities[front] if ahead[front] < np.inf else None),
                    (entities[rear] if behind[rear] > -np.inf else None))

        def step(self, dt):
            """`Road.step`: every vehicle moves, then `handle_collisions` of
            (vehicles[i], vehicles[j > i]) and (vehicles[i], objects[k]) in the loop's order, for
            only the pairs within 1 um of `_is_colliding`'s pre-check (centre distance <= the mean
            of both diagonals + the first's speed x dt): nearly all are beyond it, and
            handle_collisions repeats it exactly, so the same pairs reach the polygon test. What a
            pair changes (crashed, impact, hit) moves no one before the next step."""
            for vehicle in self.vehicles:
                vehicle.step(dt)
            n, entities = len(self.vehicles), self.vehicles + self.objects
            if n == 0:
                return
            position = np.array([v.position for v in entities], dtype=np.float64)  # (n + m, 2) m
            diagonal = np.array([v.diagonal for v in entities])  # (n + m,) m
            speed = np.array([v.speed for v in self.vehicles])  # (n,) m/s
            offset = position[None, :] - position[:n, None]  # (n, n + m, 2) m
            distance = np.sqrt((offset * offset).sum(axis=2))  # (n, n + m) m
            reach = ((diagonal[:n, None] + diagonal[None, :]) / 2
                     + speed[:, None] * dt)  # (n, n + m) m
            near = distance <= reach + 1e-6
            near[:, :n] &= np.triu(np.ones((n, n), dtype=bool), 1)  # vehicles[i + 1:]
            for i, j in zip(*np.nonzero(near)):  # row-major: the loop's order
                self.vehicles[i].handle_collisions(entities[j], dt)

    class FastHighwaySim(HighwaySim):
        def _create_road(self):
            super()._create_road()
            # highway-env's road and network as it built them, with the fast methods
            self.road.__class__, self.road.network.__class__ = FastRoad, FastNetwork

    return FastHighwaySim


class HighwayEnv(gymnasium.Env):
    """Highway driving (paper Section IV-A) on highway-env's `highway-v0`, continuous control.

    ## Description
    A straight 4-lane highway (lanes along world x, lane 0 at y = 0 m, 4 m apart, y growing with
    the lane index) with 50 IDM vehicles; drive the ego through traffic as fast as it can without
    crashing or leaving the road. `self.sim` is highway-env's env (its own `highway-v0`, faster:
    highway_sim_class), `self.vehicle` the ego (`position` m, `heading` rad, `speed` m/s).

    ## Action Space
    `Box(-1, 1, (2,), float32)` = (accel, steer). Values outside [-1, 1] are clipped; a wrong shape
    or a non-finite value raises ValueError. A positive acceleration command uses half the positive
    range, as the original.

    | index | meaning | mapping |
    |---|---|---|
    | 0 | longitudinal acceleration | a > 0: 0.5 a 6 m/s^2; else 6 a m/s^2 |
    | 1 | steering angle, applied at once | s pi/20 rad, positive towards higher y |

    ## Observation Space
    `Dict(state=Box((5,)), objects=Box((99, 6)))`, float32: highway-env's `Kinematics` observation
    as the original configured it (LFF-DS c112213, Wrappers/), built in numpy. World frame; x, y,
    v_x, v_y are divided by the original's ranges, 80 m, 20 m, 30 m/s, 15 m/s, and clipped to
    [-1, 1] (velocity = speed times heading direction); headings are raw.

    | key | index | meaning |
    |---|---|---|
    | state | 0, 1 | ego x (reads 1: the ego starts ~180 m down the road), ego y |
    | state | 2, 3 | ego v_x, v_y |
    | state | 4 | ego heading, rad, not normalised |
    | objects | i, 0 | presence, exactly 1.0 or 0.0 |
    | objects | i, 1-4 | dx, dy, dv_x, dv_y of another vehicle relative to the ego (other - ego) |
    | objects | i, 5 | that vehicle's heading, rad, absolute, not normalised |

    A vehicle is seen when |dx| < 80 m (the original zeroes the rows beyond) and, with
    `see_behind=False` (Kinematics' default), dx > -2 ego lengths (-10 m); `see_behind=True` also
    shows those behind within 80 m. Present rows first, sorted by the absolute lane distance |dx|
    (ties keep the simulator's order), then zero rows. 99 rows whatever vehicles_count (the
    original's observation has 100 rows, the ego's first); if more are seen, the nearest 99 are
    kept, with one warning.

    ## Rewards
    `reward="original"` (default, the code behind Table II): highway-env's reward, collision -1,
    0.2 clip((v_f - 5) / 25, 0, 1) with v_f = speed cos(heading) in m/s, 0 on a step off the road;
    then -0.2 on a step that does not fail and ends with the ego "dangerously close": its danger
    zone, its own rectangle 1 m longer at each end and 0.2 m wider on each side (7 m x 2.4 m),
    overlaps another road vehicle's rectangle, once a step (LFF-DS c112213, Wrappers/).
    `reward="eq6"` (the text): r = -1 on a failing step, else 0.4 v_x / 30 m/s, v_x the velocity
    along the lane (negative when reversing).

    ## Starting State
    highway-env's random traffic; the ego in a random lane at 15 m/s, and the first observation
    shows it at 15 m/s (the original's showed highway-env's 25 m/s start). Same seed, same episode,
    bit for bit: the one highway-env's own `highway-v0` drives with the same seed, ego speed and
    mapped actions (a test drives the two side by side).

    ## Episode End
    Terminated on a collision or off the road (more than half a lane outside the outer lanes; with
    `offroad_terminal=False` leaving the road ends nothing): `info["failure"]` True. Truncated
    after duration x policy_frequency = 400 steps (40 s). info: `failure`, `speed` (v_x along the
    lane, m/s), `crashed`, `offroad`, `close` (the ego dangerously close, as above; penalised
    unless the step fails).

    ## Arguments
    `HighwayEnv(render_mode=None, reward="original", see_behind=False, **config)`: `render_mode`
    None, "rgb_array" or "human"; other keywords override highway-env's config (e.g.
    `vehicles_count`, `duration`); an unknown key raises ValueError. `action` must stay a two-axis
    ContinuousAction; `observation` and the reward keys raise ValueError; `other_vehicles_type`,
    which highway-env imports by name, must be one of HIGHWAY_VEHICLE_TYPES (its own).
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    V_MAX = 30.0  # m/s, eq. (6): top of the original's reward speed range
    # m/s, ego speed after reset (the default 25 m/s start tends to crash at once)
    INITIAL_SPEED = 15.0
    POSITIVE_ACCEL_SCALE = 0.5  # positive commands use half the acceleration range
    # the original's reward per dangerously close step (LFF-DS c112213, Wrappers/)
    CLOSE_PENALTY = 0.2
    DANGER_MARGIN = (1.0, 0.2)  # m, the danger zone's margin at the front and back, on each side

    def __init__(self, render_mode=None, reward="original", see_behind=False, **config):
        from highway_env.envs.highway_env import HighwayEnv as HighwaySim

        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}: expected None, 'rgb_array' or 'human'")
        if reward not in HIGHWAY_REWARDS:
            raise ValueError(f"reward={reward!r}: expected one of {', '.join(HIGHWAY_REWARDS)}")
        if not isinstance(see_behind, bool):
            raise ValueError(f"see_behind={see_behind!r}: expected True or False")
        self.render_mode, self.reward, self.see_behind = render_mode, reward, see_behind
        self.config = highway_config(HighwaySim.default_config(), config)
        self.sim = highway_sim_class()(config=dict(self.config,
                                                   observation=HIGHWAY_NULL_OBSERVATION),
                                       render_mode=render_mode)
        self.metadata = dict(self.metadata, render_fps=self.config["policy_frequency"])
        r = HIGHWAY_CONFIG["observation"]["features_range"]
        self.feature_range = np.array([r["x"][1], r["y"][1], r["vx"][1],
                                       r["vy"][1]])  # m, m, m/s, m/s
        self.scale = 1.0 / self.feature_range
        # Kinematics' rows but the ego's
        self.slots = HIGHWAY_CONFIG["observation"]["vehicles_count"] - 1
        self.max_steps = round(self.config["duration"] * self.config["policy_frequency"])
        self.steps, self.warned_overflow = None, False  # None: not reset yet
        self.observation_space = gymnasium.spaces.Dict({
            "state": gymnasium.spaces.Box(-np.inf, np.inf, (5,), np.float32),
            "objects": gymnasium.spaces.Box(-np.inf, np.inf, (self.slots, 6), np.float32),
        })
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)

    @property
    def np_random(self):  # the simulator's generator, which draws the traffic of every reset
        return self.sim.np_random

    @property
    def vehicle(self):  # the ego (highway-env `Vehicle`)
        return self.sim.vehicle

    def reset(self, *, seed=None, options=None):
        if options:
            raise ValueError(f"options={options!r}: HighwayEnv.reset accepts no options")
        super().reset(seed=seed)
        self.sim.reset(seed=seed)
        self.sim.vehicle.speed = self.INITIAL_SPEED
        self.steps = 0
        return self._observe(), self._info()

    def step(self, action):
        if self.steps is None:  # the simulator resets itself when made, on no seed of ours
            raise RuntimeError("HighwayEnv.step() called before reset()")
        accel, steer = self._check_action(action)
        if accel > 0.0:
            accel *= self.POSITIVE_ACCEL_SCALE
        _, sim_reward, _, _, _ = self.sim.step(np.array([accel, steer]))
        self.steps += 1
        info = self._info()
        if self.reward == "eq6":
            reward = -1.0 if info["failure"] else 0.4 * info["speed"] / self.V_MAX  # eq. (6)
        else:
            # HIGHWAY_ORIGINAL_REWARD, then the original wrapper's closeness penalty
            # (LFF-DS c112213, Wrappers/)
            reward = float(sim_reward) - (self.CLOSE_PENALTY
                                          if info["close"] and not info["failure"] else 0.0)
        return self._observe(), reward, info["failure"], self.steps >= self.max_steps, info

    def _check_action(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action={action!r}: expected two finite numbers (accel, steer), "
                             "shape (2,)")
        return np.clip(a, -1.0, 1.0).tolist()

    def _observe(self):
        """The observation dict (see the class docstring): Kinematics' table of the simulator's
        vehicles with the original's far rows dropped, built in numpy. The plain form is
        highway-env's own `KinematicObservation` with HIGHWAY_CONFIG's observation, then zero rows
        where |x| >= 1; a test holds the two equal."""
        ego, road = self.sim.vehicle, self.sim.road
        # no road objects on highway-v0
        vehicles = [ego] + [v for v in road.vehicles if v is not ego] + road.objects
        kin = np.array([(v.position[0], v.position[1], v.speed, v.heading)
                        for v in vehicles])  # m, m, m/s, rad
        x, y, speed, heading = kin.T
        table = np.column_stack([x, y, speed * np.cos(heading), speed * np.sin(heading), heading])
        table[1:, :4] -= table[0, :4]  # relative to the ego; the heading stays absolute
        # normalised, then clipped as Kinematics does
        table[:, :4] = np.clip(table[:, :4] * self.scale, -1.0, 1.0)
        table = table.astype(np.float32)
        lane_distance = x[1:] - x[0]  # m: the lanes run along x from x = 0
        seen = np.abs(table[1:, 0]) < 1.0  # the original zeroes the rows at |x| >= 1, |dx| >= 80 m
        # Kinematics' see_behind=False: more than two ego lengths behind unseen
        if not self.see_behind:
            seen &= lane_distance > -2.0 * ego.LENGTH
        # Kinematics' order: absolute lane distance, nearest first; the stable sort keeps the
        # simulator's order on ties
        order = np.flatnonzero(seen)[np.argsort(np.abs(lane_distance[seen]), kind="stable")]
        if len(order) > self.slots:
            if not self.warned_overflow:
                warnings.warn(f"more vehicles seen than slots={self.slots}; keeping the nearest",
                              stacklevel=2)
                self.warned_overflow = True
            order = order[:self.slots]
        objects = np.zeros((self.slots, 6), np.float32)
        objects[:len(order), 0] = 1.0
        objects[:len(order), 1:] = table[1:][order]
        return {"state": table[0], "objects": objects}

    def _is_close(self):
        """The original wrapper's "dangerously close" (LFF-DS c112213, Wrappers/), checked on the
        positions at the end of the step: the ego's danger zone, its rectangle enlarged by
        DANGER_MARGIN (7 m x 2.4 m) and rotated with its heading, overlaps another road vehicle's
        rectangle now. Vehicles beyond highway-env's collision pre-check with the ego's speed x dt
        are skipped first, as the original does."""
        from highway_env import utils

        ego, dt = self.sim.vehicle, 1.0 / self.config["policy_frequency"]  # s
        # vehicles only, not static road objects
        others = [v for v in self.sim.road.vehicles if v is not ego]
        if not others:
            return False
        offset = np.array([v.position for v in others]) - ego.position  # m
        reach = ((ego.diagonal + np.array([v.diagonal for v in others])) / 2
                 + ego.speed * dt)  # m, the pre-check
        near = np.flatnonzero(np.sqrt((offset * offset).sum(axis=1)) <= reach)
        if len(near) == 0:
            return False
        half_length, half_width = (ego.LENGTH / 2 + self.DANGER_MARGIN[0],
                                   ego.WIDTH / 2 + self.DANGER_MARGIN[1])  # m
        # highway-env's polygon() order
        corners = np.array([[-half_length, -half_width], [-half_length, half_width],
                            [half_length, half_width], [half_length, -half_width]])
        c, s = math.cos(ego.heading), math.sin(ego.heading)
        # rotated by the heading, about the ego's centre
        zone = corners @ np.array([[c, s], [-s, c]]) + ego.position
        zone = np.vstack([zone, zone[:1]])  # closed, as polygon() returns it
        # The first value, "intersecting now"; the displacements only change "will intersect",
        # which is not read.
        return any(utils.are_polygons_intersecting(zone, others[i].polygon(), ego.velocity * dt,
                                                   others[i].velocity * dt)[0] for i in near)

    def _info(self):
        """failure, speed (the ego's velocity along the lane at its position, m/s: v_x of eq. (6)),
        crashed, offroad, close."""
        ego = self.sim.vehicle
        offroad = not ego.on_road
        lane_heading = ego.lane.heading_at(ego.lane.local_coordinates(ego.position)[0])  # rad
        return {"failure": bool(ego.crashed or (self.config["offroad_terminal"] and offroad)),
                "speed": float(ego.speed * math.cos(ego.heading - lane_heading)),
                "crashed": bool(ego.crashed), "offroad": offroad, "close": self._is_close()}

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn('HighwayEnv.render() called without a render_mode; pass '
                                  '"rgb_array" or "human"')
            return None
        if self.render_mode == "rgb_array" and self.sim.viewer is None:
            from highway_env.envs.common.graphics import EnvViewer

            self.sim.viewer = EnvViewer(self.sim)
            # highway-env stops drawing under SDL's dummy video driver, which offscreen drawing
            # does not need
            self.sim.viewer.enabled = True
        return self.sim.render()

    def close(self):
        self.sim.close()


# -------------------------------------------------------------------------------------------------
# Benchmark
# -------------------------------------------------------------------------------------------------

def bench(cfg, seconds=10.0):
    """Env steps/s (random actions, resets included), SAC updates/s at the paper's architecture and
    batch on real observations of the env, and replay bytes per transition."""
    cfg = cfg.resolved()
    _check("bench_seconds", seconds, 0 < seconds <= 86_400,
           "a positive number of seconds, at most a day")
    device = pick_device(cfg)
    env = make_env(cfg.env, **env_overrides(cfg))
    action_dim = env.action_space.shape[0]
    check_sizes(env.observation_space, action_dim, cfg.batch_size)
    capacity = max(20_000, 2 * cfg.batch_size)  # it fills to two batches
    rng = np.random.default_rng(cfg.seed)
    buffer = ReplayBuffer(capacity, env.observation_space, action_dim, seed=cfg.seed)
    obs, _ = env.reset(seed=cfg.seed)
    n, env_time, t0 = 0, 0.0, time.perf_counter()
    while time.perf_counter() - t0 < seconds / 2 or len(buffer) < 2 * cfg.batch_size:
        action = rng.uniform(-1, 1, action_dim).astype(np.float32)
        t1 = time.perf_counter()  # the env alone is timed, not the buffer
        next_obs, reward, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            next_start = env.reset()[0]
        env_time += time.perf_counter() - t1
        buffer.add(obs, action, reward, terminated, next_obs, terminated or truncated)
        obs = next_start if terminated or truncated else next_obs
        n += 1
    env_rate = n / env_time
    print(f"env {cfg.env}: {env_rate:,.0f} steps/s (random actions, resets included)")
    if cfg.env == "highway":
        sim_rate = highway_env_rate(cfg.seed, seconds / 2)
        print(f"highway-env's own loop with its Kinematics observation: {sim_rate:,.1f} steps/s "
              f"(the same episodes); the adapter x{env_rate / sim_rate:.2f}")

    torch.manual_seed(cfg.seed)
    agent = make_sac(cfg, env.observation_space, action_dim).to(device)
    cuda = device.type == "cuda"
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    for _ in range(3):  # warm-up
        agent.update(buffer.sample(cfg.batch_size, device))
    sync()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds / 2:
        agent.update(buffer.sample(cfg.batch_size, device))
        n += 1
    sync()
    update_rate = n / (time.perf_counter() - t0)
    memory = (f", at most {torch.cuda.max_memory_allocated(device) / 2**20:,.0f} MiB GPU memory"
              if cuda else "")
    print(f"SAC {cfg.extractor} on {device}, batch {cfg.batch_size}, "
          f"{torch.get_num_threads()} threads: {update_rate:.1f} updates/s{memory}")
    env_ms, update_ms = 1e3 / env_rate, 1e3 / update_rate
    print(f"training step: env {env_ms:.3f} ms + update {update_ms:.2f} ms; the update is "
          f"{100 * update_ms / (env_ms + update_ms):.1f} % of a step")
    full = ReplayBuffer(1_000_000, env.observation_space, action_dim)  # pages stay untouched
    per_transition = full.nbytes / full.capacity
    print(f"replay: {per_transition:,.0f} bytes per transition, {full.nbytes / 1e9:.2f} GB for "
          "1,000,000 transitions")
    print(f"bench: env={cfg.env} updates_per_s={update_rate:.2f} env_steps_per_s={env_rate:.0f} "
          f"buffer_bytes_per_transition={per_transition:.0f}")
    return update_rate, env_rate, per_transition


def highway_env_rate(seed, seconds):
    """Steps/s of highway-env's own `highway-v0` loop with its Kinematics observation of
    HIGHWAY_CONFIG (pandas included), what the adapter replaces: bench's random actions, mapped as
    HighwayEnv maps them, resets included, the ego at 15 m/s after each reset, so the same seed
    drives the same episodes."""
    from highway_env.envs.highway_env import HighwayEnv as HighwaySim

    sim = HighwaySim(config=highway_config(HighwaySim.default_config(), {}))
    rng = np.random.default_rng(seed)
    sim.reset(seed=seed)
    sim.vehicle.speed = HighwayEnv.INITIAL_SPEED
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        accel, steer = rng.uniform(-1, 1, 2).astype(np.float32).tolist()
        if accel > 0.0:
            accel *= HighwayEnv.POSITIVE_ACCEL_SCALE
        _, _, terminated, truncated, _ = sim.step(np.array([accel, steer]))
        if terminated or truncated:
            sim.reset()
            sim.vehicle.speed = HighwayEnv.INITIAL_SPEED
        n += 1
    return n / (time.perf_counter() - t0)


# -------------------------------------------------------------------------------------------------
# Experiments: IQM over runs with stratified-bootstrap CIs (Agarwal et al. 2021); Tables II, IV, V;
# Fig. 4-7
# -------------------------------------------------------------------------------------------------

REPORT_ENVS = {"highway": "Highway", "countryroad": "Country Road",
               "parking": "Parking"}  # Table II's columns
# the tasks whose failure rate and mean speed the report follows over training (Fig. 5), and what
# their failure is
FAILURE_TITLES = {"countryroad": "failure rate",
                  "highway": "failure rate (a collision or off the road)"}
REPORT_AGENTS = {"cnn": "CNN", "flat": "Flat", "ds": "DS", "positional": "Positional+DS",
                 "siren": "SIREN+DS", "lffds": "LFF-DS"}  # the tables' rows, in order
# a new one, by its name, last
REPORT_AGENTS.update((name, name) for name in EXTRACTORS if name not in REPORT_AGENTS)
# of evals.csv: empty on envs without them
OPTIONAL_COLUMNS = ("speed_mean", "dx", "dy", "dyaw", "r_pose")
TABLE2_ROWS, TABLE5_ROWS = ("cnn", "flat", "ds", "lffds"), ("ds", "positional", "siren", "lffds")
# (X, Y) of P(X > Y): the pairs the paper compares in Tables II and V
# (Table II's claims: CNN below LFF-DS and DS on Highway and Country Road, below Flat on Parking;
# Table V's: SIREN+DS below LFF-DS everywhere, "especially low" on Highway, below every other)
IMPROVEMENT_PAIRS = (("lffds", "ds"), ("lffds", "flat"), ("ds", "flat"), ("lffds", "cnn"),
                     ("ds", "cnn"), ("flat", "cnn"), ("positional", "ds"), ("lffds", "positional"),
                     ("siren", "ds"), ("lffds", "siren"), ("positional", "siren"))
# runs an agent needs for a significance test: one run's bootstrap interval is its value alone
MIN_RUNS_TESTED = 2
TABLE4_METRICS = (("dx", "Δx [m] ↓", 2), ("dy", "Δy [m] ↓", 2),
                  ("dyaw", "Δyaw [deg] ↓", 2), ("r_pose", "r_pose ↑", 3),
                  ("failure_rate", "failure rate ↓ (not in the paper's table)", 2))


def iqm(scores):
    """Interquartile mean over the last axis: rliable's 25 % trimmed mean, which cuts floor(n / 4)
    scores from each end (n = 10 keeps the middle 6; n < 4 trims nothing)."""
    x = np.asarray(scores, dtype=float)
    n = x.shape[-1]
    k = n // 4  # floor(0.25 n) as scipy.stats.trim_mean, which rliable calls
    if k:
        x = np.partition(x, (k, n - k - 1), axis=-1)  # only the two cut points need ordering
    return x[..., k:n - k].mean(axis=-1)


def bootstrap_ci(scores, n_boot=50_000, ci=0.95, seed=0):
    """(point, low, high): the IQM of the run scores and the central `ci` of its bootstrap
    distribution (rliable's percentile interval; each report cell is one task, so rliable's
    stratified bootstrap is this plain one)."""
    x = np.asarray(scores, dtype=float)
    boot = iqm(x[np.random.default_rng(seed).integers(0, x.size, size=(n_boot, x.size))])
    low, high = np.percentile(boot, [50.0 * (1.0 - ci), 50.0 * (1.0 + ci)])
    return float(iqm(x)), float(low), float(high)


def probability_of_improvement(x, y):
    """P(X > Y) of Agarwal et al. (2021) on one task: the chance that a run of X scores above a run
    of Y, a tie counting one half (the Mann-Whitney U statistic over n_x n_y, as rliable's
    probability_of_improvement), over the last two axes (..., n_x) and (..., n_y)."""
    x, y = np.asarray(x, dtype=float)[..., :, None], np.asarray(y, dtype=float)[..., None, :]
    return ((x > y) + 0.5 * (x == y)).mean(axis=(-2, -1))


def improvement_ci(x, y, n_boot=50_000, ci=0.95, seed=0):
    """(point, low, high): P(X > Y) and the central `ci` of its bootstrap distribution, X's runs
    and Y's resampled independently (rliable's StratifiedIndependentBootstrap on one task,
    percentile interval)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    rng = np.random.default_rng(seed)
    boot = probability_of_improvement(x[rng.integers(0, x.size, size=(n_boot, x.size))],
                                      y[rng.integers(0, y.size, size=(n_boot, y.size))])
    low, high = np.percentile(boot, [50.0 * (1.0 - ci), 50.0 * (1.0 + ci)])
    return float(probability_of_improvement(x, y)), float(low), float(high)


# the settings that make a run: all but where and how fast it ran, and how far it is planned to go
# (training to a step does not depend on the plan, so a 100k run continued to 200k is one run)
RUN_IDENTITY = tuple(k for k in SETTINGS if k not in ("out", "device", "threads", "checkpoint_every",
                                                      "save_buffer", "steps"))


def load_runs(paths):
    """The runs in `paths` (run folders, or folders searched for them): dicts of path, config, env,
    extractor, seed, steps, b_cut, evals (evals.csv's columns, empty cells NaN) and counted_once. A
    run that cannot be read (foreign, incomplete, a bad number) is left out with a warning naming
    the file. Runs of one seed and the same settings (RUN_IDENTITY) count once, as the furthest
    evaluated: a copy, or a 100k run and its continuation to 200k; each other one is in that run's
    counted_once, (path, None) where its evaluations are the kept run's first, else (path, the
    step of the first that differs), with a warning."""
    folders = {}
    for root in map(Path, [paths] if isinstance(paths, (str, os.PathLike)) else paths):
        configs = ([root / "config.json"] if (root / "config.json").is_file()
                   else sorted(root.rglob("config.json")))
        if not configs:
            raise FileNotFoundError(f"no runs in {root}: no config.json in it or below it")
        folders.update((path.parent.resolve(), None) for path in configs)
    by_key = {}
    for folder in folders:
        try:
            run = _load_run(folder)
        except ValueError as e:
            print(f"warning: {e}: left out of the report", file=sys.stderr)
            continue
        by_key.setdefault(tuple(json.dumps(run["config"].get(k)) for k in RUN_IDENTITY),
                          []).append(run)
    if not by_key:
        raise ValueError(f"no run in {', '.join(map(str, folders))} can be read "
                         "(the warnings say why)")
    kept = []
    for same in by_key.values():
        # the furthest evaluated (the first found of them: sorted is stable), then the others
        run, *others = sorted(same, key=lambda r: -r["evals"]["step"][-1]
                              if r["evals"]["step"].size else 1)
        run["counted_once"] = [(r["path"], _first_difference(r["evals"], run["evals"]))
                               for r in others]
        kept.append(run)
        for path, step in run["counted_once"]:
            how = (f"its evaluations are {run['path']}'s first" if step is None else
                   f"its evaluations differ from {run['path']}'s at step {step}")
            print(f"warning: {path}: {run['env']}/{run['extractor']} seed {run['seed']} with the "
                  f"same settings as {run['path']}, {how}: counted once, as {run['path']}",
                  file=sys.stderr)
    return kept


def _first_difference(evals, further):
    """None where the evaluations `evals` are the first rows of `further`, else the step of the
    first row that differs (NaN equal to NaN: an env without a measure)."""
    for i, step in enumerate(evals["step"]):
        if i >= further["step"].size or not all(
                np.array_equal(values[i], further[c][i], equal_nan=True)
                for c, values in evals.items()):
            return int(step)
    return None


def _load_run(folder):
    """One run of load_runs, or a one-line ValueError naming the file that is not an lffds
    run's."""
    path = folder / "config.json"
    config = read_config(path)
    env, extractor, seed, steps, b_cut = (config.get(k)
                                          for k in ("env", "extractor", "seed", "steps", "b_cut"))
    if (env not in ENVS or extractor not in EXTRACTORS or type(seed) is not int
            or type(steps) is not int or not isinstance(b_cut, (type(None), int, float))):
        raise ValueError(f"{path}: env={env!r}, extractor={extractor!r}, seed={seed!r}, "
                         f"steps={steps!r}, b_cut={b_cut!r}: expected an lffds run's config")
    # its settings checked as the command line's, the defaults of those it does not name filled in
    # (a file of an earlier lffds), so that runs group by what they ran
    settings = config_dict(config_from_dict(
        {k: v for k, v in config.items() if k not in PROVENANCE}, path).resolved())
    path = folder / "evals.csv"
    if not path.is_file():
        raise ValueError(f"{path}: missing, an incomplete run")
    by_step = {}
    for record in csv_records(path, EVAL_HEADER):
        step = csv_step(path, record["step"])
        if step > steps:
            raise ValueError(f"{path}: step={record['step']!r}: expected at most the run's "
                             f"steps={steps}")
        if step in by_step:  # Table II would take one row, Fig. 4 the other
            raise ValueError(f"{path}: step={step} in two rows: expected one evaluation a step")
        by_step[step] = record
    evals = {c: [] for c in EVAL_HEADER if c != "returns"}
    # ordered by step: a run's final evaluation is its largest step's, whatever the rows' order
    for step, record in sorted(by_step.items()):
        for column in EVAL_HEADER[1:]:
            text = record[column]
            if not text and column in OPTIONAL_COLUMNS:
                # the env has no such measure (speed, final pose)
                values = [math.nan]
            else:  # a bad or non-finite number: the run is left out of every table alike
                values = []
                with contextlib.suppress(ValueError):
                    values = [float(t) for t in text.split()]
                if not (values and (len(values) == 1 or column == "returns")
                        and all(map(math.isfinite, values))):
                    raise ValueError(
                        f"{path}: {column}={text!r} in the row of step {step}: expected "
                        f"{'finite numbers' if column == 'returns' else 'a finite number'}")
            if column in evals:
                evals[column].append(values[0])
        evals["step"].append(step)
    evals = {c: np.array(values, dtype=np.int64 if c == "step" else float)
             for c, values in evals.items()}
    return {"path": folder, "config": settings, "env": env, "extractor": extractor, "seed": seed,
            "steps": steps, "b_cut": settings["b_cut"], "evals": evals}


def _run_name(path):  # results/parking-100k/parking-ds-s0 -> parking-100k/parking-ds-s0
    return f"{path.parent.name}/{path.name}"


def _setting_text(value):
    return f"{value:g}" if isinstance(value, float) else json.dumps(value)


def _group_runs(runs):
    """Agents per env: one group per extractor, split by the settings its runs differ in
    (RUN_IDENTITY but the seed), which its label names: "SIREN+DS (siren_omega=1)". b_cut: the
    group's when it is one of those settings (a b_cut sweep), else None."""
    by_pair = {}
    for run in runs:
        by_pair.setdefault((run["env"], run["extractor"]), []).append(run)
    groups = []
    for (env, extractor), pair_runs in by_pair.items():
        varying = [k for k in RUN_IDENTITY if k != "seed"
                   and len({json.dumps(r["config"][k]) for r in pair_runs}) > 1]
        by_settings = {}
        for r in pair_runs:
            by_settings.setdefault(tuple(r["config"][k] for k in varying), []).append(r)
        for values, same in by_settings.items():
            named = ", ".join(f"{k}={_setting_text(v)}" for k, v in zip(varying, values))
            # numbers in their order, before any other value
            order = [(0, v, "") if isinstance(v, (int, float)) else (1, 0, json.dumps(v))
                     for v in values]
            groups.append({"env": env, "extractor": extractor, "split": bool(varying),
                           "b_cut": same[0]["b_cut"] if "b_cut" in varying else None,
                           "label": REPORT_AGENTS[extractor] + f" ({named})" * bool(varying),
                           "order": (list(REPORT_AGENTS).index(extractor), *order),
                           "runs": same})
    return sorted(groups, key=lambda g: (list(REPORT_ENVS).index(g["env"]), g["order"]))


def _cell(pairs, n_boot, seed):
    """IQM over runs [CI], the run count and the evaluation steps behind it, from the runs'
    (step, value) pairs; runs whose value is empty are left out (None when none is left)."""
    pairs = [(s, v) for s, v in pairs if math.isfinite(v)]
    if not pairs:
        return None
    steps, values = zip(*pairs)
    point, low, high = bootstrap_ci(values, n_boot, seed=seed)
    return {"point": point, "low": low, "high": high, "n": len(values),
            "steps": (int(min(steps)), int(max(steps)))}


def _curve(runs, metric, n_boot, seed):
    """IQM and CI at each evaluation step over the runs that have that step."""
    curve = []
    for step in sorted({int(s) for r in runs for s in r["evals"]["step"]}):
        cell = _cell([(step, r["evals"][metric][i]) for r in runs
                      for i in np.flatnonzero(r["evals"]["step"] == step)[:1]], n_boot, seed)
        if cell:
            curve.append((step, cell))
    return curve


def _steps_label(low, high=None):
    """Environment steps as 100k, 1M, 1.5M; a range as 600k-1M."""
    def one(s):
        if s >= 1_000_000 and s % 100_000 == 0:
            return f"{s / 1e6:g}M"
        return f"{s / 1e3:g}k" if s >= 1_000 and s % 100 == 0 else str(s)
    return one(low) if high is None or high == low else f"{one(low)}-{one(high)}"


def _format(cell, d, with_steps=True):
    if cell is None:
        return "-"
    where = f"n={cell['n']}, {_steps_label(*cell['steps'])}" if with_steps else f"n={cell['n']}"
    return f"{cell['point']:.{d}f} [{cell['low']:.{d}f}, {cell['high']:.{d}f}] ({where})"


def _markdown_table(header, rows):
    return "\n".join(["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
                     + ["| " + " | ".join(row) + " |" for row in rows])


def _agent_table(groups, extractors, title):
    """The section `title` of Tables II and V: final returns, rows agents of `extractors`, columns
    envs; [] if empty."""
    chosen = [g for g in groups if g["extractor"] in extractors and g["final"]["return_mean"]]
    envs = [e for e in REPORT_ENVS if any(g["env"] == e for g in chosen)]
    cells = {(g["label"], g["env"]): _format(g["final"]["return_mean"], 2) for g in chosen}
    labels = sorted({g["label"]: g["order"] for g in chosen}.items(), key=lambda kv: kv[1])
    rows = [[label] + [cells.get((label, env), "-") for env in envs] for label, _ in labels]
    return (["", f"## {title}", "",
             _markdown_table(["Agent"] + [REPORT_ENVS[e] for e in envs], rows)] if rows else [])


# the Fig. 5 measures compared like the return (Country Road's claim "from 200 000 training steps
# onwards LFF-DS exceeds all other tested architectures in both objectives"): title, +1 where
# higher is better, -1 where lower is
FIG5_IMPROVEMENT = {"failure_rate": ("failure rate", -1), "speed_mean": ("mean speed", 1)}


def _improvement_table(groups, n_boot, seed, metric="return_mean"):
    """P(X better than Y) in the final `metric` [95 % CI] for each pair of IMPROVEMENT_PAIRS an env
    has runs of (the return's on every env, a Fig. 5 measure's on FAILURE_TITLES' envs); [] if
    none."""
    title, sense = FIG5_IMPROVEMENT.get(metric, ("evaluation return", 1))
    words = (("above", "below") if metric == "return_mean"
             else ("better", "worse") if sense > 0 else ("worse", "better"))
    chosen = [g for g in groups if not g["split"] and metric in g["curve"]]
    finals = {(g["env"], g["extractor"]): [(r["evals"]["step"][-1], r["evals"][metric][-1])
                                           for r in g["runs"]
                                           if math.isfinite(r["evals"][metric][-1])]
              for g in chosen}  # each run's last evaluation
    curves = {(g["env"], g["extractor"]): dict(g["curve"][metric]) for g in chosen}
    rows = []
    for env in REPORT_ENVS:
        for x, y in IMPROVEMENT_PAIRS:
            if finals.get((env, x)) and finals.get((env, y)):
                (x_steps, x_values), (y_steps, y_values) = (zip(*finals[env, x]),
                                                            zip(*finals[env, y]))
                point, low, high = improvement_ci(sense * np.array(x_values),
                                                  sense * np.array(y_values), n_boot, seed=seed)
                steps = x_steps + y_steps
                where = (f"n={len(x_values)} vs {len(y_values)}, "
                         f"{_steps_label(min(steps), max(steps))}")
                single = [REPORT_AGENTS[a] for a, r in ((x, x_values), (y, y_values))
                          if len(r) < MIN_RUNS_TESTED]
                rows.append([REPORT_ENVS[env], f"{REPORT_AGENTS[x]} > {REPORT_AGENTS[y]}",
                             f"{point:.2f} [{low:.2f}, {high:.2f}] ({where})",
                             f"no test: one run of {' and '.join(single)}" if single
                             else "yes" if low > 0.5 else "no",
                             _intervals_apart(curves[env, x], curves[env, y], words)])
    if not rows:
        return []
    if metric == "return_mean":
        text = ("P(X > Y): the chance that a run of X ends above a run of Y, ties counting half "
                "(Agarwal et al. 2021), [95 % percentile interval, X's and Y's runs resampled "
                f"independently, {n_boot} resamples, seed {seed}]. "
                "X is significantly better than Y where the interval lies above 0.5. The last "
                "column is the weaker test, over training: the evaluations at which the two IQM "
                "intervals of the return (Fig. 4's data) do not overlap. Neither test is made "
                "with a single run of an agent, whose interval is its value alone.")
    else:
        lower = "lower" if sense < 0 else "higher"
        text = (f"As for the return, on the {title} of each run's last evaluation, {lower} being "
                f"better: X > Y is the chance that a run of X ends with a {lower} {title} than a "
                f"run of Y; the last column, where the {title}'s IQM intervals (Fig. 5's data) "
                "are apart, X better or worse.")
    return ["", f"## Probability of improvement, final {title}", "", text, "",
            _markdown_table(["Env", "X > Y", "P(X > Y) [95 % CI]", "interval above 0.5",
                             "IQM intervals apart"], rows)]


def _intervals_apart(x, y, words=("above", "below")):
    """Where two curves' ({step: cell}) IQM intervals do not overlap: 'X above at 30k, 60k; below
    at none (of 10 evaluations)', over the steps both have with MIN_RUNS_TESTED runs or more
    each; `words` for X's interval higher and lower ("worse", "better" where lower is better)."""
    both = set(x) & set(y)
    shared = sorted(s for s in both if min(x[s]["n"], y[s]["n"]) >= MIN_RUNS_TESTED)
    if not shared:
        return "no test: one run"
    above = [_steps_label(s) for s in shared if x[s]["low"] > y[s]["high"]]
    below = [_steps_label(s) for s in shared if x[s]["high"] < y[s]["low"]]
    untested = (f"; {len(both) - len(shared)} with one run untested" if len(shared) < len(both)
                else "")
    return (f"X {words[0]} at {', '.join(above) or 'none'}; {words[1]} at "
            f"{', '.join(below) or 'none'} (of {len(shared)} evaluations{untested})")


def _curve_table(groups, metric, decimals):
    """Rows: evaluation steps; columns: agents; cells: IQM [CI] (n) of `metric` at that step."""
    steps = sorted({s for g in groups for s, _ in g["curve"][metric]})
    rows = [[_steps_label(step)] + [_format(dict(g["curve"][metric]).get(step), decimals,
                                            with_steps=False)
                                    for g in groups] for step in steps]
    return _markdown_table(["Step"] + [g["label"] for g in groups], rows)


def report(paths, out_dir, n_boot=50_000, seed=0):
    """Tables II, IV, V and the data of Fig. 4-6 of the runs under `paths` in out_dir/report.md
    (returned) with the figures fig4_return.png, fig5_countryroad.png and fig5_highway.png
    (failure rate and mean speed of Country Road's and Highway's runs), fig6_bcut.png (one
    extractor at several b_cut). Cells: IQM over runs [95 % CI] (n runs, evaluation step(s));
    n_boot and seed set every cell's bootstrap."""
    _check("n_boot", n_boot, isinstance(n_boot, int) and 0 < n_boot <= 10**7,
           "a positive integer, at most 10^7")
    runs = load_runs(paths)
    evaluated = [r for r in runs if r["evals"]["step"].size]
    if not evaluated:
        raise ValueError(f"none of the {len(runs)} runs in {paths} has an evaluation yet")
    groups = _group_runs(evaluated)
    for g in groups:
        metrics = ["return_mean"] + [m for m, _, _ in TABLE4_METRICS] * (g["env"] == "parking")
        g["final"] = {m: _cell([(r["evals"]["step"][-1], r["evals"][m][-1]) for r in g["runs"]],
                               n_boot, seed)
                      for m in metrics}  # each run's last evaluation
        metrics = ["return_mean"] + ["failure_rate", "speed_mean"] * (g["env"] in FAILURE_TITLES)
        g["curve"] = {m: _curve(g["runs"], m, n_boot, seed) for m in metrics}
    colours = {label: f"C{i % 10}" for i, label in
               enumerate(dict.fromkeys(g["label"]
                                       for g in sorted(groups, key=lambda g: g["order"])))}

    text = ["# Results", "", f"{len(evaluated)} runs. Cells: IQM over runs [95 % percentile "
            f"interval of a stratified bootstrap, {n_boot} resamples, seed {seed}] (n = runs, "
            "evaluation step(s) behind the cell; final = each run's last evaluation)."]
    skipped = [r for r in runs if not r["evals"]["step"].size]
    if skipped:
        text += ["", "Left out, no evaluation yet: " + ", ".join(r["path"].name for r in skipped)]
    twice = [(r, path, step) for r in runs for path, step in r["counted_once"]]
    if twice:  # a copy, or a run's beginning beside its continuation (a 100k run's to 200k)
        text += ["", "Counted once, as the furthest evaluated (one seed with the same settings "
                 "found twice): " + "; ".join(
                     f"{_run_name(path)} as {_run_name(r['path'])} ("
                     + ("its first evaluations" if step is None else
                        f"which differs from it at {_steps_label(step)}") + ")"
                     for r, path, step in twice)]
    text += _agent_table(groups, TABLE2_ROWS, "Table II: final evaluation return")
    pose_agents = [g for g in groups if g["env"] == "parking" and g["final"]["dx"]]
    if pose_agents:
        rows = [[title] + [_format(g["final"][m], d) for g in pose_agents]
                for m, title, d in TABLE4_METRICS]
        text += ["", "## Table IV: final pose on Parking", "",
                 _markdown_table(["Metric"] + [g["label"] for g in pose_agents], rows)]
    text += _agent_table(groups, TABLE5_ROWS, "Table V: Fourier variants, final evaluation return")
    for metric in ("return_mean", *FIG5_IMPROVEMENT):
        text += _improvement_table(groups, n_boot, seed, metric)

    panels = []
    for env in [e for e in REPORT_ENVS if any(g["env"] == e for g in groups)]:
        env_groups = [g for g in groups if g["env"] == env]
        text += ["", f"## Fig. 4 data: evaluation return over training, {REPORT_ENVS[env]}", "",
                 _curve_table(env_groups, "return_mean", 2)]
        panels.append((REPORT_ENVS[env], "evaluation return",
                       [(g["label"], g["curve"]["return_mean"]) for g in env_groups]))
    figures = {"fig4_return.png": (_plot_curve_panels, panels, colours)}  # drawn once checked

    for env, failure in FAILURE_TITLES.items():  # Fig. 5 is Country Road's; Highway's is alike
        road, name = [g for g in groups if g["env"] == env], REPORT_ENVS[env]
        if not road:
            continue
        panels = []
        for metric, title, d in (("failure_rate", failure, 3),
                                 ("speed_mean", "mean velocity [m/s]", 2)):
            text += ["", f"## Fig. 5 data: {title} over training, {name}", "",
                     _curve_table(road, metric, d)]
            panels.append((name, title, [(g["label"], g["curve"][metric]) for g in road]))
        figures[f"fig5_{env}.png"] = (_plot_curve_panels, panels, colours)

    sweeps = [g for g in groups if g["split"] and g["b_cut"] is not None]
    if sweeps:
        for g in sweeps:  # each run's first evaluation after 10 % of its planned steps
            g["early"] = _cell(
                [(r["evals"]["step"][i], r["evals"]["return_mean"][i]) for r in g["runs"]
                 for i in np.flatnonzero(r["evals"]["step"] >= 0.1 * r["steps"])[:1]],
                n_boot, seed)
        rows = [[REPORT_ENVS[g["env"]], REPORT_AGENTS[g["extractor"]], f"{g['b_cut']:g}",
                 _format(g["final"]["return_mean"], 2), _format(g["early"], 2)] for g in sweeps]
        text += ["", "## Fig. 6 data: final return over b_cut", "", _markdown_table(
            ["Env", "Agent", "b_cut", "final return", "return after 10 % of the steps"], rows)]
        figures["fig6_bcut.png"] = (_plot_bcut, sweeps)

    markdown = "\n".join(text + ["", "Figures: " + ", ".join(figures), ""])
    # every output checked before any is written: a refused one leaves no figure of this report
    # beside the last report's files (which a new report replaces)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in [*figures, "report.md"]:
        path = out_dir / name
        blocked = ("a folder" if path.is_dir()
                   else "read-only" if path.exists() and not os.access(path, os.W_OK) else None)
        _check("out", str(out_dir), not blocked,
               f"a folder in which the report can write {name} ({path} is {blocked})")
    for name, (plot, *args) in figures.items():
        plot(*args, out_dir / name)
    write_atomic(out_dir / "report.md", markdown.encode())
    return markdown


def save_figure(fig, path):
    """A matplotlib Figure in the format its path's suffix names, at 120 dpi, encoded in memory
    and written whole or not at all (write_atomic)."""
    data = io.BytesIO()
    fig.savefig(data, format=Path(path).suffix[1:].lower(), dpi=120)
    write_atomic(path, data.getbuffer())


def _plot_curve_panels(panels, colours, out_png):
    """Side by side panels (title, ylabel, [(label, curve)]): IQM line with its CI band."""
    from matplotlib.figure import Figure  # no pyplot: no global figure state, any backend
    from matplotlib.ticker import FuncFormatter

    fig = Figure(figsize=(4.5 * len(panels), 3.6), layout="constrained")
    for ax, (title, ylabel, lines) in zip(np.atleast_1d(fig.subplots(1, len(panels))), panels):
        for label, curve in lines:
            steps, cells = np.array([s for s, _ in curve]), [c for _, c in curve]
            ax.plot(steps, [c["point"] for c in cells], color=colours[label], label=label)
            ax.fill_between(steps, [c["low"] for c in cells], [c["high"] for c in cells],
                            color=colours[label], alpha=0.25, linewidth=0)
        ax.set(title=title, xlabel="environment steps", ylabel=ylabel)
        ax.xaxis.set_major_formatter(FuncFormatter(lambda s, _: _steps_label(int(s))))
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    save_figure(fig, out_png)


def _plot_bcut(sweeps, out_png):
    """Fig. 6: IQM return over b_cut (log axis), final and after 10 % of the steps, per env."""
    from matplotlib.figure import Figure

    envs = [e for e in REPORT_ENVS if any(g["env"] == e for g in sweeps)]
    fig = Figure(figsize=(4.5 * len(envs), 3.6), layout="constrained")
    for ax, env in zip(np.atleast_1d(fig.subplots(1, len(envs))), envs):
        for extractor in REPORT_AGENTS:
            members = [g for g in sweeps if g["env"] == env and g["extractor"] == extractor]
            for cells, style, when in (
                    ([g["final"]["return_mean"] for g in members], "o-", "final"),
                    ([g["early"] for g in members], "s--", "after 10 % of steps")):
                points = [(g["b_cut"], c) for g, c in zip(members, cells) if c is not None]
                if points:
                    b, y = [p for p, _ in points], [c["point"] for _, c in points]
                    err = [[c["point"] - c["low"] for _, c in points],
                           [c["high"] - c["point"] for _, c in points]]
                    ax.errorbar(b, y, yerr=err, fmt=style, capsize=3,
                                label=f"{REPORT_AGENTS[extractor]}, {when}")
        ax.set_xscale("log")
        ax.set(title=REPORT_ENVS[env], xlabel="b_cut", ylabel="evaluation return (IQM)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    save_figure(fig, out_png)


def activation_grid(phi, features_fn, extent, resolution=200, n_features=20):
    """Fig. 7: phi alone on a grid of one-object positions over extent (x_min, x_max, y_min, y_max)
    m, vehicle frame; features_fn maps (M, 2) positions (x, y) m to phi's input rows. Returns
    (index, magnitude) of the largest of phi's first n_features outputs, (resolution, resolution):
    [i, j] at x = linspace(x_min, x_max)[i], y likewise [j]."""
    x_min, x_max, y_min, y_max = extent
    gx, gy = np.meshgrid(np.linspace(x_min, x_max, resolution),
                         np.linspace(y_min, y_max, resolution), indexing="ij")
    features = np.asarray(features_fn(np.stack([gx.ravel(), gy.ravel()], axis=1)), np.float32)
    with torch.no_grad():
        magnitude, index = phi(torch.as_tensor(features))[:, :n_features].max(dim=1)
    return index.numpy().reshape(gx.shape), magnitude.numpy().astype(float).reshape(gx.shape)


def plot_activations(grids, extent, out_png):
    """Fig. 7: one panel per {label: (index, magnitude)} from activation_grid, side by side, seen
    from above with x forward pointing up and y (left) pointing left; colour = feature index,
    brightness = magnitude relative to the panel's largest. Returns the Figure."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import BoundaryNorm
    from matplotlib.figure import Figure

    x_min, x_max, y_min, y_max = (float(v) for v in extent)
    n_colours = max(int(index.max()) + 1 for index, _ in grids.values())
    cmap = colormaps["tab20"] if n_colours <= 20 else colormaps["turbo"].resampled(n_colours)
    fig = Figure(figsize=(4.2 * len(grids) + 1.0, 4.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(grids)))
    arrow = 0.12 * min(x_max - x_min, y_max - y_min)  # m
    for ax, (label, (index, magnitude)) in zip(axes, grids.items()):
        peak = magnitude.max()
        brightness = np.clip(magnitude / peak, 0.0, 1.0) if peak > 0 else np.zeros_like(magnitude)
        # image columns run over y, rows over x; the y axis is then flipped so +y is left
        ax.imshow(cmap(index)[..., :3] * brightness[..., None], origin="lower",
                  extent=(y_min, y_max, x_min, x_max), aspect="equal", interpolation="nearest")
        ax.set_xlim(y_max, y_min)
        ax.set_ylim(x_min, x_max)
        for tip, colour in (((0.0, arrow), "red"), ((arrow, 0.0), "limegreen")):
            ax.annotate("", xy=tip, xytext=(0.0, 0.0),
                        arrowprops={"color": colour, "width": 2.0, "headwidth": 7.0})
        ax.set(title=label, xlabel="y [m] (left)", ylabel="x [m] (forward)")
    fig.colorbar(ScalarMappable(norm=BoundaryNorm(np.arange(n_colours + 1) - 0.5, n_colours),
                                cmap=cmap),
                 ax=list(axes), label="index of the strongest feature",
                 ticks=range(0, n_colours, max(1, n_colours // 10)))
    save_figure(fig, out_png)
    return fig


def activations_command(paths, out):
    """Fig. 7 for the actor's item encoder phi of each checkpoint (one object, one cone colour),
    written to `out` in the format its suffix names."""
    from matplotlib.backend_bases import FigureCanvasBase

    check_output_file("out", out,
                      tuple("." + s for s in FigureCanvasBase.get_supported_filetypes()))
    grids, extent = {}, None
    for path in paths:
        agent, cfg, env = load_agent(path)
        if not isinstance(agent.actor.extractor, DeepSets):
            raise ValueError(f"{path}: extractor {cfg.extractor!r} has no item encoder phi")
        (sx, sy), box = ENV_FACTS[cfg.env].scale, ENV_FACTS[cfg.env].box
        if extent not in (None, box):
            raise ValueError(f"{path}: agents of different envs cannot share one figure")
        extent = box

        def features(xy):  # a left-side cone (cone envs) or a vehicle at the ego's speed
            rows = np.zeros((len(xy), env.observation_space["objects"].shape[1] - 1), np.float32)
            rows[:, 0], rows[:, 1] = xy[:, 0] / sx, xy[:, 1] / sy
            if cfg.env != "highway":
                rows[:, 2] = 1.0
            return rows

        label = f"{REPORT_AGENTS[cfg.extractor]} (seed {cfg.seed})"
        if label in grids:  # another run of that agent: a panel of its own
            label += f" #{len(grids) + 1}"
        grids[label] = activation_grid(agent.actor.extractor.phi, features, extent)
    plot_activations(grids, extent, out)
    print(f"{out}: item-encoder activations of {', '.join(grids)}")


if __name__ == "__main__":
    # Loaded: main takes SIGINT and SIGTERM over while it runs. Outside it they are ignored, so
    # that none in the interpreter's shutdown (atexit callbacks, then the default handlers) changes
    # main's exit code.
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    main()
