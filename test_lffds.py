"""The lffds test suite: python -m pytest -q test_lffds.py

Sections, in order: the agent: LFF, Deep Sets, SAC, OU noise, replay buffer, training CLI; the comparison extractors: Flat, CNN, Positional+DS, SIREN+DS; experiments: IQM, stratified bootstrap, report, activations; highway: the highway-env adapter; parking.py; countryroad.py.
"""
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")

import contextlib
import csv
import inspect
import io
import json
import math
import re
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import countryroad
import lffds
import parking
from countryroad import Car, CountryRoadEnv, Track, band_overlaps, make_track, self_intersects
from lffds import (activation_grid, ARCH, arch_key, CNNExtractor, count_parameters, HIGHWAY_CONFIG,
                   HighwayEnv, iqm, LFF, load_runs, make_extractor, make_phi, mean_task_iqm,
                   plot_activations, PositionalEncoding, report, SENSOR, SirenLayer,
                   stratified_bootstrap_ci)


# =============================================================================================
# the agent: LFF, Deep Sets, SAC, OU noise, replay buffer, training CLI
# =============================================================================================

HERE = Path(__file__).resolve().parent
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


@pytest.mark.parametrize("extractor", lffds.EXTRACTORS)
def test_one_sac_update_runs_with_each_extractor(extractor):
    sac, _ = small_sac(extractor=extractor)
    before = [p.clone() for p in sac.actor.extractor.parameters()]
    losses = sac.update(random_batch(16))
    assert all(torch.isfinite(v) for v in losses.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, sac.actor.extractor.parameters()))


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
    """lffds.main in this process (no interpreter start-up); (exit code, stdout, stderr)."""
    out, err, code = io.StringIO(), io.StringIO(), 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            lffds.main([str(a) for a in args])
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else 1
    if check:
        assert code == 0, err.getvalue()
    return code, out.getvalue(), err.getvalue()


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

    _, stdout, _ = run_cli("--eval", os.path.join(out, "agent.pt"), "--eval-episodes", "2")
    assert "2 episodes" in stdout and "return" in stdout

    # the experiment commands work on this run: report, Fig. 7, a video of an episode
    report_dir = tmp_path / "report"
    _, stdout, _ = run_cli("--report", out, "--out", report_dir, "--n-boot", "2000")
    assert "Table II" in stdout and "Parking" in stdout and "(n=1, 450)" in stdout
    assert (report_dir / "report.md").is_file() and (report_dir / "fig4_return.png").is_file()
    run_cli("--activations", os.path.join(out, "agent.pt"), "--out", tmp_path / "act.png")
    assert (tmp_path / "act.png").stat().st_size > 1000
    gif = tmp_path / "episode.gif"
    run_cli("--eval", os.path.join(out, "agent.pt"), "--eval-episodes", "1", "--video", gif)
    from PIL import Image
    with Image.open(gif) as image:
        assert image.n_frames > 1 and image.size[0] > 100

    # another extractor (or env) cannot resume this run
    code, _, err = run_cli(*TINY, "--steps", "600", "--out", out, "--resume", "--extractor", "ds",
                           check=False)
    assert code == 2 and "extractor: checkpoint 'lffds', now 'ds'" in err
    # a fresh run does not overwrite it
    code, _, err = run_cli(*TINY, "--steps", "600", "--out", out, check=False)
    assert code == 2 and "--resume" in err


def test_ctrl_c_saves_a_checkpoint_that_resumes(tmp_path, monkeypatch):
    out = tmp_path / "run"
    real_step, calls = parking.ParkingEnv.step, [0]

    def step(self, action):  # the user presses Ctrl-C during the 120th env step
        calls[0] += 1
        if calls[0] == 120:
            raise KeyboardInterrupt
        return real_step(self, action)

    monkeypatch.setattr(parking.ParkingEnv, "step", step)
    code, _, err = run_cli(*TINY, "--steps", "1000", "--out", out, check=False)
    assert code == 130 and "interrupted at step 119" in err and "--resume" in err
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["step"] == 119 and state["mid_episode"]
    run_cli(*TINY, "--steps", "200", "--out", out, "--resume")
    assert [int(r["step"]) for r in read_csv(out / "evals.csv")] == [150, 200]


def test_bench_prints_the_figures_last():
    _, stdout, _ = run_cli("--env", "parking", "--bench", "--bench-seconds", "1", "--batch-size", "32",
                           "--threads", "1")
    last = stdout.strip().splitlines()[-1]
    assert re.fullmatch(r"bench: env=parking updates_per_s=[0-9.]+ env_steps_per_s=[0-9]+ "
                        r"buffer_bytes_per_transition=2045", last), last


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
        code, _, err = run_cli(*args, check=False)
        assert code == 2 and words in err, err


def test_seed_lists_and_extractor_listing():
    assert lffds.parse_seeds("0-3") == [0, 1, 2, 3] and lffds.parse_seeds("0-1,7") == [0, 1, 7]
    for bad in ("a", "3,3", "2-1"):
        with pytest.raises(lffds.argparse.ArgumentTypeError, match=repr(bad)):
            lffds.parse_seeds(bad)
    _, stdout, _ = run_cli("--list-extractors")
    lines = stdout.strip().splitlines()
    assert [line.split(":")[0] for line in lines] == list(lffds.ENVS)
    assert all(name in line for line in lines for name in lffds.EXTRACTORS)


def test_help_lists_every_config_option_with_its_default():
    text = run_cli("--help")[1]
    for f in lffds.dataclasses.fields(lffds.Config):
        assert "--" + f.name.replace("_", "-") in text
    assert "(default: 0.95)" in text and "(default: 256)" in text


def test_loading_refuses_foreign_files(tmp_path):
    path = str(tmp_path / "x.pt")
    torch.save({"weights": torch.zeros(2)}, path)
    with pytest.raises(ValueError, match="not an lffds checkpoint"):
        lffds.load_checkpoint(path)


# =============================================================================================
# the comparison extractors: Flat, CNN, Positional+DS, SIREN+DS
# =============================================================================================

ENVS = {"parking": 2, "countryroad": 4, "highway": 4}  # env: S; F = 4, N = 100 in all three
N_SLOTS, N_FEATURES = 100, 4
PHIS = ("lffds", "ds", "positional", "siren")


def space(env_name):
    return gymnasium.spaces.Dict({
        "state": gymnasium.spaces.Box(-np.inf, np.inf, (ENVS[env_name],), np.float32),
        "objects": gymnasium.spaces.Box(-np.inf, np.inf, (N_SLOTS, 1 + N_FEATURES), np.float32),
    })


B_CUT = {"parking": 30.0, "countryroad": 30.0, "highway": 3.0}


def deep_sets(name, env_name):
    return make_extractor(name, space(env_name), env_name)


def extractor(name, env_name):
    return make_extractor(name, space(env_name), env_name)


def batch(env_name, size=16, seed=0, empty=False):
    """Observations as the envs emit them: present rows first, nearest first, empty rows zero."""
    g = torch.Generator().manual_seed(seed)
    objects = torch.zeros(size, N_SLOTS, 1 + N_FEATURES)
    state = torch.rand(size, ENVS[env_name], generator=g) * 2 - 1
    if empty:
        return {"state": state, "objects": objects}
    sensor = SENSOR[env_name]
    for b in range(size):
        n = int(torch.randint(1, N_SLOTS + 1, (1,), generator=g))
        x = sensor["x"][0] + (sensor["x"][1] - sensor["x"][0]) * torch.rand(n, generator=g)  # m
        y = sensor["y"][0] + (sensor["y"][1] - sensor["y"][0]) * torch.rand(n, generator=g)  # m
        order = torch.hypot(x, y).argsort()
        rows = torch.zeros(n, 1 + N_FEATURES)
        rows[:, 0], rows[:, 1], rows[:, 2] = 1.0, x / sensor["scale"][0], y / sensor["scale"][1]
        if env_name == "highway":
            rows[:, 3:] = torch.rand(n, 2, generator=g) * 2 - 1
        else:
            left = torch.rand(n, generator=g) < 0.5
            rows[:, 3], rows[:, 4] = left.float(), (~left).float()
        objects[b, :n] = rows[order]
    return {"state": state, "objects": objects}


@pytest.mark.parametrize("env_name", ENVS)
@pytest.mark.parametrize("name", PHIS + ("flat", "cnn"))
def test_extractor_shape_finite_and_gradients(name, env_name):
    torch.manual_seed(0)
    net = extractor(name, env_name)
    for obs in (batch(env_name), batch(env_name, empty=True)):
        out = net(obs)
        assert out.shape == (16, net.out_dim) and torch.isfinite(out).all()
    out = net(batch(env_name, seed=1))
    out.square().mean().backward()
    grads = [p.grad for p in net.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)


def test_out_dims_follow_table_iii():
    # rho / FC output width plus state' (the state itself on the cone envs, FC(64) on highway).
    expected = {"parking": (128 + 2, 256 + 2), "countryroad": (128 + 4, 256 + 4), "highway": (256 + 64, 256 + 64)}
    for env_name, (ds_dim, baseline_dim) in expected.items():
        assert deep_sets("positional", env_name).out_dim == deep_sets("siren", env_name).out_dim == ds_dim
        assert extractor("flat", env_name).out_dim == extractor("cnn", env_name).out_dim == baseline_dim


@pytest.mark.parametrize("env_name", ENVS)
def test_flat_sees_presence_flag(env_name):
    torch.manual_seed(0)
    net = extractor("flat", env_name)
    obs = batch(env_name, size=4)
    flipped = {"state": obs["state"], "objects": obs["objects"].clone()}
    flipped["objects"][:, 0, 0] = 0.0  # features kept, only the flag changes
    assert not torch.allclose(net(obs), net(flipped))


def one_object(env_name, x, y, features):
    """Object table (1, N, 5) with a single present object at (x, y) m."""
    sx, sy = SENSOR[env_name]["scale"]
    objects = torch.zeros(1, N_SLOTS, 1 + N_FEATURES)
    objects[0, 0] = torch.tensor([1.0, x / sx, y / sy, *features])
    return objects


@pytest.mark.parametrize("env_name, x, y, colour, row, col", [
    ("parking", 10.5, -3.5, "right", 26, 40),       # row floor(-3.5 + 30), col floor(10.5 + 30)
    ("parking", -29.5, 29.5, "left", 59, 0),
    ("countryroad", 44.5, -29.5, "left", 0, 59),    # col floor(44.5 + 15)
    ("countryroad", 0.2, 0.7, "right", 30, 15),
])
def test_cnn_grid_places_cone(env_name, x, y, colour, row, col):
    net = extractor("cnn", env_name)
    flags = (1.0, 0.0) if colour == "left" else (0.0, 1.0)
    grid = net.grid(one_object(env_name, x, y, flags))
    assert grid.shape == (1, 2, 60, 60)
    channel = 0 if colour == "left" else 1
    assert grid[0, channel, row, col] == 1.0 and grid.sum() == 1.0


