"""The lffds test suite: python -m pytest -q test_lffds.py

Sections: the agent (LFF, Deep Sets, SAC, OU noise, replay buffer, training CLI), the baseline
extractors, the experiments report, and the three environments.
"""
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")

import csv
import json
import math
import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
import torch

import lffds

HERE = os.path.dirname(os.path.abspath(__file__))
torch.set_num_threads(1)  # the suite runs beside other work on 2 cores


def obs_space(n=100, s=2, f=4):
    return gymnasium.spaces.Dict({
        "state": gymnasium.spaces.Box(-np.inf, np.inf, (s,), np.float32),
        "objects": gymnasium.spaces.Box(-np.inf, np.inf, (n, 1 + f), np.float32)})


def random_obs(batch, n=100, s=2, f=4, n_present=None, seed=0):
    """A batch of observations with present rows first, empty rows zero."""
    g = torch.Generator().manual_seed(seed)
    objects = torch.zeros(batch, n, 1 + f)
    counts = (torch.randint(0, n + 1, (batch,), generator=g) if n_present is None
              else torch.full((batch,), n_present))
    for b, c in enumerate(counts.tolist()):
        objects[b, :c, 0] = 1.0
        objects[b, :c, 1:] = torch.rand(c, f, generator=g) * 2 - 1
    return {"state": torch.rand(batch, s, generator=g), "objects": objects}


# ---------------------------------------------------------------------------------------------
# LFF, eq. (4)-(5)
# ---------------------------------------------------------------------------------------------

def test_lff_output_is_sin_of_pi_affine():
    layer = lffds.LFF(4, 64, b_cut=30.0)
    x = torch.rand(10, 4) * 2 - 1
    w, b = layer.linear.weight.detach(), layer.linear.bias.detach()
    expected = torch.sin(math.pi * (x @ w.T + b))
    torch.testing.assert_close(layer(x), expected, rtol=0, atol=1e-5)


@pytest.mark.parametrize("b_cut,d", [(30.0, 4), (3.0, 4), (10.0, 16)])
def test_lff_init_statistics(b_cut, d):
    torch.manual_seed(0)
    layer = lffds.LFF(d, 20_000, b_cut)
    w, b = layer.linear.weight.detach(), layer.linear.bias.detach()
    # W ~ N(0, std = b_cut / d) (the original's reading of eq. (5)), b ~ U(-1, 1)
    assert abs(w.mean().item()) < 0.02 * b_cut / d
    assert w.std().item() == pytest.approx(b_cut / d, rel=0.02)
    assert b.min().item() >= -1 and b.max().item() <= 1
    assert b.mean().item() == pytest.approx(0.0, abs=0.03)
    assert b.var().item() == pytest.approx(1 / 3, rel=0.03)


# ---------------------------------------------------------------------------------------------
# Deep Sets, eq. (3)
# ---------------------------------------------------------------------------------------------

@pytest.fixture(params=["lffds", "ds"])
def deepsets(request):
    torch.manual_seed(0)
    return lffds.make_extractor(request.param, obs_space(), "parking")


def test_deepsets_permutation_invariant(deepsets):
    obs = random_obs(8, n_present=30)
    perm = torch.randperm(100)
    shuffled = {"state": obs["state"], "objects": obs["objects"][:, perm]}
    torch.testing.assert_close(deepsets(obs), deepsets(shuffled), rtol=1e-5, atol=1e-5)


def test_deepsets_ignores_empty_rows(deepsets):
    obs = random_obs(8, n=40)
    wider = {"state": obs["state"],
             "objects": torch.cat([obs["objects"], torch.zeros(8, 60, 5)], dim=1)}
    torch.testing.assert_close(deepsets(obs), deepsets(wider), rtol=1e-5, atol=1e-5)
    # an empty row with non-zero features (flag 0) is still ignored
    noisy = wider["objects"].clone()
    noisy[:, 40:, 1:] = torch.randn(8, 60, 4)
    torch.testing.assert_close(deepsets(obs), deepsets({"state": obs["state"], "objects": noisy}),
                               rtol=1e-5, atol=1e-5)


