"""Writes tests/data/sb3_sac_<extractor>.npz: what Stable-Baselines3's own SAC.train() does from
our initial weights.

The paper's tables were produced by SB3's SAC (1.7; its train() is, line for line, that of SB3
2.x), so ours must update as SB3's does, number for number. This script hosts our extractor as
SB3's features extractor, copies our initial weights into SB3's actor, critic and target critic,
and runs SB3's `SAC.train(gradient_steps=1)` on batches of real Parking transitions, with the same
torch seed before each update as the test gives ours (test_lffds.py, "SAC as Stable-Baselines3's").
SB3 is not a dependency of lffds; to remake the data:

    pip install stable-baselines3          # by hand; never in requirements.txt
    python tests/make_sb3_reference.py     # from the repository root, ~1 min

The file holds the transitions, the batches' indices and seeds, the SHA-256 of our initial weights
(the test makes them again from the seed and checks it), and SB3's losses, entropy coefficient and
parameters after the first and after the last of UPDATES updates, and how far SB3 moves from itself
over UPDATES updates when only the noise differs.
"""
import hashlib
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import lffds  # noqa: E402

CASES = ("lffds", "ds", "flat")
# Config's defaults otherwise: Parking's networks, lr, gamma, tau, batch size
ENV, SEED = "parking", 0
POOL, UPDATES = 512, 20  # transitions of random driving; updates, each on a batch drawn from them
UPDATE_SEEDS = 1000 + np.arange(UPDATES)  # torch seed before update k, for ours and SB3's alike
# SB3 again with other noise: the distance "SB3 from itself"
OTHER_NOISE_SEEDS = 5000 + np.arange(UPDATES)


def data_path(extractor):
    return ROOT / "tests" / "data" / f"sb3_sac_{extractor}.npz"


def config(extractor):
    return lffds.Config(env=ENV, extractor=extractor, seed=SEED).resolved()


def initial_sac(extractor):
    """Our SAC as a run of this config starts it (Trainer: torch.manual_seed(seed), then
    make_sac)."""
    cfg = config(extractor)
    env = lffds.make_env(cfg.env)
    torch.manual_seed(cfg.seed)
    return lffds.make_sac(cfg, env.observation_space, env.action_space.shape[0]), env


def weights_sha256(sac):
    digest = hashlib.sha256()
    for name, tensor in sac.state_dict().items():
        digest.update(name.encode() + tensor.detach().numpy().tobytes())
    return digest.hexdigest()


def trained_parameters(sac):
    """The trained parameters, actor then critic, in SB3's order (the same as ours): the file's
    `params_*` order."""
    return [p.detach().clone() for p in (*sac.actor.parameters(), *sac.critic.parameters())]


def transitions(n, seed=SEED):
    """n transitions of uniform random driving on Parking, as numpy arrays (episodes restart on
    their end)."""
    env, rng = lffds.make_env(ENV), np.random.default_rng(seed)
    keys = ("objects", "state")
    arrays = {k: [] for k in ("obs.objects", "obs.state", "action", "reward", "next.objects",
                              "next.state", "terminated")}
    obs, _ = env.reset(seed=seed)
    for _ in range(n):
        action = rng.uniform(-1.0, 1.0, 2).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for k in keys:
            arrays["obs." + k].append(obs[k])
            arrays["next." + k].append(next_obs[k])
        arrays["action"].append(action)
        arrays["reward"].append(reward)
        arrays["terminated"].append(float(terminated))
        obs = env.reset()[0] if terminated or truncated else next_obs
    return {k: np.asarray(v, np.float32) for k, v in arrays.items()}


def batch(data, k):
    """Update k's batch as ReplayBuffer.sample makes it: (obs, action, reward, next_obs,
    terminated) tensors."""
    idx = data["batches"][k]
    obs = {k: data["obs." + k][idx] for k in ("objects", "state")}
    next_obs = {k: data["next." + k][idx] for k in ("objects", "state")}
    return tuple(lffds.to_torch(x, "cpu")
                 for x in (obs, data["action"][idx], data["reward"][idx], next_obs,
                           data["terminated"][idx]))