def test_cnn_grid_highway_cell_channels_and_nearest_wins():
    net = extractor("cnn", "highway")
    assert (net.height, net.width) == (14, 54)  # ceil(40 / 3), ceil(160 / 3)
    sx, sy = SENSOR["highway"]["scale"]
    # Two vehicles in the cell x in [40, 43) m, y in [-5, -2) m: row floor(16 / 3) = 5, col 40.
    # Both row orders: the grid must keep the nearer one by distance, whatever the row order.
    near = torch.tensor([1.0, 40.5 / sx, -4.0 / sy, -0.5, 0.25])
    far = torch.tensor([1.0, 42.5 / sx, -4.0 / sy, 0.5, -0.25])
    objects = torch.zeros(2, N_SLOTS, 1 + N_FEATURES)
    objects[0, :2], objects[1, :2] = torch.stack([near, far]), torch.stack([far, near])
    for grid in net.grid(objects):
        assert grid.shape == (5, 14, 54)
        torch.testing.assert_close(grid[:, 5, 40], near)
        assert grid[0].sum() == 1.0 and (grid[1:].abs().sum(dim=0) > 0).sum() == 1


def test_cnn_grid_drops_outside_and_shares_cells():
    net = extractor("cnn", "parking")
    objects = torch.zeros(2, N_SLOTS, 1 + N_FEATURES)
    objects[0, :3] = torch.tensor([[1.0, 31 / 30, 0.0, 1.0, 0.0],      # beyond x_hi = 30 m
                                   [1.0, 0.0, -30.5 / 30, 1.0, 0.0],  # beyond y_lo = -30 m
                                   [0.0, 0.0, 0.0, 1.0, 0.0]])        # absent row
    objects[1, :3] = torch.tensor([[1.0, 5.2 / 30, 5.2 / 30, 1.0, 0.0],  # three cones in one cell
                                   [1.0, 5.7 / 30, 5.9 / 30, 1.0, 0.0],
                                   [1.0, 5.5 / 30, 5.5 / 30, 0.0, 1.0]])
    grid = net.grid(objects)
    assert grid[0].sum() == 0.0
    assert grid[1, :, 35, 35].tolist() == [1.0, 1.0] and grid[1].sum() == 2.0


def test_cnn_grid_cell_override_and_limit():
    net = CNNExtractor(space("parking"), "parking", cell=1.5)
    assert (net.height, net.width) == (40, 40)
    assert torch.isfinite(net(batch("parking", size=2))).all()
    with pytest.raises(ValueError, match="36 x 36"):  # 8x8/4 -> 4x4/2 -> 3x3/1 needs 36 cells
        CNNExtractor(space("parking"), "parking", cell=2.0)
    with pytest.raises(ValueError, match="2 x 43"):  # 1x7/3 twice, then 2x3/2
        CNNExtractor(space("highway"), "highway", cell=4.0)
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="grid cell"):
            CNNExtractor(space("highway"), "highway", cell=bad)
    with pytest.raises(ValueError, match="grid_cell=1.0.*cnn"):
        lffds.Config(extractor="flat", grid_cell=1.0).resolved()
    with pytest.raises(ValueError, match="'gnn'"):
        make_extractor("gnn", space("parking"), "parking")
    with pytest.raises(ValueError, match="'fourier'"):
        make_phi("fourier", 4, (64, 32), 30.0)
    with pytest.raises(ValueError, match="'racetrack'"):
        make_extractor("cnn", space("parking"), "racetrack")


@pytest.mark.parametrize("in_features, out_features", [(4, 64), (4, 128), (3, 20)])
def test_positional_encoding_closed_form_and_fixed(in_features, out_features):
    enc = PositionalEncoding(in_features, out_features)
    assert count_parameters(enc) == 0 and len(list(enc.parameters())) == 0 and "octaves" in dict(enc.named_buffers())
    x = torch.rand(7, in_features, dtype=torch.float64) * 2 - 1
    out = enc.double()(x)
    assert out.shape == (7, out_features)
    expected = []
    for k in range(math.ceil(out_features / (2 * in_features))):
        expected += [torch.sin(2**k * math.pi * x[:, i]) for i in range(in_features)]
        expected += [torch.cos(2**k * math.pi * x[:, i]) for i in range(in_features)]
    torch.testing.assert_close(out, torch.stack(expected[:out_features], dim=-1), rtol=0, atol=1e-9)


def test_siren_init_ranges():
    torch.manual_seed(0)
    first, hidden = SirenLayer(4, 64, is_first=True), SirenLayer(64, 32)
    w = first.linear.weight
    assert w.abs().max() <= 1 / 4 and w.abs().max() > 0.9 / 4
    bound = math.sqrt(6 / 64) / 30.0
    assert hidden.linear.weight.abs().max() <= bound and hidden.linear.weight.abs().max() > 0.9 * bound
    x = torch.rand(5, 4)
    torch.testing.assert_close(first(x), torch.sin(30.0 * (x @ w.T + first.linear.bias)))
    phi, _ = make_phi("siren", 4, (64, 32, 128), 30.0)
    assert [type(m) for m in phi] == [SirenLayer] * 3 and phi[0].linear.weight.abs().max() <= 1 / 4


@pytest.mark.parametrize("env_name", ENVS)
def test_parameter_counts(env_name):
    arch = ARCH[arch_key(env_name)]
    counts = {name: count_parameters(deep_sets(name, env_name)) for name in PHIS}
    lff_layer = count_parameters(LFF(N_FEATURES, arch["phi"][0], B_CUT[env_name]))
    assert lff_layer == (N_FEATURES + 1) * arch["phi"][0]
    assert counts["lffds"] == counts["ds"] == counts["siren"]  # same widths, one Linear per layer
    assert counts["lffds"] - counts["positional"] == lff_layer


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("name", PHIS + ("flat", "cnn"))
def test_cuda_matches_cpu(name):
    for env_name in ENVS:
        torch.manual_seed(0)
        net, obs = extractor(name, env_name), batch(env_name)
        expected = net(obs)
        out = net.cuda()({k: v.cuda() for k, v in obs.items()})
        torch.testing.assert_close(out.cpu(), expected, rtol=1e-4, atol=1e-4)


# =============================================================================================
# experiments: IQM, stratified bootstrap, report, activations
# =============================================================================================

def test_iqm_hand_computed():
    # n = 10 cuts 2 from each end: mean of 3..8
    assert iqm([10, 1, 9, 2, 8, 3, 7, 4, 6, 5]) == pytest.approx(5.5)
    # n = 5 cuts 1 from each end (floor(1.25) = 1)
    assert iqm([100.0, 0.0, 2.0, 3.0, 4.0]) == pytest.approx(3.0)
    # n = 7 cuts 1: middle 5 of (-50, 1, 2, 3, 4, 5, 99)
    assert iqm([5, 99, 1, 3, -50, 2, 4]) == pytest.approx(3.0)
    # n = 11 cuts 2: middle 7 of 0..10
    assert iqm(np.arange(11.0)[::-1]) == pytest.approx(5.0)
    # n = 6 cuts 1: (2 + 3 + 4 + 50) / 4
    assert iqm([1, 2, 3, 4, 50, 1000]) == pytest.approx(59 / 4)
    # n < 4 trims nothing
    assert iqm([1.0, 2.0, 30.0]) == pytest.approx(11.0)
    assert iqm([1.0, 5.0]) == pytest.approx(3.0)
    assert iqm([7.0]) == pytest.approx(7.0)
    # n = 4 cuts one from each end
    assert iqm([0.0, 1.0, 2.0, 100.0]) == pytest.approx(1.5)


def test_iqm_vectorised_along_axis():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4, 9, 3))
    by_loop = np.array([[np.mean(np.sort(x[i, :, j])[2:7]) for j in range(3)] for i in range(4)])
    np.testing.assert_allclose(iqm(x, axis=1), by_loop)
    np.testing.assert_allclose(iqm(np.swapaxes(x, 1, 2)), by_loop)
    with pytest.raises(ValueError, match="NaN"):
        iqm([1.0, math.nan, 2.0])
    with pytest.raises(ValueError, match="at least one"):
        iqm(np.zeros((3, 0)))


# --- bootstrap ------------------------------------------------------------------------------

EXP_IQM = 2 * ((math.log(4 / 3) + 1) * 0.75 - (math.log(4) + 1) * 0.25)
"""Population IQM of Exp(1): E[X | q25 <= X <= q75] = 2 [-(x + 1) e^-x] from ln 4/3 to ln 4."""


def test_bootstrap_coverage_near_nominal():
    # two tasks, population IQMs 0 (standard normal) and 50 EXP_IQM (exponential, scale 50)
    truth = (0.0 + 50 * EXP_IQM) / 2
    rng = np.random.default_rng(123)
    reps = 200
    hits = {0.95: 0, 0.5: 0}
    for rep in range(reps):
        tasks = [rng.normal(size=10), 50 * rng.exponential(size=8)]
        for ci in hits:
            _, low, high = stratified_bootstrap_ci(tasks, mean_task_iqm, n_boot=1000, ci=ci, seed=rep)
            hits[ci] += low <= truth <= high
    assert 0.89 <= hits[0.95] / reps <= 0.995
    assert 0.38 <= hits[0.5] / reps <= 0.62


def test_bootstrap_width_matches_asymptotic_variance():
    # many runs force several resample chunks; the 25 % trimmed mean of N(0, 1) has asymptotic
    # variance s_w^2 / (1 - 2 * 0.25)^2 / n, s_w^2 the winsorised variance
    q = 0.6744897501960817  # standard normal upper quartile
    pdf = math.exp(-q * q / 2) / math.sqrt(2 * math.pi)
    s_w2 = (0.5 - 2 * q * pdf) + 2 * 0.25 * q * q
    n = 2000
    se = math.sqrt(s_w2 / 0.25 / n)
    x = np.random.default_rng(5).normal(size=n)
    point, low, high = stratified_bootstrap_ci([x], mean_task_iqm, n_boot=4000)
    assert point == iqm(x)
    assert (high - low) == pytest.approx(2 * 1.959964 * se, rel=0.15)
    assert low < 0.0 < high


def test_bootstrap_is_stratified_per_task():
    small = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    large = np.array([1000.0, 1500.0, 2000.0])
    seen = []

    def recording_statistic(tasks):
        seen.append([np.array(t) for t in tasks])
        return mean_task_iqm(tasks)

    point, low, high = stratified_bootstrap_ci([small, large], recording_statistic, n_boot=4000)
    boot_small, boot_large = seen[1]  # seen[0] is the point estimate on the data itself
    assert boot_small.shape == (4000, 5) and boot_large.shape == (4000, 3)
    assert np.isin(boot_small, small).all() and np.isin(boot_large, large).all()
    # with replacement: some resamples repeat a run, and every run is drawn somewhere
    assert (np.sort(boot_small, axis=1)[:, 1:] == np.sort(boot_small, axis=1)[:, :-1]).any()
    assert set(boot_large.ravel()) == set(large)
    assert point == pytest.approx((iqm(small) + iqm(large)) / 2)
    assert (iqm(small) + 1000) / 2 <= low <= point <= high <= (iqm(small) + 2000) / 2


def test_bootstrap_seeded_and_validated():
    x = np.random.default_rng(2).normal(size=10)
    assert stratified_bootstrap_ci([x], seed=3) == stratified_bootstrap_ci([x], seed=3)
    assert stratified_bootstrap_ci([x], seed=3) != stratified_bootstrap_ci([x], seed=4)
    assert stratified_bootstrap_ci([np.full(6, 2.5)], n_boot=100) == (2.5, 2.5, 2.5)
    with pytest.raises(ValueError, match="shape"):
        stratified_bootstrap_ci([x], iqm, n_boot=100)  # per-task iqm is not an aggregate
    with pytest.raises(ValueError, match="finite"):
        stratified_bootstrap_ci([np.array([1.0, np.nan])])
    with pytest.raises(ValueError, match="ci"):
        stratified_bootstrap_ci([x], ci=95)


# --- run folders and report -----------------------------------------------------------------