def test_deepsets_object_may_sit_in_any_slot(deepsets):
    obs = random_obs(1, n_present=0)
    a, b = obs["objects"].clone(), obs["objects"].clone()
    a[0, 0] = torch.tensor([1.0, 0.3, -0.2, 1.0, 0.0])
    b[0, 77] = a[0, 0]
    torch.testing.assert_close(deepsets({"state": obs["state"], "objects": a}),
                               deepsets({"state": obs["state"], "objects": b}))


def test_deepsets_is_sum_of_phi_over_present_objects(deepsets):
    obs = random_obs(3, n_present=5)
    phi_sum = deepsets.phi(obs["objects"][:, :5, 1:]).sum(1)
    expected = torch.cat([deepsets.rho(phi_sum), obs["state"]], -1)
    torch.testing.assert_close(deepsets(obs), expected, rtol=1e-5, atol=1e-5)


def test_deepsets_empty_set_is_finite(deepsets):
    obs = random_obs(4, n_present=0)
    z = deepsets(obs)
    assert z.shape == (4, deepsets.out_dim) and torch.isfinite(z).all()
    torch.testing.assert_close(z[:, -2:], obs["state"])  # parking: state passes through


@pytest.mark.parametrize("env_name", lffds.ENVS)
def test_lffds_and_ds_have_equal_parameter_counts(env_name):
    space = obs_space(s=4) if env_name != "parking" else obs_space()
    n = {k: lffds.count_parameters(lffds.make_extractor(k, space, env_name)) for k in ("lffds", "ds")}
    assert n["lffds"] == n["ds"]


def test_highway_deepsets_has_table_iii_sizes():
    ex = lffds.make_extractor("lffds", obs_space(n=50, s=4), "highway")
    widths = [m.out_features for m in ex.phi.modules() if isinstance(m, torch.nn.Linear)]
    assert widths == [128, 64, 256]
    assert [m.out_features for m in ex.rho if isinstance(m, torch.nn.Linear)] == [256, 256]
    assert ex.out_dim == 256 + 64  # static state through FC(64)


def test_make_extractor_rejects_unknown_names():
    with pytest.raises(ValueError, match="'transformer'.*lffds"):
        lffds.make_extractor("transformer", obs_space(), "parking")
    with pytest.raises(ValueError, match="'racetrack'"):
        lffds.make_extractor("lffds", obs_space(), "racetrack")
    with pytest.raises(ValueError, match="'carla'.*parking"):
        lffds.make_env("carla")


# ---------------------------------------------------------------------------------------------
# SAC
# ---------------------------------------------------------------------------------------------

def small_sac(env="parking", **kw):
    cfg = lffds.Config(env=env, **kw).resolved()
    torch.manual_seed(0)
    return lffds.SAC(cfg, obs_space(), action_dim=2), cfg


def random_batch(n=32, seed=0, terminated=None):
    obs, next_obs = random_obs(n, n_present=10, seed=seed), random_obs(n, n_present=10, seed=seed + 1)
    g = torch.Generator().manual_seed(seed)
    action = torch.rand(n, 2, generator=g) * 2 - 1
    reward = torch.randn(n, generator=g)
    if terminated is None:
        terminated = (torch.rand(n, generator=g) < 0.3).float()
    return obs, action, reward, next_obs, terminated


def test_critic_target_min_of_twins_minus_entropy_and_no_bootstrap_on_termination():
    sac, cfg = small_sac()
    obs, action, reward, next_obs, terminated = random_batch()
    alpha = torch.tensor(0.37)
    torch.manual_seed(5)
    target = sac.critic_target_value(reward, next_obs, terminated, alpha)
    torch.manual_seed(5)  # the same a' ~ pi(. | s')
    with torch.no_grad():
        a2, logp2 = sac.actor(next_obs)
        q = sac.critic_target(next_obs, a2)
    assert (q[0] != q[1]).all()
    soft_v = torch.minimum(q[0], q[1]) - alpha * logp2
    expected = reward + cfg.gamma * (1 - terminated) * soft_v
    torch.testing.assert_close(target, expected)
    done = terminated.bool()
    torch.testing.assert_close(target[done], reward[done])           # termination: no bootstrap
    assert not torch.allclose(target[~done], reward[~done])           # truncation still bootstraps