def sb3_model(sac, env, extractor):
    """SB3's SAC with our extractor as its features extractor and our SAC's weights, fused Adam."""
    from stable_baselines3 import SAC as SB3SAC
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class Hosted(BaseFeaturesExtractor):
        def __init__(self, observation_space, name):
            net = lffds.make_extractor(name, observation_space, ENV)
            super().__init__(observation_space, net.features_dim)
            self.net = net

        def forward(self, obs):
            return self.net(obs)

    cfg = config(extractor)
    model = SB3SAC("MultiInputPolicy", env, learning_rate=cfg.lr, buffer_size=1, learning_starts=0,
                   batch_size=cfg.batch_size, tau=cfg.tau, gamma=cfg.gamma,
                   ent_coef=f"auto_{cfg.init_alpha}", target_entropy="auto", device="cpu",
                   policy_kwargs=dict(features_extractor_class=Hosted,
                                      features_extractor_kwargs=dict(name=extractor),
                                      net_arch=list(cfg.hidden), share_features_extractor=False,
                                      optimizer_kwargs=dict(fused=True)))
    model.set_logger(configure(None, []))
    with torch.no_grad():
        for ours, theirs in ((sac.actor, model.actor), (sac.critic, model.critic),
                             (sac.critic, model.critic_target)):
            pairs = list(zip(ours.parameters(), theirs.parameters(), strict=True))
            for a, b in pairs:
                assert a.shape == b.shape, (a.shape, b.shape)
                b.copy_(a)
        model.log_ent_coef.copy_(sac.log_alpha.detach().reshape(1))
    return model


def sb3_updates(model, data, seeds):
    """SB3's SAC.train(gradient_steps=1) on each batch; the losses of each update."""
    from stable_baselines3.common.type_aliases import DictReplayBufferSamples

    losses = []
    for k, seed in enumerate(seeds):
        obs, action, reward, next_obs, terminated = batch(data, k)
        samples = DictReplayBufferSamples(observations=obs, actions=action,
                                          next_observations=next_obs, dones=terminated[:, None],
                                          rewards=reward[:, None])
        model.replay_buffer.sample = lambda *args, **kwargs: samples
        torch.manual_seed(int(seed))
        model.train(gradient_steps=1, batch_size=len(action))
        log = model.logger.name_to_value
        losses.append([log["train/critic_loss"], log["train/actor_loss"], log["train/ent_coef"]])
    return np.array(losses)


def parameters_of(model):
    return [p.detach().clone() for p in (*model.actor.parameters(), *model.critic.parameters())]


def distance(a, b):
    return float(torch.sqrt(sum(((x.double() - y.double()) ** 2).sum() for x, y in zip(a, b))))


def main():
    torch.set_num_threads(1)  # the test runs with one thread too: the same summation order
    pool = transitions(POOL)
    pool["batches"] = np.random.default_rng(SEED).integers(0, POOL,
                                                           size=(UPDATES, lffds.Config.batch_size))
    for extractor in CASES:
        sac, env = initial_sac(extractor)
        model = sb3_model(sac, env, extractor)
        first = sb3_updates(model, pool, UPDATE_SEEDS[:1])
        after_first = parameters_of(model)
        rest = sb3_updates(model, {**pool, "batches": pool["batches"][1:]}, UPDATE_SEEDS[1:])
        after_last = parameters_of(model)
        other = sb3_model(initial_sac(extractor)[0], env, extractor)
        sb3_updates(other, pool, OTHER_NOISE_SEEDS)
        spread = distance(after_last, parameters_of(other))
        out = {**pool, "update_seeds": UPDATE_SEEDS,
               "initial_sha256": np.array(weights_sha256(sac)),
               "losses": np.concatenate([first, rest]), "sb3_vs_sb3_other_noise": np.array(spread),
               "sb3_version": np.array(__import__("stable_baselines3").__version__),
               "torch_version": np.array(torch.__version__)}
        for tag, params in (("first", after_first), ("last", after_last)):
            for i, p in enumerate(params):
                out[f"params_{tag}_{i}"] = p.numpy()
        np.savez_compressed(data_path(extractor), **out)
        path = data_path(extractor)
        print(f"{path.relative_to(ROOT)}: {path.stat().st_size / 1e6:.1f} MB, "
              f"SB3 from itself under other noise after {UPDATES} updates: {spread:.4g}")


if __name__ == "__main__":
    main()