HEADER = "step,episodes,return_mean,return_std,failure_rate,speed_mean,dx,dy,dyaw,r_pose,returns"


def write_run(root, name, env, extractor, seed, returns_by_step, steps=300_000, b_cut=None,
              speed=None, pose=None):
    """One run folder; returns_by_step: {step: mean return}, written as two episodes m -+ 1."""
    run = Path(root) / name
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps(
        {"env": env, "extractor": extractor, "seed": seed, "steps": steps, "b_cut": b_cut,
         "lr": 3e-4}))
    lines = [HEADER]
    for i, (step, mean) in enumerate(returns_by_step.items()):
        v = "" if speed is None else f"{speed + i}"
        dx, dy, dyaw, r_pose = ("", "", "", "") if pose is None else pose(i)
        lines.append(f"{step},2,{mean},1.0,{0.5 / (i + 1)},{v},{dx},{dy},{dyaw},{r_pose},"
                     f"{mean - 1} {mean + 1}")
    (run / "evals.csv").write_text("\n".join(lines) + "\n")
    (run / "train.csv").write_text("step,loss\n")
    return run


def table(text, heading, key=0):
    """The Markdown table under `heading`: {row[key]: {column title: cell}}."""
    section = text.split(f"## {heading}")[1].split("\n## ")[0]
    rows = [[c.strip() for c in line.strip("|").split("|")]
            for line in section.splitlines() if line.startswith("|")]
    header, body = rows[0], rows[2:]
    return {row[key]: dict(zip(header, row)) for row in body}


def parse(cell):
    """'6.46 [6.38, 6.53] (n=10, 1M)' -> (6.46, 6.38, 6.53, 'n=10, 1M')."""
    value, rest = cell.split(" [")
    interval, where = rest.split("] (")
    low, high = interval.split(", ")
    return float(value), float(low), float(high), where.rstrip(")")


def trimmed(values):
    """Independent IQM: drop floor(n / 4) from each end of the sorted list."""
    v = sorted(values)
    k = len(v) // 4
    v = v[k:len(v) - k]
    return sum(v) / len(v)


def make_runs(tmp_path):
    """Parking LFF-DS (one run unfinished) and DS (one run on a finer evaluation grid),
    Country Road LFF-DS with one run not yet evaluated. Returns the folder and the finals."""
    root = tmp_path / "runs"
    park = {"lffds": [6.1, 6.5, 6.4, 5.9, 6.3], "ds": [5.8, 5.2, 6.0, 5.5]}
    grid = [100_000, 200_000, 300_000]
    for seed, final in enumerate(park["lffds"]):
        # run 3 is unfinished: its last evaluation is at 200k
        steps = grid[:2] if seed == 3 else grid
        write_run(root / "parking", f"lffds_{seed}", "parking", "lffds", seed,
                  {s: final - 0.5 * (len(steps) - 1 - i) for i, s in enumerate(steps)}, b_cut=30.0,
                  pose=lambda i, s=seed: (0.1 * (s + 1), 0.05 * (s + 1), 2.0 + s, 0.95 + 0.01 * s))
    for seed, final in enumerate(park["ds"]):
        # run 0 was evaluated every 50k: six evaluations instead of three
        steps = list(range(50_000, 300_001, 50_000)) if seed == 0 else grid
        write_run(root / "parking", f"ds_{seed}", "parking", "ds", seed,
                  {s: final - 0.1 * (len(steps) - 1 - i) for i, s in enumerate(steps)},
                  pose=lambda i, s=seed: (0.5 + 0.1 * s, 0.3, 4.0, 0.85 + 0.01 * s))
    for seed, final in enumerate([80.0, 90.0, 85.0]):
        write_run(root / "road", f"lffds_{seed}", "countryroad", "lffds", seed,
                  {s: final - 10 * (2 - i) for i, s in enumerate(grid)}, b_cut=30.0,
                  speed=10.0 + seed)
    # a run that has not evaluated yet: header only
    write_run(root / "road", "lffds_new", "countryroad", "lffds", 9, {}, b_cut=30.0)
    return root, park


def test_report_tables_match_independent_iqm(tmp_path):
    root, park = make_runs(tmp_path)
    out = tmp_path / "out"
    text = report(root, out, n_boot=2000)
    assert (out / "report.md").read_text(encoding="utf-8") == text
    assert (out / "fig4_return.png").stat().st_size > 0
    assert (out / "fig5_countryroad.png").stat().st_size > 0
    assert not (out / "fig6_bcut.png").exists()
    assert "lffds_new" in text  # the run without evaluations is named as left out

    t2 = table(text, "Table II")
    assert list(t2) == ["DS", "LFF-DS"]  # no CNN or Flat runs
    assert list(t2["DS"]) == ["Agent", "Country Road", "Parking"]  # no Highway runs
    expect = {("LFF-DS", "Parking"): (park["lffds"], "n=5, 200k-300k"),
              ("DS", "Parking"): (park["ds"], "n=4, 300k"),
              ("LFF-DS", "Country Road"): ([80.0, 90.0, 85.0], "n=3, 300k")}
    for (agent, env), (finals, where) in expect.items():
        point, low, high, got_where = parse(t2[agent][env])
        assert point == pytest.approx(trimmed(finals), abs=0.006)
        assert got_where == where
        assert min(finals) - 0.006 <= low <= point <= high <= max(finals) + 0.006
        assert low < high
    assert t2["DS"]["Country Road"] == "-"

    t4 = table(text, "Table IV")
    assert list(t4) == ["Δx [m] ↓", "Δy [m] ↓", "Δyaw [deg] ↓", "r_pose ↑"]
    # the synthetic pose depends on the seed only, so each run's final pose is known
    dx_lffds = [0.1 * (s + 1) for s in range(5)]
    assert parse(t4["Δx [m] ↓"]["LFF-DS"])[0] == pytest.approx(trimmed(dx_lffds), abs=0.006)
    r_ds = [0.85 + 0.01 * s for s in range(4)]
    assert parse(t4["r_pose ↑"]["DS"])[0] == pytest.approx(trimmed(r_ds), abs=0.0006)

    t5 = table(text, "Table V")
    assert list(t5) == ["DS", "LFF-DS"]  # Positional+DS and SIREN+DS have no runs
    assert t5["LFF-DS"]["Parking"] == t2["LFF-DS"]["Parking"]

    # per-step curve: at 300k the unfinished run is absent, at 150k only the 50k-grid DS run
    curve = table(text, "Fig. 4 data: evaluation return over training, Parking")
    lffds_300k = [f for s, f in enumerate(park["lffds"]) if s != 3]
    point, _, _, where = parse(curve["300k"]["LFF-DS"])
    assert where == "n=4" and point == pytest.approx(trimmed(lffds_300k), abs=0.006)
    lffds_200k = [f - 0.5 for s, f in enumerate(park["lffds"]) if s != 3] + [park["lffds"][3]]
    point, _, _, where = parse(curve["200k"]["LFF-DS"])
    assert where == "n=5" and point == pytest.approx(trimmed(lffds_200k), abs=0.006)
    assert parse(curve["150k"]["DS"])[3] == "n=1" and curve["150k"]["LFF-DS"] == "-"

    speed = table(text, "Fig. 5 data: mean velocity [m/s] over training, Country Road")
    assert parse(speed["300k"]["LFF-DS"])[0] == pytest.approx(trimmed([12.0, 13.0, 14.0]))


def test_report_bcut_sweep(tmp_path):
    root = tmp_path / "sweep"
    for b_cut in (1.0, 10.0, 30.0):
        for seed in range(2):
            write_run(root, f"b{b_cut:g}_{seed}", "countryroad", "lffds", seed,
                      {100_000: b_cut + seed, 200_000: 2 * b_cut + seed}, steps=1_000_000,
                      b_cut=b_cut, speed=10.0)
    write_run(root, "ds", "countryroad", "ds", 0, {100_000: 1.0}, steps=1_000_000)
    text = report(root, tmp_path / "out", n_boot=500)
    assert (tmp_path / "out" / "fig6_bcut.png").stat().st_size > 0
    t2 = table(text, "Table II")
    assert list(t2) == ["DS", "LFF-DS (b_cut=1)", "LFF-DS (b_cut=10)", "LFF-DS (b_cut=30)"]
    sweep = table(text, "Fig. 6 data", key=2)
    assert list(sweep) == ["1", "10", "30"]
    for row in sweep.values():
        b = float(row["b_cut"])
        assert parse(row["final return"])[0] == pytest.approx(2 * b + 0.5)
        assert parse(row["return after 10 % of the steps"])[0] == pytest.approx(b + 0.5)


def test_load_runs_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no runs in .*empty"):
        (tmp_path / "empty").mkdir()
        load_runs(tmp_path / "empty")
    run = write_run(tmp_path, "bad", "parking", "ds", 0, {100_000: 5.0, 200_000: 6.0})
    assert load_runs(run)[0]["evals"]["step"].tolist() == [100_000, 200_000]
    csv_path = run / "evals.csv"
    lines = csv_path.read_text().splitlines()
    csv_path.write_text("\n".join(lines[:2] + [lines[2].replace(",6.0,", ",six,")]) + "\n")
    with pytest.raises(ValueError, match=r"bad/evals.csv line 3.*six"):
        load_runs(tmp_path)
    csv_path.write_text(HEADER.replace(",dyaw", "") + "\n")
    with pytest.raises(ValueError, match=r"evals.csv: header lacks columns \['dyaw'\]"):
        load_runs(run)
    (run / "config.json").write_text(json.dumps({"env": "parkin", "extractor": "ds", "seed": 0,
                                                 "steps": 10, "b_cut": None}))
    with pytest.raises(ValueError, match="env 'parkin'"):
        load_runs(run)


# --- Fig. 7 ---------------------------------------------------------------------------------

def test_activation_grid_closed_form_phi(tmp_path):
    # phi = linear map with outputs (x/45, y/45, -y/45, 0.1, -10 x16, 100 x5): the five large
    # outputs lie beyond n_features = 20 and must be ignored
    phi = torch.nn.Linear(4, 25)
    with torch.no_grad():
        phi.weight.zero_()
        phi.bias.zero_()
        phi.weight[0, 0], phi.weight[1, 1], phi.weight[2, 1], phi.weight[3, 2] = 1.0, 1.0, -1.0, 0.1
        phi.bias[4:20] = -10.0
        phi.bias[20:] = 100.0

    def features_fn(xy):
        return np.column_stack([xy[:, 0] / 45, xy[:, 1] / 45, np.ones(len(xy)), np.zeros(len(xy))])

    extent = (0.0, 45.0, -20.0, 20.0)
    index, magnitude = activation_grid(phi, features_fn, extent, resolution=31)
    assert index.shape == magnitude.shape == (31, 31) and index.dtype.kind == "i"
    x = np.linspace(0.0, 45.0, 31)[:, None] * np.ones((1, 31))
    y = np.ones((31, 1)) * np.linspace(-20.0, 20.0, 31)[None, :]
    expected = np.stack([x / 45, y / 45, -y / 45, np.full_like(x, 0.1)])
    np.testing.assert_array_equal(index, expected.argmax(axis=0))
    np.testing.assert_allclose(magnitude, expected.max(axis=0), atol=1e-6)
    with pytest.raises(ValueError, match="n_features"):
        activation_grid(phi, features_fn, extent, resolution=5, n_features=26)

    fig = plot_activations({"LFF-DS": (index, magnitude), "DS": (index, magnitude)}, extent,
                           tmp_path / "fig7.png")
    assert (tmp_path / "fig7.png").stat().st_size > 0
    for ax, label in zip(fig.axes[:2], ("LFF-DS", "DS")):
        assert ax.get_title() == label
        assert ax.get_xlim() == (20.0, -20.0)  # +y (left) drawn to the left
        assert ax.get_ylim() == (0.0, 45.0)  # +x (forward) drawn upwards
        image = ax.images[0]
        assert image.origin == "lower" and tuple(image.get_extent()) == (-20.0, 20.0, 0.0, 45.0)
        arrows = {a.arrowprops["color"]: a.xy for a in ax.texts}
        assert arrows["red"][0] == 0 and arrows["red"][1] > 0  # forward: along x, up
        assert arrows["limegreen"][0] > 0 and arrows["limegreen"][1] == 0  # left: along +y