def test_soft_update_is_polyak_average():
    sac, _ = small_sac()
    with torch.no_grad():
        for p in sac.critic.parameters():
            p.add_(torch.randn_like(p))
    before = [p.clone() for p in sac.critic_target.parameters()]
    lffds.soft_update(sac.critic_target, sac.critic, 0.1)
    for old, new, src in zip(before, sac.critic_target.parameters(), sac.critic.parameters()):
        torch.testing.assert_close(new, 0.9 * old + 0.1 * src)


def test_update_on_a_fixed_batch_lowers_critic_loss():
    sac, _ = small_sac()
    batch = random_batch(64)
    losses = [sac.update(batch)["critic_loss"].item() for _ in range(40)]
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5])


def test_update_touches_each_network_with_its_own_loss():
    sac, _ = small_sac()
    before = {k: v.clone() for k, v in sac.state_dict().items()}
    sac.update(random_batch())
    after = sac.state_dict()
    changed = lambda prefix: any(not torch.equal(before[k], after[k]) for k in after if k.startswith(prefix))
    assert changed("actor.") and changed("critic.q") and changed("critic.extractor.")
    assert changed("critic_target.") and changed("log_alpha")
    # the critic's parameters never see the actor loss: the graph of q_new excludes them
    assert all(p.requires_grad for p in sac.critic.parameters())


def test_squashed_gaussian_log_prob_matches_change_of_variables():
    torch.manual_seed(0)
    actor = lffds.Actor(lffds.make_extractor("ds", obs_space(), "parking"), 2, (32,))
    obs = random_obs(4000, n_present=0)
    obs["state"][:] = obs["state"][:1]  # one state: one Gaussian, many samples
    with torch.no_grad():
        a, logp = actor(obs)
        h = actor.trunk(actor.extractor(obs))
        mean, log_std = actor.mean(h)[0], actor.log_std(h).clamp(-20, 2)[0]
    u = torch.atanh(a.double().clamp(-1 + 1e-12, 1 - 1e-12))
    base = torch.distributions.Normal(mean.double(), log_std.exp().double())
    expected = base.log_prob(u).sum(-1) - torch.log1p(-a.double() ** 2).sum(-1)
    ok = a.abs().max(-1).values < 0.999  # atanh is ill-conditioned at the edges
    torch.testing.assert_close(logp.double()[ok], expected[ok], rtol=1e-3, atol=1e-3)
    assert a.abs().max() <= 1


def test_ou_noise_stationary_variance():
    rng = np.random.default_rng(0)
    sigma, theta, dt = 0.2, 0.15, 0.1
    noise = lffds.OUNoise(200, rng, 0.0, sigma, theta, dt)
    for _ in range(2000):  # burn-in: relaxation time 1 / (theta dt) = 67 steps
        noise()
    samples = np.array([noise().copy() for _ in range(3000)])
    assert samples.mean() == pytest.approx(0.0, abs=0.02)
    assert samples.var() == pytest.approx(sigma**2 / (2 * theta), rel=0.03)
    noise.reset()
    assert np.all(noise.x == 0.0)


# ---------------------------------------------------------------------------------------------
# Replay buffer
# ---------------------------------------------------------------------------------------------

def test_replay_buffer_returns_what_the_env_returned_across_wrap_and_episode_ends():
    env = lffds.make_env("parking", max_time=2.0)  # 20-step episodes: many episode ends
    buf = lffds.ReplayBuffer(60, env.observation_space, 2, seed=0)
    rng = np.random.default_rng(0)
    recorded = []
    obs, _ = env.reset(seed=0)
    for _ in range(500):  # the 63-slot ring wraps about eight times
        action = rng.uniform(-1, 1, 2).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buf.add(obs, action, reward, terminated, next_obs, terminated or truncated)
        recorded.append((obs, action, reward, next_obs, terminated))
        obs = env.reset()[0] if terminated or truncated else next_obs
    valid = np.flatnonzero(buf.valid)
    by_action = {r[1].tobytes(): r for r in recorded}
    got = buf.get(valid)
    found = []
    for j in range(len(valid)):
        rec = by_action[got[1][j].tobytes()]
        found.append(next(i for i, r in enumerate(recorded) if r is rec))
        for k in ("state", "objects"):
            np.testing.assert_array_equal(got[0][k][j], rec[0][k])
            np.testing.assert_array_equal(got[3][k][j], rec[3][k])
        assert got[2][j] == np.float32(rec[2]) and got[4][j] == float(rec[4])
    # it holds exactly the most recent transitions
    assert sorted(found) == list(range(len(recorded) - len(valid), len(recorded)))
    assert len(valid) >= 55
    batch = buf.sample(16, "cpu")
    assert batch[0]["objects"].shape == (16, 100, 5) and batch[1].shape == (16, 2)