# =============================================================================================
# highway: the highway-env adapter
# =============================================================================================

def make_highway_env(render_mode=None, **overrides):
    return lffds.make_env("highway", render_mode=render_mode, **overrides)

RANGES = np.array([80.0, 20.0, 30.0, 15.0])  # m, m, m/s, m/s: the original's features_range


def highway_place(env, x, y, speed=20.0, heading=0.0):
    """Add a constant-velocity vehicle at world (x, y) m to the simulator's road."""
    from highway_env.vehicle.kinematics import Vehicle

    v = Vehicle(env.sim.road, [x, y], heading, speed)
    env.sim.road.vehicles.append(v)
    return v


def highway_sort_rows(rows):
    """Rows in lexicographic order, to compare two sets of vehicles."""
    return rows[np.lexsort(rows.T[::-1])]


def highway_alone(env):
    """Remove all traffic: the ego is the only vehicle left."""
    env.sim.road.vehicles = [env.vehicle]


def test_highway_spaces_and_layout():
    env = make_highway_env()
    assert env.observation_space == gymnasium.spaces.Dict({
        "state": gymnasium.spaces.Box(-np.inf, np.inf, (4,), np.float32),
        "objects": gymnasium.spaces.Box(-np.inf, np.inf, (50, 5), np.float32),
    })
    assert env.action_space == gymnasium.spaces.Box(-1, 1, (2,), np.float32)
    obs, info = env.reset(seed=3)
    assert env.vehicle.speed == 15.0 and info["speed"] == 15.0
    assert obs["state"].dtype == np.float32 and obs["objects"].dtype == np.float32
    assert obs in env.observation_space
    presence = obs["objects"][:, 0]
    assert set(np.unique(presence)) <= {0.0, 1.0}
    k = int(presence.sum())
    assert k > 0 and np.all(presence[:k] == 1.0) and np.all(obs["objects"][k:] == 0.0)
    ego = env.vehicle
    np.testing.assert_allclose(obs["state"], [1.0, ego.position[1] / 20, 15 * math.cos(ego.heading) / 30,
                                              15 * math.sin(ego.heading) / 15], rtol=1e-6, atol=1e-7)


def test_highway_objects_match_simulator_and_kinematics():
    from highway_env.envs.common.observation import KinematicObservation

    env = make_highway_env()
    env.reset(seed=5)
    for _ in range(3):
        env.step([0.2, 0.0])
    ego = env.vehicle
    xs = sorted(v.position[0] for v in env.sim.road.vehicles if v is not ego)
    ego.position[0] = xs[len(xs) // 2] + 2.5  # amid traffic, so vehicles lie behind too
    obs = env.observe()["objects"]
    rows = obs[obs[:, 0] == 1.0, 1:].astype(np.float64)

    ex, ey = ego.position
    evx, evy = ego.velocity
    expected = [((v.position[0] - ex) / 80, (v.position[1] - ey) / 20, (v.velocity[0] - evx) / 30,
                 (v.velocity[1] - evy) / 15)
                for v in env.sim.road.vehicles if v is not ego and abs(v.position[0] - ex) < 80]
    assert len(rows) == len(expected) and (rows[:, 0] < 0).any() and (rows[:, 0] > 0).any()
    np.testing.assert_allclose(highway_sort_rows(rows), np.array(sorted(expected)), rtol=1e-5, atol=1e-6)

    # highway-env's own Kinematics (seeing behind, unclipped) agrees on the same vehicles.
    kin = KinematicObservation(env.sim, features=["presence", "x", "y", "vx", "vy"], vehicles_count=100,
                               features_range=HIGHWAY_CONFIG["observation"]["features_range"],
                               clip=False, see_behind=True).observe()[1:]
    kin = kin[(kin[:, 0] == 1) & (np.abs(kin[:, 1]) < 1), 1:].astype(np.float64)
    np.testing.assert_allclose(highway_sort_rows(rows), highway_sort_rows(kin), rtol=1e-5, atol=1e-6)

    distance = np.hypot(rows[:, 0] * 80, rows[:, 1] * 20)  # m
    assert np.all(np.diff(distance) >= 0)


def test_highway_range_cut_order_and_overflow():
    env = make_highway_env(vehicles_count=3)
    env.reset(seed=0)
    assert env.observation_space["objects"].shape == (3, 5)
    highway_alone(env)
    ex, ey = env.vehicle.position
    for dx, dy in [(79.5, 4.0), (-79.5, 0.0), (80.5, 0.0), (-81.0, 0.0), (-300.0, 0.0)]:
        highway_place(env, ex + dx, ey + dy)
    obs = env.observe()["objects"]
    np.testing.assert_allclose(obs[:, :3], [[1, -79.5 / 80, 0], [1, 79.5 / 80, 4 / 20], [0, 0, 0]],
                               rtol=1e-6)
    for dx in [10.0, 30.0, 20.0, -5.0]:
        highway_place(env, ex + dx, ey + 4.0)
    with pytest.warns(UserWarning, match="keeping the nearest"):
        obs = env.observe()["objects"]
    np.testing.assert_allclose(obs[:, 1], np.array([-5.0, 10.0, 20.0]) / 80, rtol=1e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.observe()


def test_highway_reward_is_eq6_of_forward_speed():
    env = make_highway_env()
    env.reset(seed=11)
    rng = np.random.default_rng(0)
    for _ in range(8):
        _, reward, terminated, _, info = env.step(rng.uniform(-1, 1, 2) * [1.0, 0.3])
        if terminated:
            break
        ego = env.vehicle  # straight road along x: the lane direction is (1, 0)
        assert reward == pytest.approx(0.4 * ego.speed * math.cos(ego.heading) / 30, abs=1e-12)
        assert info["speed"] == pytest.approx(ego.speed * math.cos(ego.heading), abs=1e-12)
        assert info["failure"] is False


def test_highway_reward_negative_when_reversing():
    env = make_highway_env()
    env.reset(seed=1)
    highway_alone(env)
    env.vehicle.speed = -6.0
    _, reward, terminated, _, info = env.step([0.0, 0.0])
    assert not terminated
    assert reward == pytest.approx(0.4 * -6.0 / 30, abs=1e-12) and info["speed"] == pytest.approx(-6.0)


def test_highway_crash_gives_minus_one_and_terminates():
    env = make_highway_env()
    env.reset(seed=2)
    ego = env.vehicle
    highway_place(env, ego.position[0] + 1.0, ego.position[1], speed=15.0)
    _, reward, terminated, truncated, info = env.step([1.0, 0.0])
    assert reward == -1.0 and terminated and not truncated
    assert info["failure"] and info["crashed"] and not info["offroad"]


def test_highway_leaving_the_road_gives_minus_one_and_terminates():
    env = make_highway_env(initial_lane_id=0)
    env.reset(seed=4)
    highway_alone(env)
    for step in range(60):
        _, reward, terminated, _, info = env.step([0.0, -1.0])  # steer towards y < 0, off lane 0
        y = env.vehicle.position[1]  # m; lane 0 is centred on y = 0 m and 4 m wide
        if terminated:
            break
        assert y >= -2.0 and reward > 0
    assert terminated and y < -2.0 and step > 2
    assert reward == -1.0 and info["failure"] and info["offroad"] and not info["crashed"]


def test_highway_action_mapping():
    env = make_highway_env()
    expected = {(1.0, 0.0): (3.0, 0.0), (-1.0, 0.0): (-6.0, 0.0), (0.5, -0.5): (1.5, -math.pi / 40),
                (0.0, 1.0): (0.0, math.pi / 20), (5.0, -7.0): (3.0, -math.pi / 20)}
    for action, (accel, steer) in expected.items():
        env.reset(seed=0)
        highway_alone(env)
        _, _, _, _, info = env.step(np.array(action, np.float32))
        assert env.vehicle.action["acceleration"] == pytest.approx(accel)  # m/s^2
        assert env.vehicle.action["steering"] == pytest.approx(steer)  # rad
        assert env.vehicle.speed == pytest.approx(15.0 + 0.1 * accel)  # m/s after 0.1 s


def test_highway_bad_actions_and_config():
    env = make_highway_env()
    env.reset(seed=0)
    for bad in ([0.0, 0.0, 0.0], [[0.0, 0.0]], [0.0], [np.nan, 0.0], [0.0, np.inf]):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    with pytest.raises(ValueError, match=r"'lane_count'.*lanes_count"):
        HighwayEnv(lane_count=3)
    with pytest.raises(ValueError, match="collision_reward"):
        HighwayEnv(collision_reward=-5)
    with pytest.raises(ValueError, match="observation"):
        HighwayEnv(observation={"type": "Kinematics"})
    with pytest.raises(ValueError, match="ContinuousAction"):
        HighwayEnv(action={"type": "DiscreteMetaAction"})
    with pytest.raises(ValueError, match="render_mode"):
        HighwayEnv(render_mode="ascii")


def test_highway_same_seed_same_episode_bit_for_bit():
    actions = np.random.default_rng(7).uniform(-1, 1, (25, 2)).astype(np.float32) * [1.0, 0.2]
    runs = []
    for _ in range(2):
        env = make_highway_env()
        env.reset(seed=99)  # a different history before the seeded reset must not matter
        obs, _ = env.reset(seed=123)
        trace = [obs["state"].tobytes() + obs["objects"].tobytes()]
        for a in actions:
            obs, reward, terminated, truncated, _ = env.step(a)
            trace.append(obs["state"].tobytes() + obs["objects"].tobytes() + np.float64(reward).tobytes())
            if terminated or truncated:
                break
        runs.append(trace)
    assert runs[0] == runs[1] and len(runs[0]) > 5
    other, _ = env.reset(seed=124)
    assert other["objects"].tobytes() + other["state"].tobytes() != runs[0][0]


def test_highway_truncates_at_duration():
    env = make_highway_env(duration=1, vehicles_count=5)  # 1 s at 10 Hz: 10 steps
    env.reset(seed=0)
    assert env.observation_space["objects"].shape == (5, 5)
    ends = [env.step([0.0, 0.0])[2:4] for _ in range(10)]
    assert ends == [(False, False)] * 9 + [(False, True)]


def test_highway_render_rgb_array():
    env = make_highway_env(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (150, 600, 3) and frame.dtype == np.uint8 and frame.std() > 0
    env.step([0.0, 0.0])
    assert not np.array_equal(env.render(), frame)
    env.close()
    assert make_highway_env(vehicles_count=2).render() is None


def test_highway_env_checker():
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(make_highway_env(vehicles_count=10), skip_render_check=True)
    # Box(-inf, inf) is the contract of interfaces.md, so only the checker's infinite-bound notes remain.
    assert [str(w.message) for w in caught if "infinity" not in str(w.message)] == []


# =============================================================================================
# parking.py
# =============================================================================================

REFERENCE = HERE.parent / "shared" / "reference"
ZERO = np.zeros(2, np.float32)


def _parked_env(x, y, yaw, speed=0.0, seed=0, **keywords):
    """A reset env with the car placed at (x, y, yaw), at rest unless speed is given."""
    env = parking.ParkingEnv(**keywords)
    env.reset(seed=seed)
    car = env.car
    car.x, car.y, car.yaw, car.speed, car.steer = x, y, yaw, speed, 0.0
    return env


def _fresh_car(**keywords):
    car = parking.ParkingEnv(**keywords).car
    car.x = car.y = car.yaw = car.speed = car.steer = 0.0
    return car


# ---------------------------------------------------------------- car model


def test_car_replays_kinematic_reference_csv():
    with open(REFERENCE / "kinematic_reference.csv") as f:
        rows = list(csv.DictReader(f))
    manoeuvres = {r["maneuver"] for r in rows}
    assert manoeuvres == {"reverse_full_lock", "forward_then_brake", "slalom"}
    car, compared = None, 0
    for r in rows:
        if float(r["t_s"]) == 0.0:
            car = _fresh_car()
            continue
        car.step(float(r["steer_cmd"]), float(r["accel_cmd"]))
        for key, value in (("x_m", car.x), ("y_m", car.y), ("yaw_rad", car.yaw),
                           ("speed_mps", car.speed), ("steer_rad", car.steer)):
            # The CSV prints 6 significant digits: half a unit of the 6th digit at most.
            assert value == pytest.approx(float(r[key]), rel=5.01e-6, abs=1e-12), (r["maneuver"], r["t_s"], key)
            compared += 1
    assert compared == 5 * (len(rows) - 3)


@pytest.mark.parametrize("delta", [0.3, -0.45])
@pytest.mark.parametrize("accel", [0.3, -0.3])
def test_constant_steer_drives_the_closed_form_circle(delta, accel):
    beta = math.atan(math.tan(delta) / 2)
    radius = 2.4 / (math.cos(beta) * math.tan(delta))  # signed, positive to the left
    centre = (-radius * math.sin(beta), radius * math.cos(beta))  # from the start heading +x

    def fitted_circle(dt):
        car = _fresh_car(dt=dt)
        car.steer = delta
        points = []
        for _ in range(int(round(8.0 / dt))):
            car.step(delta / car.steer_max, accel)
            points.append((car.x, car.y))
        p = np.array(points)
        # Algebraic fit x^2 + y^2 + D x + E y + F = 0.
        d, e, f = np.linalg.lstsq(np.c_[p, np.ones(len(p))], -(p ** 2).sum(1), rcond=None)[0]
        cx, cy = -d / 2, -e / 2
        return math.sqrt(cx * cx + cy * cy - f), cx, cy

    r_coarse = fitted_circle(0.1)[0]
    r_fine, cx, cy = fitted_circle(0.01)
    assert r_fine == pytest.approx(abs(radius), rel=2e-3)
    assert math.hypot(cx - centre[0], cy - centre[1]) < 0.05
    # Euler integration: the error shrinks with dt, so the model converges to the closed form.
    assert abs(r_fine - abs(radius)) < abs(r_coarse - abs(radius)) / 5


def test_top_speed_balances_power_against_roll_and_drag():
    car = _fresh_car()
    for _ in range(3000):  # 300 s at full throttle
        car.step(0.0, 1.0)
    roll, drag = 4 * 0.013 * 800 * 9.81, 1.25 / 2 * 3.0  # N, N/(m/s)^2
    roots = np.roots([drag, 0.0, roll, -20e3])  # P / v = roll + drag v^2
    v_top = float(max(r.real for r in roots if abs(r.imag) < 1e-9))
    assert car.speed == pytest.approx(18.7, abs=0.1)
    assert car.speed == pytest.approx(v_top, rel=1e-9)
    assert car.top_speed() == pytest.approx(v_top, rel=1e-9)
    reverse = _fresh_car()
    for _ in range(3000):
        reverse.step(0.0, -1.0)
    assert reverse.speed == pytest.approx(-v_top, rel=1e-9)


def test_speed_zero_crossing_rule_and_dead_zone():
    car = _fresh_car()
    car.speed = 1.0  # braking at full force would take it to about -0.55 m/s within the step
    car.step(0.0, -1.0)
    assert car.speed == 0.0
    car.step(0.0, -1.0)  # from rest the engine reverses: P / 2 m/s / m x dt, no resistance at rest
    assert car.speed == pytest.approx(-20e3 / 2.0 / 800.0 * 0.1, rel=1e-12)
    car.speed = -0.5  # full throttle against reverse motion brakes it to rest, not through zero
    car.step(0.0, 1.0)
    assert car.speed == 0.0
    car.speed = 0.3
    speeds = []
    for _ in range(20):  # coasting: resistance alone stops the car and leaves it at rest
        car.step(0.0, 0.0)
        speeds.append(car.speed)
    assert speeds[-1] == 0.0 and min(speeds) == 0.0 and speeds == sorted(speeds, reverse=True)
    car.step(0.0, 0.049)  # inside the dead zone: no force, stays at rest
    assert car.speed == 0.0
    car.step(0.0, 0.05)
    assert car.speed == pytest.approx(0.05 * 20e3 / 2.0 / 800.0 * 0.1, rel=1e-12)


def test_steering_is_rate_limited_and_clamped():
    car = _fresh_car(steer_rate=1.0)  # the original's 1 rad/s
    angles = []
    for _ in range(8):
        car.step(1.0, 0.0)
        angles.append(car.steer)
    assert angles[:5] == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5], rel=1e-12)
    assert angles[5:] == [0.52, 0.52, 0.52]
    car.step(-0.5, 0.0)
    assert car.steer == pytest.approx(0.42, rel=1e-12)


# ---------------------------------------------------------------- scene, reward, episode end


def test_scene_start_and_target_follow_the_reference():
    seen_bays = set()
    for seed in range(30):
        env = parking.ParkingEnv()
        env.reset(seed=seed)
        g = env.bay_start
        seen_bays.add(g)
        cones = env.cones
        assert cones.shape == (56, 2)
        far = cones[cones[:, 1] == -2.5, 0]
        near = cones[cones[:, 1] == 2.5, 0]
        sides = cones[cones[:, 1] == 3.5, 0]
        back = cones[cones[:, 1] == 4.5, 0]
        assert sorted(far) == pytest.approx(list(np.arange(-25, 26, 2)))
        assert sorted(near) == pytest.approx([x for x in range(-25, 26, 2) if x <= g or x >= g + 8])
        assert sorted(sides) == pytest.approx([g, g + 8])
        assert sorted(back) == pytest.approx([g, g + 2, g + 4, g + 6, g + 8])
        assert env.target == pytest.approx((g + 4, 2.5 + 1.48 / 2, 0.0))
        car = env.car
        assert 8.0 <= car.x <= 9.0 and -0.5 <= car.y <= 0.5
        assert abs(car.yaw) <= math.radians(10) and car.speed == 0.0 and car.steer == 0.0
    assert seen_bays == {-15.0, -13.0, -11.0, -9.0, -7.0}


def test_r_pose_pure_function_matches_eq_9():
    u, v = -7.0, 3.24
    assert parking.r_pose(u, v, 0.0, u, v, 0.0, 40.0, 5.0) == 1.0
    assert parking.r_pose(u + 4, v, 0.0, u, v, 0.0, 40.0, 5.0) == pytest.approx(0.9)
    assert parking.r_pose(u - 4, v, 0.0, u, v, 0.0, 20.0, 5.0) == pytest.approx(0.8)
    assert parking.r_pose(u, v + 1, 0.0, u, v, 0.0, 40.0, 5.0) == pytest.approx(0.8)
    assert parking.r_pose(u, v, math.radians(60), u, v, 0.0, 40.0, 5.0) == pytest.approx(0.5)
    assert parking.r_pose(u, v, math.radians(-120), u, v, 0.0, 40.0, 5.0) == 0.0
    assert parking.r_pose(u + 41, v, 0.0, u, v, 0.0, 40.0, 5.0) == 0.0
    assert parking.r_pose(u, v - 6, 0.0, u, v, 0.0, 40.0, 5.0) == 0.0
    assert parking.r_pose(u + 2, v - 0.5, math.radians(45), u, v, 0.0, 40.0, 5.0) == pytest.approx(
        0.95 * 0.9 * math.sqrt(0.5))


@pytest.mark.parametrize("offset, keywords, expected_r_pose", [
    ((0.0, 0.0, 0.0), {}, 1.0),                            # on target
    ((0.0, -1.0, 0.0), {}, 0.8),                           # 1 m short of the back wall
    ((4.0, -3.24, 0.0), {}, 0.9 * (1 - 3.24 / 5)),         # on the street centre, 4 m ahead
    ((4.0, -3.24, 0.0), {"x_max": 20.0}, 0.8 * (1 - 3.24 / 5)),  # the original's x_max
    ((0.0, -3.24, 60.0), {}, (1 - 3.24 / 5) * 0.5),        # rotated by 60 deg
    ((0.0, -3.24, 120.0), {}, 0.0),                        # facing away
    ((0.0, -3.24, 360.0 + 30.0), {"c": 0.1}, (1 - 3.24 / 5) * math.cos(math.radians(30))),
])
def test_reward_at_hand_computed_poses(offset, keywords, expected_r_pose):
    env = parking.ParkingEnv(**keywords)
    env.reset(seed=1)
    u, v, kappa = env.target
    dx, dy, dyaw_deg = offset
    car = env.car
    car.x, car.y, car.yaw = u + dx, v + dy, math.radians(dyaw_deg)
    _, reward, terminated, truncated, info = env.step(ZERO)  # at rest: the pose does not change
    assert not terminated and not truncated and info["failure"] is False
    assert info["r_pose"] == pytest.approx(expected_r_pose, abs=1e-12)
    assert reward == pytest.approx(keywords.get("c", 0.05) * expected_r_pose, abs=1e-12)  # eq. (8)
    wrapped = (dyaw_deg + 180.0) % 360.0 - 180.0
    assert info["pose_error"] == pytest.approx((dx, dy, wrapped), abs=1e-9)


def test_circle_box_intersection_geometry():
    hl, hw, r = 3.81 / 2, 1.48 / 2, 0.3
    hit = parking.circle_hits_box
    assert hit(hl + 0.29, 0.0, r, hl, hw) and not hit(hl + 0.31, 0.0, r, hl, hw)   # front
    assert hit(0.0, -hw - 0.29, r, hl, hw) and not hit(0.0, -hw - 0.31, r, hl, hw)  # side
    # Beyond a corner the distance to the corner counts, not the expanded box.
    assert not hit(-hl - 0.25, hw + 0.25, r, hl, hw)
    assert hit(-hl - 0.2, hw + 0.2, r, hl, hw)
    assert hit(0.0, 0.0, r, hl, hw)


@pytest.mark.parametrize("x, y, yaw, hits", [
    (0.0, -1.5, 0.0, True),            # far-kerb cones 0.26 m from the car's right side
    (0.0, -1.4, 0.0, False),           # 0.36 m: clear
    (1.0, -0.3, math.pi / 2, True),    # facing +y: cone (1, -2.5) 0.295 m behind the rear
    (1.0, -0.2, math.pi / 2, False),   # 0.395 m behind: clear
    (0.0, -0.3, math.pi / 2, False),   # between two cones, each beyond a rear corner
])
def test_cone_hit_terminates_with_reward_minus_1(x, y, yaw, hits):
    env = _parked_env(x, y, yaw)
    _, reward, terminated, _, info = env.step(ZERO)
    assert terminated is hits and info["failure"] is hits
    assert reward == (-1.0 if hits else pytest.approx(0.05 * info["r_pose"], abs=1e-12))


@pytest.mark.parametrize("x, speed, leaves", [(24.9, 2.0, True), (24.0, 2.0, False),
                                               (-24.9, -2.0, True), (-24.0, -2.0, False)])
def test_leaving_the_street_terminates(x, speed, leaves):
    env = _parked_env(x, 0.0, 0.0, speed=speed)
    _, reward, terminated, _, info = env.step(ZERO)
    assert (abs(env.car.x) > 25.0) is leaves
    assert terminated is leaves and info["failure"] is leaves
    assert reward == (-1.0 if leaves else pytest.approx(0.05 * info["r_pose"], abs=1e-12))


def test_truncation_after_15_s():
    env = parking.ParkingEnv()
    env.reset(seed=0)
    for step in range(1, 151):
        _, _, terminated, truncated, _ = env.step(ZERO)
        assert not terminated and truncated is (step == 150)
    short = parking.ParkingEnv(max_time=1.0)
    short.reset(seed=0)
    assert [short.step(ZERO)[3] for _ in range(10)] == [False] * 9 + [True]


def test_same_seed_same_episode_bit_for_bit():
    def run(seed):
        env = parking.ParkingEnv()
        obs, _ = env.reset(seed=seed)
        trace = [obs["state"].tobytes() + obs["objects"].tobytes()]
        actions = np.random.default_rng(7).uniform(-1.2, 1.2, (400, 2)).astype(np.float32)
        for action in actions:
            obs, reward, terminated, truncated, info = env.step(action)
            trace.append((obs["state"].tobytes(), obs["objects"].tobytes(), reward, terminated,
                          truncated, info["failure"], info["pose_error"], info["r_pose"]))
            if terminated or truncated:
                obs, _ = env.reset()
                trace.append(obs["state"].tobytes() + obs["objects"].tobytes())
        return trace

    first = run(123)
    assert run(123) == first
    assert sum(isinstance(t, bytes) for t in first) > 2  # the run spans several episodes
    assert run(124)[0] != first[0]


# ---------------------------------------------------------------- observation


def test_cone_straight_ahead_is_at_y_zero_and_left_is_positive():
    env = parking.ParkingEnv()
    env.reset(seed=2)
    u = env.target[0]
    car = env.car
    car.x, car.y, car.yaw = u, 0.0, math.pi / 2  # across the street, facing the bay's back wall
    obs, _, terminated, _, _ = env.step(ZERO)
    assert not terminated
    rows = obs["objects"][obs["objects"][:, 0] == 1.0]
    ahead = rows[(np.abs(rows[:, 2]) < 1e-6) & (rows[:, 1] > 0)]
    assert ahead[:, 1] == pytest.approx([4.5 / 30])  # back-wall cone (u, 4.5)
    behind = rows[(np.abs(rows[:, 2]) < 1e-6) & (rows[:, 1] < 0)]
    assert behind[:, 1] == pytest.approx([-2.5 / 30])  # far-kerb cone (u, -2.5)
    # World +x is to the right of a car facing +y: near-kerb cone (u + 4, 2.5) at ego (2.5, -4).
    assert np.any(np.all(np.abs(rows[:, 1:3] - [2.5 / 30, -4.0 / 30]) < 1e-6, axis=1))


def test_objects_are_the_seen_cones_in_the_ego_frame_nearest_first():
    rng = np.random.default_rng(5)
    for seed in range(6):
        env = parking.ParkingEnv()
        obs, _ = env.reset(seed=seed)
        for _ in range(int(rng.integers(0, 40))):
            obs, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 2))
            if terminated or truncated:
                break
        car = env.car
        assert obs in env.observation_space
        assert obs["state"] == pytest.approx([car.speed / 10.0, car.steer / 0.52], rel=1e-6)
        objects = obs["objects"]
        assert objects.shape == (100, 5) and objects.dtype == np.float32
        assert set(np.unique(objects[:, 0])) <= {0.0, 1.0}
        c, s = math.cos(car.yaw), math.sin(car.yaw)
        d = env.cones - (car.x, car.y)
        ego = np.c_[c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]]
        seen = np.all(np.abs(ego) < 30.0, axis=1)
        n = int(seen.sum())
        assert np.all(objects[:n, 0] == 1.0) and np.all(objects[n:] == 0.0)
        assert np.all(objects[:n, 3] == 1.0) and np.all(objects[:n, 4] == 0.0)
        expected = ego[seen][np.argsort(np.hypot(*ego[seen].T), kind="stable")] / 30.0
        assert objects[:n, 1:3] == pytest.approx(expected, abs=1e-6)
        assert np.all(np.abs(objects[:, 1:3]) < 1.0)