def test_replay_buffer_fits_one_million_parking_transitions_in_2_1_gb():
    env = lffds.make_env("parking")
    buf = lffds.ReplayBuffer(1_000_000, env.observation_space, 2)  # pages are never touched
    assert buf.nbytes <= 2.1e9


# ---------------------------------------------------------------------------------------------
# Training CLI end to end
# ---------------------------------------------------------------------------------------------

def run_cli(*args, check=True):
    proc = subprocess.run([sys.executable, os.path.join(HERE, "lffds.py"), *args],
                          capture_output=True, text=True, cwd=HERE, timeout=300)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


TINY = ["--env", "parking", "--eval-every", "150", "--eval-episodes", "3", "--batch-size", "32",
        "--learning-starts", "50", "--buffer-size", "2000", "--threads", "1", "--device", "cpu"]


def test_train_resume_eval_end_to_end(tmp_path):
    out = str(tmp_path / "run")
    run_cli(*TINY, "--steps", "300", "--out", out)
    evals = read_csv(os.path.join(out, "evals.csv"))
    assert [int(r["step"]) for r in evals] == [150, 300]
    assert all(len(r["returns"].split()) == 3 for r in evals)
    assert all(r["dx"] != "" and 0 <= float(r["r_pose"]) <= 1 for r in evals)
    assert read_csv(os.path.join(out, "train.csv"))
    config = json.load(open(os.path.join(out, "config.json")))
    assert config["env"] == "parking" and config["b_cut"] == 30.0 and config["ou"] is False
    state = torch.load(os.path.join(out, "checkpoint.pt"), weights_only=True)
    assert state["step"] == 300 and "optimizers" in state and "rng" in state

    run_cli(*TINY, "--steps", "450", "--out", out, "--resume")
    assert [int(r["step"]) for r in read_csv(os.path.join(out, "evals.csv"))] == [150, 300, 450]
    assert torch.load(os.path.join(out, "checkpoint.pt"), weights_only=True)["step"] == 450

    proc = run_cli("--eval", os.path.join(out, "agent.pt"), "--eval-episodes", "2")
    assert "2 episodes" in proc.stdout and "return" in proc.stdout

    # another extractor (or env) cannot resume this run
    proc = run_cli(*TINY, "--steps", "600", "--out", out, "--resume", "--extractor", "ds",
                   check=False)
    assert proc.returncode == 2 and "extractor: checkpoint 'lffds', now 'ds'" in proc.stderr
    # a fresh run does not overwrite it
    proc = run_cli(*TINY, "--steps", "600", "--out", out, check=False)
    assert proc.returncode == 2 and "--resume" in proc.stderr


def test_seeded_runs_are_reproducible(tmp_path):
    rows = []
    for name in ("a", "b"):
        out = str(tmp_path / name)
        run_cli(*TINY, "--steps", "200", "--eval-every", "200", "--out", out, "--seed", "3")
        rows.append(open(os.path.join(out, "evals.csv")).read())
    assert rows[0] == rows[1]


def test_cli_rejects_bad_values_by_name():
    for args, words in ((["--steps", "0"], "steps=0"), (["--gamma", "1.5"], "gamma=1.5"),
                        (["--extractor", "gnn"], "invalid choice: 'gnn'"),
                        (["--b-cut", "nan"], "b_cut=nan"), (["--env-kw", "x_max"], "KEY=VALUE")):
        proc = run_cli(*args, check=False)
        assert proc.returncode == 2 and words in proc.stderr, proc.stderr


def test_help_lists_every_config_option_with_its_default():
    text = run_cli("--help").stdout
    for f in lffds.dataclasses.fields(lffds.Config):
        assert "--" + f.name.replace("_", "-") in text
    assert "(default: 0.95)" in text and "(default: 256)" in text


def test_loading_refuses_foreign_files(tmp_path):
    path = str(tmp_path / "x.pt")
    torch.save({"weights": torch.zeros(2)}, path)
    with pytest.raises(ValueError, match="not an lffds checkpoint"):
        lffds.load_checkpoint(path)