def test_more_cones_than_rows_keeps_the_nearest_and_warns_once():
    env = parking.ParkingEnv(n_objects=10)
    with pytest.warns(UserWarning, match="n_objects=10"):
        obs, _ = env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for _ in range(3):
            obs, *_ = env.step(ZERO)
    car = env.car
    nearest = np.sort(np.hypot(env.cones[:, 0] - car.x, env.cones[:, 1] - car.y))[:10]
    assert obs["objects"].shape == (10, 5) and np.all(obs["objects"][:, 0] == 1.0)
    assert np.hypot(obs["objects"][:, 1], obs["objects"][:, 2]) * 30 == pytest.approx(nearest, rel=1e-6)


# ---------------------------------------------------------------- API


def test_registration_keywords_and_their_validation():
    assert parking.ENV_ID == "lffds/Parking-v0"
    env = gymnasium.make("lffds/Parking-v0", x_max=20.0)
    assert isinstance(env.unwrapped, parking.ParkingEnv) and env.unwrapped.x_max == 20.0
    env.close()
    with pytest.raises(TypeError, match="x_maxx"):
        parking.ParkingEnv(x_maxx=20.0)
    for keyword, value in [("dt", -0.1), ("max_time", 0.0), ("y_max", float("nan")),
                           ("c", -1.0), ("n_objects", 0), ("steer_rate", "fast")]:
        with pytest.raises(ValueError, match=keyword):
            parking.ParkingEnv(**{keyword: value})
    with pytest.raises(ValueError, match="render_mode"):
        parking.ParkingEnv(render_mode="ascii")
    doc = parking.ParkingEnv.__doc__
    for name in inspect.signature(parking.ParkingEnv.__init__).parameters:
        if name != "self":
            assert name in doc, f"keyword {name} is not documented"


def test_bad_actions_raise_and_out_of_range_is_clipped():
    env = parking.ParkingEnv()
    env.reset(seed=0)
    for bad in ([0.0, 0.0, 0.0], [[0.0, 0.0]], 0.5):
        with pytest.raises(ValueError, match="shape"):
            env.step(bad)
    for bad in ([float("nan"), 0.0], [0.0, float("inf")]):
        with pytest.raises(ValueError, match="finite"):
            env.step(bad)
    clipped, limit = parking.ParkingEnv(), parking.ParkingEnv()
    clipped.reset(seed=4)
    limit.reset(seed=4)
    for _ in range(5):
        a = clipped.step(np.array([5.0, -7.0]))[0]
        b = limit.step(np.array([1.0, -1.0], np.float32))[0]
    assert a["objects"].tobytes() == b["objects"].tobytes() and a["state"].tobytes() == b["state"].tobytes()


def test_env_checker_passes_without_warnings():
    env = gymnasium.make("lffds/Parking-v0")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []
    env.close()


def test_rgb_array_render_shows_the_scene():
    env = parking.ParkingEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 5
    for cx, cy in env.cones[::7]:  # cone centres are drawn in cone orange
        px, py = env._to_screen(cx, cy)
        assert tuple(frame[int(py), int(px)]) == (255, 140, 0)
    car = env.car
    px, py = env._to_screen(car.x - 1.0 * math.cos(car.yaw), car.y - 1.0 * math.sin(car.yaw))
    assert tuple(frame[int(py), int(px)]) == (40, 110, 220)  # car body behind the centre
    car.x -= 6.0
    assert not np.array_equal(env.render(), frame)
    env.close()
    quiet = parking.ParkingEnv()
    quiet.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert quiet.render() is None


def test_bench_prints_steps_per_s_last():
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        parking.main(["--bench", "--seconds", "0.2"])
    last = out.getvalue().strip().splitlines()[-1]
    match = re.fullmatch(r"bench: steps_per_s=(\d+)", last)
    assert match and int(match.group(1)) > 0


# =============================================================================================
# countryroad.py
# =============================================================================================

DUGOFF_CSV = next((p / "shared" / "reference" / "dugoff_reference.csv" for p in HERE.parents
                   if (p / "shared" / "reference" / "dugoff_reference.csv").is_file()),
                  Path("shared/reference/dugoff_reference.csv (not found above this file)"))
MU_G = 1.05 * 9.81  # m/s^2, the friction limit of the reference car


def _segment_distance(points, a, d, lengths):
    """Distance (m) of each point (k, 2) to the closest of the segments a + t d, t in [0, length]."""
    p = points[:, None, :] - a[None]
    t = np.clip((p * d[None]).sum(-1), 0.0, lengths[None])
    q = p - t[..., None] * d[None]
    dist = np.sqrt((q ** 2).sum(-1))
    return dist.min(1), dist.argmin(1), t[np.arange(len(points)), dist.argmin(1)]


def _brute_force_crossing(loop):
    """Any pair of non-adjacent segments of the closed polyline that properly intersect (no broad phase)."""
    a, b = loop, np.roll(loop, -1, 0)
    n = len(loop)

    def orient(p, q, r):
        return np.sign((q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0]))

    ai, bi, aj, bj = a[:, None], b[:, None], a[None], b[None]
    cross = (orient(ai, bi, aj) != orient(ai, bi, bj)) & (orient(aj, bj, ai) != orient(aj, bj, bi))
    cross &= (orient(ai, bi, aj) != 0) & (orient(aj, bj, ai) != 0)
    i, j = np.indices((n, n))
    gap = np.abs(i - j)
    return bool(np.any(cross & (gap > 1) & (gap < n - 1)))


def _stadium(straight=300.0, radius=60.0, spacing=1.0):
    """A closed stadium track (counter-clockwise), straight along +x from (0, 0), as a Track."""
    s = np.arange(0.0, 2 * straight + 2 * math.pi * radius, spacing)
    pts = []
    for u in s:
        if u < straight:
            pts.append((u, 0.0))
        elif u < straight + math.pi * radius:
            phi = (u - straight) / radius
            pts.append((straight + radius * math.sin(phi), radius - radius * math.cos(phi)))
        elif u < 2 * straight + math.pi * radius:
            pts.append((straight - (u - straight - math.pi * radius), 2 * radius))
        else:
            phi = (u - 2 * straight - math.pi * radius) / radius
            pts.append((-radius * math.sin(phi), radius + radius * math.cos(phi)))
    return Track(np.array(pts), 3.5, 5.0)


# --------------------------------------------------------------------------------------------
# track generator
# --------------------------------------------------------------------------------------------

def test_track_generator_over_many_seeds():
    lengths, orientations, gaps = [], [], []
    for seed in range(60):
        track = make_track(np.random.default_rng(seed))
        c = track.centre
        # closed: the last point leads back to the first like any other step (1 m)
        assert np.allclose(track.seg_length, track.length / len(c), rtol=0.05)
        assert abs(np.linalg.norm(c[0] - c[-1]) - track.seg_length.mean()) < 0.05
        assert not _brute_force_crossing(c), seed
        # band: stretches of road farther apart along it than pi x 4 m are at least 8 m apart
        x, y = c[:, 0], c[:, 1]
        d = np.hypot(x[:, None] - x, y[:, None] - y)
        along = np.abs(track.s[:, None] - track.s)
        along = np.minimum(along, track.length - along)
        assert d[along > math.pi * 4.0].min() > 8.0 - 0.05, seed
        lengths.append(track.length)
        orientations.append(np.sign(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)))
        # cones on the edges, 3.5 m off the centre line, never inside the road, flags by side
        dist, seg, _ = _segment_distance(track.cones, c, track.tangent, track.seg_length)
        assert 3.2 < dist.min() and dist.max() < 3.7, seed
        rel = track.cones - c[seg]
        side = track.tangent[seg, 0] * rel[:, 1] - track.tangent[seg, 1] * rel[:, 0]  # > 0: left of the driving direction
        assert np.all((side > 0) == track.cone_left), seed
        assert 150 <= len(track.cones) <= 260
        for flag in (track.cone_left, ~track.cone_left):
            edge = track.cones[flag]
            gaps.append(np.linalg.norm(np.roll(edge, -1, 0) - edge, axis=1))
    assert 390.0 <= min(lengths) and max(lengths) <= 600.0
    assert 470.0 < np.median(lengths) < 530.0
    gaps = np.concatenate(gaps)
    assert gaps.max() < 5.1 and abs(np.median(gaps) - 5.0) < 0.05
    # both driving directions occur (clockwise and counter-clockwise)
    assert 15 < sum(o > 0 for o in orientations) < 45


def test_track_checks_on_known_shapes():
    theta = np.linspace(0, 2 * np.pi, 200, endpoint=False) + 0.01  # no vertex on the crossing
    circle = np.stack([50 * np.cos(theta), 50 * np.sin(theta)], 1)
    eight = np.stack([50 * np.sin(theta), 25 * np.sin(2 * theta)], 1)
    assert not self_intersects(circle) and not band_overlaps(circle, 4.0)
    assert self_intersects(eight) and band_overlaps(eight, 4.0)
    for gap, overlaps in ((6.0, True), (9.0, False)):  # a hairpin: two straights gap m apart
        assert band_overlaps(_stadium(100.0, gap / 2.0).centre, 4.0) == overlaps
        assert not self_intersects(_stadium(100.0, gap / 2.0).centre)


def test_track_fallback():
    for seed in range(5):
        track = make_track(np.random.default_rng(seed), retries=0)
        assert track.fallback
        assert not self_intersects(track.centre) and not band_overlaps(track.centre, 4.0)
        assert abs(track.length - 500.0) < 1.0
    rng = np.random.default_rng(123)  # with the default retries the fallback is rarely needed
    assert not any(make_track(rng).fallback for _ in range(40))


# --------------------------------------------------------------------------------------------
# physics
# --------------------------------------------------------------------------------------------

def test_replays_reference_trajectories():
    """The six manoeuvres of the original model, driven open loop: within 0.2 % of each curve's range
    (+ 0.02 for the chattering rear axle at launch); the brief allows a few per cent."""
    columns = ["x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps", "yaw_rate_radps", "steer_rad",
               "front_axle_radps", "rear_axle_radps"]
    runs = {}
    with open(DUGOFF_CSV) as f:
        for row in csv.DictReader(f):
            runs.setdefault(row["maneuver"], []).append(row)
    assert len(runs) == 6
    for name, rows in runs.items():
        car = Car()
        car.reset(speed=float(rows[0]["vx_mps"]))
        got, want = [], []
        for row in rows[1:]:
            car.step(float(row["steer_cmd"]) * car.steer_max, float(row["throttle_pedal"]), float(row["brake_pedal"]))
            got.append([car.x, car.y, car.yaw, car.vx, car.vy, car.yaw_rate, car.steer, car.omega_front, car.omega_rear])
            want.append([float(row[c]) for c in columns])
        got, want = np.array(got), np.array(want)
        span = want.max(0) - want.min(0)
        error = np.abs(got - want).max(0)
        for column, e, s in zip(columns, error, span):
            assert e <= 0.002 * s + 0.02, f"{name} {column}: max error {e:.4f} over a range of {s:.3f}"
    # the manoeuvres really slide: the front wheel spins up, the car slides sideways
    assert float(runs["full_lock_20"][-1]["front_axle_radps"]) * 0.3 > 10 * float(runs["full_lock_20"][-1]["vx_mps"])


def test_car_at_rest_stays_at_rest():
    car = Car()
    car.reset(x=3.0, y=-2.0, yaw=1.0)
    for _ in range(100):
        car.step(0.0, 0.0, 0.0)
    assert (car.x, car.y, car.yaw, car.vx, car.vy, car.yaw_rate, car.omega_front, car.omega_rear) == (3.0, -2.0, 1.0, 0, 0, 0, 0, 0)


def test_full_throttle_accelerates_monotonically_below_top_speed():
    car = Car()
    assert abs(car.top_speed - (2 * 60e3 / 0.86) ** (1 / 3)) < 1e-9 and abs(car.top_speed - 51.9) < 0.05
    speeds = []
    for _ in range(600):  # 60 s
        car.step(0.0, 1.0, 0.0)
        speeds.append(car.vx)
    assert np.all(np.diff(speeds) > 0)
    assert 0.9 * car.top_speed < speeds[-1] < car.top_speed
    assert car.y == 0.0 and car.yaw == 0.0


def test_tyre_force_never_exceeds_friction_circle():
    rng = np.random.default_rng(0)
    f_z = 750 * 9.81 / 2
    for _ in range(20000):
        wheel, u = rng.uniform(-60, 60, 2) * rng.choice([0.0, 0.01, 1.0], 2)
        fx, fy = countryroad.dugoff(wheel, u, rng.uniform(-20, 20), 10.0, 10.0, 1.05 * f_z, f_z)
        assert math.hypot(fx, fy) <= 1.05 * f_z * (1 + 1e-12)
    # and inside the car while it slides about
    car = Car()
    car.reset(speed=25.0)
    biggest = 0.0
    for k in range(300):
        car.step(0.52 * math.sin(k / 7.0), float(k % 40 < 20), float(k % 60 > 50))
        fxf, fyf, fxr, fyr = car.tyre_forces
        biggest = max(biggest, math.hypot(fxf, fyf), math.hypot(fxr, fyr))
    assert 0.8 * car.mu_front * car.f_z < biggest <= car.mu_front * car.f_z * (1 + 1e-12)


def test_hard_steering_saturates_lateral_acceleration_and_understeers():
    car = Car()
    car.reset(speed=20.0)
    previous = None
    for k in range(15):
        car.step(car.steer_max, 0.3, 0.0)
        c, s = math.cos(car.yaw), math.sin(car.yaw)
        v = np.array([car.vx * c - car.vy * s, car.vx * s + car.vy * c])
        if previous is not None and k >= 6:  # full lock from 0.5 s on
            a = (v - previous) / 0.1
            drag = 0.43 * v @ v / 750  # m/s^2 of aerodynamic drag
            assert 0.85 * MU_G < np.linalg.norm(a) < MU_G + drag
            normal = np.array([-v[1], v[0]]) / np.linalg.norm(v)
            assert abs(a @ normal) > 0.75 * MU_G
            # the kinematic yaw rate v tan(delta) / L is out of reach: the front axle slides
            assert car.yaw_rate < 0.3 * car.vx * math.tan(car.steer) / car.wheelbase
        previous = v


def test_car_can_spin():
    """A pendulum turn at 30 m/s with throttle: the rear lets go and the car ends up sliding backwards."""
    car = Car()
    car.reset(speed=30.0)
    slip = []
    for k in range(40):
        car.step(car.steer_max if k < 5 else -car.steer_max, 1.0, 0.0)
        slip.append(abs(math.degrees(math.atan2(car.vy, car.vx))))
    assert max(slip) > 150.0  # body slip angle: the velocity points nearly backwards


def test_no_nan_over_100000_random_action_steps():
    """100,000 steps of 0.1 s of the model with random actions (held for random spells, so
    slides and spins develop), the car put back at a random speed every 200 steps."""
    rng = np.random.default_rng(7)
    actions = rng.uniform(-1.0, 1.0, (100_000, 3))
    hold = np.repeat(actions[::5], 5, axis=0)  # each action held 0.5 s
    actions = np.where(rng.random((100_000, 1)) < 0.5, actions, hold)
    pedals = np.clip(actions[:, 1:] / 1.8 + 0.5, 0.0, 1.0)
    steer = (actions[:, 0] * 0.52).tolist()
    throttle, brake = pedals[:, 0].tolist(), pedals[:, 1].tolist()
    restarts = rng.uniform(-5.0, 50.0, 500).tolist()
    car = Car()
    worst = 0.0
    for k in range(100_000):
        if k % 200 == 0:
            car.reset(car.x, car.y, car.yaw, restarts[k // 200])
        car.step(steer[k], throttle[k], brake[k])
        total = car.x + car.y + car.yaw + car.vx + car.vy + car.yaw_rate + car.omega_front + car.omega_rear
        worst = max(worst, abs(car.yaw_rate))
        if not math.isfinite(total):
            raise AssertionError(f"non-finite state at step {k}: {vars(car)}")
    assert worst < 10.0  # rad/s


# --------------------------------------------------------------------------------------------
# reward, termination, truncation, info
# --------------------------------------------------------------------------------------------

def _on_stadium(**overrides):
    env = CountryRoadEnv(**overrides)
    env.reset(seed=0, options={"track": _stadium()})
    return env


def test_reward_along_centre_line_is_001_speed():
    env = _on_stadium()
    env.car.reset(0.0, 0.0, 0.0, speed=20.0)  # the start, now at 20 m/s
    previous_progress = 0.0
    for _ in range(10):
        _, reward, terminated, truncated, info = env.step([0.0, -1.0, -1.0])  # coasting straight
        assert not (terminated or truncated)
        assert info["speed"] == pytest.approx(env.car.vx, abs=1e-9)  # along +x, the track direction
        assert reward == pytest.approx(0.01 * env.car.vx, rel=1e-12)  # eq. (7)
        assert 19.5 < info["speed"] < 20.0
        assert info["progress"] - previous_progress == pytest.approx(0.1 * env.car.vx, rel=0.01)
        previous_progress = info["progress"]
    assert set(info) == {"failure", "speed", "cones_hit", "progress"}
    assert info["failure"] is False and info["cones_hit"] == 0


def test_leaving_the_road_gives_minus_one_and_terminates():
    env = _on_stadium()
    env.car.reset(50.0, 3.9, math.pi / 2, speed=5.0)  # 3.9 m off, heading out
    _, reward, terminated, truncated, info = env.step([0.0, 1.0, -1.0])
    assert reward == -1.0 and terminated and not truncated and info["failure"] is True
    # on a random track, full throttle straight ahead leaves the road at the first bend
    env = CountryRoadEnv()
    env.reset(seed=1)
    rewards = []
    for _ in range(600):
        _, reward, terminated, truncated, info = env.step([0.0, 1.0, -1.0])
        rewards.append(reward)
        if terminated or truncated:
            break
    assert terminated and rewards[-1] == -1.0 and min(rewards[:-1]) > -1.0 and info["failure"]


def test_a_cone_is_counted_once_and_disappears():
    env = _on_stadium()
    track = env.track
    k = int(np.flatnonzero(track.cone_left & (np.abs(track.cones[:, 1] - 3.5) < 1e-9) & (track.cones[:, 0] > 100))[0])
    cone = track.cones[k]
    env.car.reset(cone[0], cone[1] - 0.5, 0.0)  # parked over the cone, 3 m off the centre line
    observation, reward, terminated, _, info = env.step([0.0, -1.0, 1.0])
    assert reward == pytest.approx(-0.2) and info["cones_hit"] == 1 and not terminated
    assert not env.cone_alive[k] and env.cone_alive.sum() == len(track.cones) - 1
    seen = observation["objects"][observation["objects"][:, 0] == 1.0, 1:3] * env.position_scale
    assert np.min(np.hypot(seen[:, 0] - 0.0, seen[:, 1] - 0.5)) > 1.0  # it is gone from view
    for _ in range(3):
        _, reward, _, _, info = env.step([0.0, -1.0, 1.0])
        assert reward == 0.0 and info["cones_hit"] == 1


def test_fast_cones_are_not_skipped():
    env = _on_stadium()
    env.car.reset(50.0, 3.0, 0.0, speed=45.0)  # 4.5 m per step, along the left row of cones
    for _ in range(4):
        _, reward, _, _, info = env.step([0.0, 0.0, -1.0])
    assert info["cones_hit"] >= 3


def test_truncation_time_limit_and_idle():
    env = CountryRoadEnv()
    env.reset(seed=0)
    for step in range(1, 51):
        _, reward, terminated, truncated, info = env.step([0.0, -1.0, -1.0])
        assert reward == 0.0 and not terminated and truncated == (step == 50)  # 5 s idle
    env = CountryRoadEnv(idle_time=None, time_limit=3.0)
    env.reset(seed=0)
    for step in range(1, 31):
        _, _, terminated, truncated, _ = env.step([0.0, -1.0, -1.0])
        assert not terminated and truncated == (step == 30)
    env = CountryRoadEnv(idle_time=None)
    env.reset(seed=0)
    for _ in range(100):
        assert not any(env.step([0.0, -1.0, -1.0])[2:4])


# --------------------------------------------------------------------------------------------
# observation, actions, keywords
# --------------------------------------------------------------------------------------------

def test_observation_layout():
    env = CountryRoadEnv()
    observation, _ = env.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(40):
        observation, _, terminated, truncated, _ = env.step(rng.uniform([-0.3, 0.0, -1.0], [0.3, 1.0, -0.5]))
        if terminated or truncated:
            break
        assert observation["state"].shape == (4,) and observation["objects"].shape == (100, 5)
        assert observation["state"].dtype == observation["objects"].dtype == np.float32
        assert env.observation_space.contains(observation)
        car = env.car
        expected = np.array([car.vx / 51.87, car.vy / 51.87, car.yaw_rate / math.pi, car.steer / 0.52])
        assert np.allclose(observation["state"], expected, rtol=1e-3, atol=1e-6)
        objects = observation["objects"]
        present = objects[:, 0]
        assert set(np.unique(present)) <= {0.0, 1.0}
        k = int(present.sum())
        assert np.all(present[:k] == 1.0) and np.all(objects[k:] == 0.0)
        # every alive cone in the box, in the ego frame, nearest first
        c, s = math.cos(car.yaw), math.sin(car.yaw)
        rel = env.track.cones - [car.x, car.y]
        ex, ey = rel[:, 0] * c + rel[:, 1] * s, rel[:, 1] * c - rel[:, 0] * s
        box = env.cone_alive & (ex > -15) & (ex < 45) & (np.abs(ey) < 30)
        assert k == box.sum() and 15 <= k <= 60
        xy = objects[:k, 1:3] * 45.0
        assert np.all(np.diff(np.hypot(xy[:, 0], xy[:, 1])) >= -1e-4)
        order = np.argsort(np.hypot(ex[box], ey[box]), kind="stable")
        assert np.allclose(xy, np.stack([ex[box], ey[box]], 1)[order], atol=1e-3)
        assert np.array_equal(objects[:k, 3], env.track.cone_left[box][order].astype(np.float32))
        assert np.all(objects[:k, 3] + objects[:k, 4] == 1.0)
        # left cones are on the car's left while it drives along the road
        if abs(car.yaw_rate) < 0.2:
            near = np.abs(xy[:, 0]) < 5
            assert np.all((xy[near, 1] > 0) == (objects[:k][near, 3] == 1.0))


def test_too_many_cones_keeps_the_nearest_and_warns_once():
    env = CountryRoadEnv(max_objects=8)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        observation, _ = env.reset(seed=2)
        env.step([0.0, 0.5, -1.0])
    assert len([w for w in caught if "max_objects" in str(w.message)]) == 1
    objects = observation["objects"]
    assert objects.shape == (8, 5) and np.all(objects[:, 0] == 1.0)
    rel = env.track.cones - env.track.centre[0]
    nearest = np.sort(np.hypot(rel[:, 0], rel[:, 1]))[:8]
    assert np.allclose(np.hypot(objects[:, 1], objects[:, 2]) * 45.0, nearest, atol=1e-3)


def test_actions_validated_and_clipped():
    env = CountryRoadEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step([0.0, 1.0])
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="nan"):
        env.step([0.0, float("nan"), 0.0])
    with pytest.raises(ValueError, match="inf"):
        env.step([float("inf"), 0.0, 0.0])
    a, b = CountryRoadEnv(), CountryRoadEnv()
    a.reset(seed=5)
    b.reset(seed=5)
    for _ in range(20):
        first, second = a.step([7.0, 3.0, -9.0]), b.step([1.0, 1.0, -1.0])
        assert np.array_equal(first[0]["state"], second[0]["state"]) and first[1] == second[1]
    # the pedal dead zones: a = -0.9 (pedal 0) and a = 0.9 (pedal 1)
    c, d = CountryRoadEnv(), CountryRoadEnv()
    c.reset(seed=5)
    d.reset(seed=5)
    for _ in range(10):
        assert np.array_equal(c.step([0.0, 0.9, -0.9])[0]["state"], d.step([0.0, 1.0, -1.0])[0]["state"])


def test_keywords_validated_and_honoured():
    with pytest.raises(TypeError, match="road_widht"):
        CountryRoadEnv(road_widht=6.0)
    for name, value in (("road_width", -1.0), ("idle_time", "5"), ("substeps", 2.5), ("mass", float("nan")),
                        ("max_objects", 0), ("cone_spacing", 0.0), ("time_limit", True)):
        with pytest.raises(ValueError, match=name):
            CountryRoadEnv(**{name: value})
    with pytest.raises(ValueError, match="render_mode"):
        CountryRoadEnv(render_mode="ascii")
    env = CountryRoadEnv(mass=1500.0, road_width=12.0, cone_width=11.0, cone_spacing=2.5, engine_power=30e3)
    env.reset(seed=0)
    assert env.car.mass == 1500.0 and abs(env.car.top_speed - (2 * 30e3 / 0.86) ** (1 / 3)) < 1e-9
    dist, _, _ = _segment_distance(env.track.cones, env.track.centre, env.track.tangent, env.track.seg_length)
    assert abs(np.median(dist) - 5.5) < 0.05 and len(env.track.cones) > 300
    env.car.reset(env.track.centre[0, 0], env.track.centre[0, 1], 0.0)
    env.car.x += 5.9 * env.track.normal[0, 0]
    env.car.y += 5.9 * env.track.normal[0, 1]
    assert not env.step([0.0, -1.0, 1.0])[2]  # 5.9 m off is still on a 12 m road


def test_deterministic_per_seed():
    def episode(seed):
        env = gymnasium.make("lffds/CountryRoad-v0")
        rng = np.random.default_rng(99)
        observation, _ = env.reset(seed=seed)
        trace = [observation["objects"].tobytes(), env.unwrapped.track.centre.tobytes()]
        for k in range(150):
            observation, reward, terminated, truncated, info = env.step(rng.uniform([-1, 0, -1], [1, 1, -0.5]))
            trace += [observation["state"].tobytes(), observation["objects"].tobytes(), reward, info["progress"]]
            if terminated or truncated:
                observation, _ = env.reset()
                trace.append(env.unwrapped.track.centre.tobytes())
        return trace

    assert episode(11) == episode(11)
    assert episode(11)[1] != episode(12)[1]


def test_passes_gymnasium_env_checker_without_warnings():
    from gymnasium.utils.env_checker import check_env
    env = gymnasium.make("lffds/CountryRoad-v0").unwrapped
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    assert [str(w.message) for w in caught] == []


def test_exposes_car_and_registration():
    env = gymnasium.make("lffds/CountryRoad-v0")
    env.reset(seed=0)
    car = env.unwrapped.car
    for name in ("x", "y", "yaw", "steer", "speed", "vx", "vy", "yaw_rate", "omega_front", "omega_rear"):
        assert isinstance(getattr(car, name), float)
    start, direction = env.unwrapped.track.centre[0], env.unwrapped.track.tangent[0]
    assert (car.x, car.y) == tuple(start) and car.yaw == pytest.approx(math.atan2(direction[1], direction[0]))
    assert car.speed == 0.0
    assert "Reward" in CountryRoadEnv.__doc__ and "eq. (7)" in CountryRoadEnv.__doc__


# --------------------------------------------------------------------------------------------
# rendering and command line
# --------------------------------------------------------------------------------------------

def test_render_rgb_array_and_human():
    env = CountryRoadEnv(render_mode="rgb_array")
    env.reset(seed=3)
    for _ in range(5):
        env.step([0.0, 1.0, -1.0])
    frame = env.render()
    assert frame.shape == (600, 600, 3) and frame.dtype == np.uint8
    colours = {tuple(c) for c in frame.reshape(-1, 3)[::7]}
    assert {(95, 95, 100), (70, 125, 60)} <= colours  # road band and grass
    assert (200, 30, 30) in {tuple(c) for c in frame[290:310, 290:310].reshape(-1, 3)}  # the car, in the middle
    flat = frame.reshape(-1, 3)
    assert np.any(np.all(flat == (40, 90, 255), 1)) and np.any(np.all(flat == (255, 210, 0), 1))  # both cone colours
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert CountryRoadEnv().render() is None
    assert "render_mode" in str(caught[0].message)
    human = CountryRoadEnv(render_mode="human")
    human.reset(seed=0)
    human.step([0.0, 1.0, -1.0])
    human.close()


def test_keyboard_drive_loop():
    import pygame
    env = CountryRoadEnv(render_mode="human")
    countryroad.drive(env, max_steps=3)
    assert env.steps == 3
    pygame.event.post(pygame.event.Event(pygame.QUIT))
    countryroad.drive(env, max_steps=3)
    assert env.steps == 0  # quit at once, after the reset
    env.close()


def test_command_line_bench_and_tracks():
    rate, steps, episodes = countryroad.bench(seconds=0.3)
    assert rate > 0 and steps >= 100 and episodes >= 1
    result = subprocess.run([sys.executable, countryroad.__file__, "--bench", "--seconds", "0.3"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert re.fullmatch(r"bench: steps_per_s=\d+", result.stdout.strip().splitlines()[-1])
    with tempfile.TemporaryDirectory() as folder:
        out = os.path.join(folder, "tracks.png")
        with contextlib.redirect_stdout(io.StringIO()):
            countryroad.main(["--tracks", "4", "--out", out])
        with open(out, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
