"""The lffds test suite: python -m pytest -q test_lffds.py

Sections, in order: the agent: LFF, Deep Sets, SAC, OU noise, replay buffer, training CLI; the
comparison extractors: Flat, CNN, Positional+DS, SIREN+DS; experiments: IQM, bootstrap, report,
activations; highway: the highway-env adapter; parking.py; countryroad.py.
"""
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")

import contextlib
import csv
import functools
import hashlib
import importlib.util
import inspect
import io
import json
import math
import re
import shutil
import signal
import socket
import subprocess
import sys
import tarfile
import tempfile
import time
import types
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
from countryroad import CountryRoadEnv
from lffds import (activation_grid, CNNExtractor, count_parameters, ENV_FACTS, HIGHWAY_CONFIG,
                   HighwayEnv, iqm, LFF, load_runs, make_extractor, make_phi, plot_activations,
                   PositionalEncoding, report, SirenLayer, bootstrap_ci)


# =============================================================================================
# the agent: LFF, Deep Sets, SAC, OU noise, replay buffer, training CLI
# =============================================================================================

HERE = Path(__file__).resolve().parent
torch.set_num_threads(1)  # the suite runs beside other work on 2 cores


def results_files():
    """{path: (size, mtime ns)} of every file and folder under results/ (os.scandir: twice a test,
    pathlib's rglob cost the suite about 4 s)."""
    files, cut = {}, len(str(HERE)) + 1

    def walk(folder):
        with os.scandir(folder) as entries:
            for entry in entries:
                s = entry.stat(follow_symlinks=False)
                files[entry.path[cut:]] = (s.st_size, s.st_mtime_ns)
                if entry.is_dir(follow_symlinks=False):
                    walk(entry.path)

    walk(HERE / "results")
    return files


@pytest.fixture(autouse=True)
def results_unchanged():
    """No test changes results/ (the committed runs, reports and figures), bytecode included."""
    before = results_files()
    yield
    after = results_files()
    changed = sorted(p for p in before.keys() | after.keys() if before.get(p) != after.get(p))
    assert not changed, f"the test changed results/: {changed}"


# The envs' observation shapes (the envs' class docstrings), env: (N slots, S state, F features per
# object); the env-contract tests hold the envs to them.
ENV_SHAPES = {"parking": (100, 2, 4), "countryroad": (100, 4, 4), "highway": (99, 5, 5)}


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
    w, b = layer.linear.weight.detach().double(), layer.linear.bias.detach().double()
    argument = math.pi * (x.double() @ w.T + b)
    # float32 rounds the argument (up to about 60 here) to a few ulps of its size
    tolerance = 8 * torch.finfo(torch.float32).eps * argument.abs().max().item()
    torch.testing.assert_close(layer(x).double(), torch.sin(argument), rtol=0, atol=tolerance)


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
    assert z.shape == (4, deepsets.features_dim) and torch.isfinite(z).all()
    torch.testing.assert_close(z[:, -2:], obs["state"])  # parking: state passes through


def test_deepsets_refuses_inputs_of_other_widths_naming_both_shapes(deepsets):
    """Given a state wider than its state_dim, DeepSets returned 131 columns for a features_dim
    of 130, and only the actor's head failed, later (issue 57): the inputs' shapes are checked,
    one line naming the expected and the given ones."""
    obs = random_obs(3)  # objects (3, 100, 5), state (3, 2)
    assert deepsets(obs).shape == (3, deepsets.features_dim)
    for key, shape in (("state", (3, 3)), ("state", (2, 2)), ("objects", (3, 100, 6)),
                       ("objects", (100, 5))):
        given = {**obs, key: torch.zeros(shape)}
        with pytest.raises(ValueError, match=re.escape(
                "DeepSets: expected objects (B, N, 5) and state (B, 2), given objects "
                f"{tuple(given['objects'].shape)} and state {tuple(given['state'].shape)}")):
            deepsets(given)


@pytest.mark.parametrize("env_name", lffds.ENVS)
def test_lffds_and_ds_have_equal_parameter_counts(env_name):
    space = obs_space(*ENV_SHAPES[env_name])
    n = {k: lffds.count_parameters(lffds.make_extractor(k, space, env_name))
         for k in ("lffds", "ds")}
    assert n["lffds"] == n["ds"]


def test_highway_deepsets_has_table_iii_sizes():
    ex = lffds.make_extractor("lffds", obs_space(*ENV_SHAPES["highway"]), "highway")
    # phi reads the five features after the presence flag
    assert ex.phi[0].linear.weight.shape == (128, 5)
    widths = [m.out_features for m in ex.phi.modules() if isinstance(m, torch.nn.Linear)]
    assert widths == [128, 64, 256]
    assert [m.out_features for m in ex.rho if isinstance(m, torch.nn.Linear)] == [256, 256]
    assert ex.features_dim == 256 + 64  # static state through FC(64)


def test_make_extractor_rejects_unknown_names():
    with pytest.raises(ValueError, match="'transformer'.*lffds"):
        lffds.make_extractor("transformer", obs_space(), "parking")
    with pytest.raises(ValueError, match="'racetrack'"):
        lffds.make_extractor("lffds", obs_space(), "racetrack")
    with pytest.raises(ValueError, match="'carla'.*parking"):
        lffds.make_env("carla")


def test_deepsets_from_plain_sizes_is_make_extractors_lffds():
    """The constructor needs no env name: Parking's sizes give make_extractor's extractor, weight
    for weight."""
    torch.manual_seed(0)
    plain = lffds.DeepSets(4, (64, 32, 128), (128, 128), 2, b_cut=30.0)
    torch.manual_seed(0)
    made = lffds.make_extractor("lffds", obs_space(), "parking")
    assert plain.features_dim == made.features_dim == 128 + 2
    assert all(torch.equal(a, b)
               for a, b in zip(plain.state_dict().values(), made.state_dict().values()))
    assert list(plain.state_dict()) == list(made.state_dict())


# an item encoder of one's own: no nn.Sequential, no trailing FC + ReLU
class OneLayerPhi(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.layer = torch.nn.Linear(4, 16)

    def forward(self, x):
        return torch.tanh(self.layer(x))


@pytest.mark.parametrize("phi", [OneLayerPhi(),
                                 torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Tanh()),
                                 torch.nn.Sequential(lffds.LFF(4, 16, 30.0))])
def test_deepsets_takes_any_module_as_phi(phi):
    extractor = lffds.DeepSets(4, (16,), (8,), 2, phi=phi)
    assert extractor.features_dim == 8 + 2
    obs = random_obs(3, n_present=5)
    expected = torch.cat([extractor.rho(phi(obs["objects"][:, :5, 1:]).sum(1)), obs["state"]], -1)
    torch.testing.assert_close(extractor(obs), expected, rtol=1e-5, atol=1e-5)


def readme_section(heading):
    text = (HERE / "README.md").read_text(encoding="utf-8")
    section = text[text.index(f"## {heading}"):]
    return section[:section.index("\n## ", 1)]


def readme_snippets():
    """The python blocks of the README's section "The extractor in other projects"."""
    return re.findall(r"```python\n(.*?)```", readme_section("The extractor in other projects"),
                      re.S)


LIFT_OUT = """
import sys
sys.modules["numpy"] = sys.modules["gymnasium"] = None  # neither can be imported
import torch
from lifted import DeepSets
torch.manual_seed(0)
net = DeepSets(4, (64, 32, 128), (128, 128), 2, b_cut=30.0)
objects = torch.zeros(8, 100, 5)
objects[:, :3, 0] = 1.0
objects[:, :3, 1:] = torch.rand(8, 3, 4)
obs = {"objects": objects, "state": torch.rand(8, 2)}
before = [p.detach().clone() for p in net.parameters()]
optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
loss = net(obs).square().mean()
loss.backward()
optimizer.step()
assert all(not torch.equal(a, b) for a, b in zip(before, net.parameters()))
print(f"{loss.item():.9g}", file=sys.stdout)
"""


def test_deepsets_lifts_out_as_the_readme_says(tmp_path):
    """The README's recipe, done as it reads: its imports and definitions copied out of lffds.py,
    in its order, into a fresh module, which trains a step where numpy and gymnasium cannot be
    imported; the same loss as lffds's own."""
    # however the lines wrap
    prose = " ".join(readme_section("The extractor in other projects").split())
    recipe = prose.split("To lift it out, copy from")[1].split(";")[0]
    items = re.findall(r"`([^`]+)`", recipe)[1:]  # after `lffds.py`
    imports, names = ([i for i in items if i.startswith("import ")],
                      [i for i in items if not i.startswith("import ")])
    # the three, in the order lffds.py defines them
    assert imports and sorted(names) == ["DeepSets", "LFF", "mlp"]
    assert names == sorted(names, key=lambda n: inspect.getsourcelines(getattr(lffds, n))[1])
    source_lines = inspect.getsource(lffds).split("\n")
    assert all(line in source_lines for line in imports)  # copied as lffds.py writes them
    module = ("\n".join(imports) + "\n\n\n"
              + "\n\n".join(inspect.getsource(getattr(lffds, n)) for n in names))
    (tmp_path / "lifted.py").write_text(module, encoding="utf-8")
    proc = subprocess.run([sys.executable, "-c", LIFT_OUT], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(tmp_path)})
    assert proc.returncode == 0, proc.stderr[-2000:]
    torch.manual_seed(0)
    ours = lffds.DeepSets(4, (64, 32, 128), (128, 128), 2, b_cut=30.0)
    # the subprocess's numbers, drawn in its order after the weights
    objects = torch.zeros(8, 100, 5)
    objects[:, :3, 0] = 1.0
    objects[:, :3, 1:] = torch.rand(8, 3, 4)
    loss = ours({"objects": objects, "state": torch.rand(8, 2)}).square().mean()
    assert float(proc.stdout.split()[-1]) == pytest.approx(loss.item(), rel=1e-6)


def test_readme_runs_deepsets_in_plain_pytorch():
    plain = [block for block in readme_snippets()
             if "DeepSets(" in block and "stable_baselines3" not in block]
    assert len(plain) == 1
    exec(compile(plain[0], "README.md", "exec"), {})


def test_readme_drives_a_shipped_actor_through_an_episode(capsys, monkeypatch):
    """The README's snippet that loads the shipped Parking actor and drives evaluation episode 0,
    as written, prints the return the actor's run logged for that episode: episode 0 of the
    evaluation at the actor's step in the run's committed evals.csv. The snippet steps one
    observation at a time, evaluate() a batch of EVAL_WAVE rows: their matrix products round apart
    in the last bits, which the closed loop grows (to 1.6e-4 on this project's CPU), so the two
    agree to the 2 decimals printed."""
    snippet = [block for block in readme_snippets() if "load_agent" in block]
    assert len(snippet) == 1
    path = HERE / re.search(r'load_agent\("([^"]+)"\)', snippet[0]).group(1)
    actor = lffds.load_file(path, ("lffds-actor",))
    config = actor["config"]
    assert re.search(r"env\.reset\(seed=(\d+)\)", snippet[0]).group(1) == str(config["eval_seed"])
    run = path.parent / f"{config['env']}-{config['extractor']}-s{config['seed']}"
    rows = [row for row in read_csv(run / "evals.csv") if int(row["step"]) == actor["step"]]
    assert len(rows) == 1, (run, actor["step"])
    episode_0 = float(rows[0]["returns"].split()[0])
    monkeypatch.chdir(HERE)
    namespace = {}
    exec(compile(snippet[0], "README.md", "exec"), namespace)
    # the episode ran to its end
    assert namespace["done"] and isinstance(namespace["agent"], lffds.SAC)
    printed = capsys.readouterr().out
    assert re.fullmatch(r"return -?\d+\.\d\d, r_pose \d\.\d\d\n", printed), printed
    assert float(printed.split()[1].rstrip(",")) == pytest.approx(namespace["total"], abs=0.005)
    assert namespace["total"] == pytest.approx(episode_0, abs=0.005)


@pytest.mark.slow
def test_readme_runs_deepsets_in_stable_baselines3():
    sb3 = [block for block in readme_snippets() if "stable_baselines3" in block]
    assert len(sb3) == 1 and "features_extractor_class=deep_sets" in sb3[0]
    pytest.importorskip("stable_baselines3")
    namespace = {}
    exec(compile(sb3[0], "README.md", "exec"), namespace)
    assert namespace["model"].num_timesteps == 150
    assert isinstance(namespace["model"].actor.features_extractor, lffds.DeepSets)


INSTALLED = """
import countryroad, lffds, parking
obs, _ = lffds.make_env("parking").reset(seed=0)
print(lffds.__file__, parking.__file__, countryroad.__file__, tuple(obs["objects"].shape),
      sep="\\n")
"""


def requirement(line):
    """(name, sorted specifiers) of a requirement line: pip writes "gymnasium<2,>=1.0" for
    requirements.txt's "gymnasium>=1.0,<2"."""
    name, specifiers = re.fullmatch(r"([A-Za-z0-9_.-]+)\s*(.*)", line.strip()).groups()
    return name.lower(), tuple(sorted(specifiers.replace(" ", "").split(",")))


def test_pip_installs_the_three_modules_importable_from_any_folder(tmp_path):
    """pyproject.toml as `pip install .` reads it, offline (no index, no build isolation: the
    setuptools at hand builds): the three modules land in the target, import from another folder
    and make Parking there; the install requires requirements.txt's pins, pytest only as the
    "test" extra. Built from a copy, because setuptools writes build/ and *.egg-info beside
    pyproject.toml."""
    pytest.importorskip("setuptools", reason="--no-build-isolation builds with the setuptools here")
    source, target, elsewhere = tmp_path / "checkout", tmp_path / "target", tmp_path / "elsewhere"
    source.mkdir(), elsewhere.mkdir()
    modules = ("lffds.py", "parking.py", "countryroad.py")
    for name in ("pyproject.toml", "README.md", *modules):
        shutil.copy2(HERE / name, source / name)
    pip = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-index",
                          "--no-build-isolation", "--disable-pip-version-check", "--quiet",
                          "--target", str(target), str(source)],
                         capture_output=True, text=True, timeout=300)
    assert pip.returncode == 0, pip.stderr[-2000:]
    proc = subprocess.run([sys.executable, "-c", INSTALLED], cwd=elsewhere, capture_output=True,
                          text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(target)})
    assert proc.returncode == 0, proc.stderr[-2000:]
    *files, shape = proc.stdout.splitlines()[-4:]  # after whatever an import may print
    assert [Path(f) for f in files] == [target / name for name in modules]
    assert all((target / name).read_bytes() == (HERE / name).read_bytes() for name in modules)
    n_slots, _, n_features = ENV_SHAPES["parking"]
    assert shape == str((n_slots, 1 + n_features))
    (metadata,) = target.glob("lffds-*.dist-info/METADATA")
    requires = [line.split(": ", 1)[1].split(";") for line in metadata.read_text().splitlines()
                if line.startswith("Requires-Dist: ")]
    pins = [requirement(line) for line in (HERE / "requirements.txt").read_text().splitlines()
            if line.strip() and not line.startswith("#")]
    assert sorted(requirement(r[0]) for r in requires if len(r) == 1) == sorted(
        pin for pin in pins if pin[0] != "pytest")
    assert [(requirement(r[0]), r[1].strip()) for r in requires if len(r) == 2] == [
        (pin, 'extra == "test"') for pin in pins if pin[0] == "pytest"]


def test_docstring_gives_the_reading_path():
    """The module docstring's line ranges are the method's sections, in order, each within 100
    columns; every name it lists is defined in its range."""
    lines = inspect.getsource(lffds).split("\n")
    path = [re.match(r"    lines (\d+)-(\d+) +(.*)", line) for line in lffds.__doc__.split("\n")]
    path = [(int(m[1]), int(m[2]), m[3]) for m in path if m]
    end = next(i + 1 for i, line in enumerate(lines) if line.startswith("# === End of the method"))
    assert path[0][0] < path[-1][1] < end and len(path) == 5
    # a reader meets LFF within 100 lines of the settings' start (the checks follow the method)
    assert inspect.getsourcelines(lffds.LFF)[1] - path[0][0] <= 100
    for (first, last, _), (following, _, _) in zip(path, path[1:] + [(end, 0, "")]):
        # a section banner
        assert lines[first - 1].startswith("# ---") and lines[first].startswith("# ")
        assert first < last < following and not "".join(lines[last:following - 1]).strip()
    for first, last, names in path:
        for name in re.findall(r"\b([A-Z][A-Za-z_]+|[a-z]+_[a-z_]+)\b", names):
            if hasattr(lffds, name):
                start = (inspect.getsourcelines(getattr(lffds, name))[1]
                         if callable(getattr(lffds, name))
                         else next(i + 1 for i, line in enumerate(lines)
                                   if line.startswith(f"{name} = ")))
                assert first <= start <= last, (name, start, first, last)
    too_long = [i + 1 for i, line in enumerate(lines[:end]) if len(line) > 100]
    assert not too_long, f"lines longer than 100 columns in the method: {too_long}"


# ---------------------------------------------------------------------------------------------
# SAC
# ---------------------------------------------------------------------------------------------

def small_sac(env="parking", **kw):
    cfg = lffds.Config(env=env, **kw).resolved()
    torch.manual_seed(0)
    return lffds.make_sac(cfg, obs_space(), action_dim=2), cfg


def random_batch(n=32, seed=0, terminated=None):
    obs, next_obs = (random_obs(n, n_present=10, seed=seed),
                     random_obs(n, n_present=10, seed=seed + 1))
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


@functools.lru_cache(maxsize=None)
def _real_transitions(env_name, n=49, seed=0):
    """n + 1 observations of env_name's own env under uniform random actions (episodes restart on
    their end), as arrays; the object tables of samples 0 and 5 emptied, so that the batch holds
    samples with no object at all."""
    env, rng = lffds.make_env(env_name), np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rows = [obs]
    while len(rows) <= n:
        obs, _, terminated, truncated, _ = env.step(
            rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        rows.append(env.reset()[0] if terminated or truncated else obs)
    arrays = {k: np.stack([o[k] for o in rows]) for k in rows[0]}
    arrays["objects"][[0, 5]] = 0.0
    # every other sample holds an object
    assert arrays["objects"][..., 0].any(1).sum() == n + 1 - 2
    return arrays, env.observation_space, env.action_space.shape[0]


def real_obs(env_name):
    arrays, _, _ = _real_transitions(env_name)
    return {k: torch.as_tensor(v) for k, v in arrays.items()}


def masked_sum_over_all_slots(deep_sets, obs):
    """eq. (3) as the masked sum over every slot: phi on all N rows, each times its mask
    m_i = [flag_i > 0]."""
    objects = obs["objects"]
    pooled = (deep_sets.phi(objects[..., 1:]) * (objects[..., :1] > 0)).sum(1)
    return torch.cat([deep_sets.rho(pooled), deep_sets.state_net(obs["state"])], dim=-1)


@pytest.mark.parametrize("env_name", lffds.ENVS)
@pytest.mark.parametrize("name", ["lffds", "ds", "positional", "siren"])
def test_deepsets_sum_over_present_rows_is_the_masked_sum_over_all_slots(name, env_name):
    """DeepSets' gather-and-add form of eq. (3) against the masked sum over all slots, on real
    observations of the task (two samples with no object at all): the features and the gradient of
    every parameter."""
    obs = real_obs(env_name)
    torch.manual_seed(0)
    net = lffds.make_extractor(name, _real_transitions(env_name)[1], env_name)
    weights = torch.randn(net.features_dim, generator=torch.Generator().manual_seed(1))
    outputs, grads = [], []
    for forward in (net, lambda o: masked_sum_over_all_slots(net, o)):
        net.zero_grad()
        out = forward(obs)
        (out @ weights).square().mean().backward()
        outputs.append(out.detach())
        grads.append([p.grad.clone() for p in net.parameters()])
    torch.testing.assert_close(outputs[0], outputs[1], rtol=1e-5, atol=1e-5)
    assert torch.equal(outputs[0][[0, 5]], outputs[1][[0, 5]])  # an empty set: rho(0) in both
    for (param_name, _), mine, masked in zip(net.named_parameters(), *grads):
        # a sum's rounding error scales with its largest terms: within 1e-5 of the gradient's
        # largest entry (SIREN's gradients reach 6e4 where others are near 0)
        scale = masked.abs().max().item()
        torch.testing.assert_close(mine, masked, rtol=1e-5, atol=1e-5 * scale,
                                   msg=lambda m: f"{param_name}: {m}")
    assert any(g.abs().sum() > 0 for g in grads[0])


@pytest.mark.parametrize("env_name", lffds.ENVS)
@pytest.mark.parametrize("extractor", ["lffds", "ds"])
def test_one_update_with_the_sum_over_present_rows_is_the_masked_sums(extractor, env_name,
                                                                      monkeypatch):
    """From the same weights, on the same batch of real transitions, with the same torch seed: one
    SAC update with DeepSets' sum over present rows gives the losses and new parameters of the
    masked sum over all slots (the form before this one), to float32 rounding."""
    arrays, space, action_dim = _real_transitions(env_name)
    g = torch.Generator().manual_seed(0)
    n = len(arrays["state"]) - 1
    batch = ({k: torch.as_tensor(v[:-1]) for k, v in arrays.items()},
             torch.rand(n, action_dim, generator=g) * 2 - 1,
             torch.randn(n, generator=g), {k: torch.as_tensor(v[1:]) for k, v in arrays.items()},
             (torch.rand(n, generator=g) < 0.3).float())
    cfg = lffds.Config(env=env_name, extractor=extractor).resolved()
    results = []
    for masked in (False, True):
        if masked:
            monkeypatch.setattr(lffds.DeepSets, "forward", masked_sum_over_all_slots)
        torch.manual_seed(0)
        sac = lffds.make_sac(cfg, space, action_dim)
        initial = {k: v.clone() for k, v in sac.state_dict().items()}
        torch.manual_seed(1)
        results.append((sac.update(batch), sac.state_dict()))
    (mine, mine_state), (theirs, theirs_state) = results
    for k in ("critic_loss", "actor_loss", "alpha"):
        torch.testing.assert_close(mine[k], theirs[k], rtol=1e-5, atol=0,
                                   msg=lambda m: f"{k}: {m}")
    # Adam's first step moves each parameter by about lr whatever its gradient's size; the two
    # agree to a thirtieth of that (measured: at most 7.2e-6 apart), so no parameter took another
    # step
    for name, a in mine_state.items():
        torch.testing.assert_close(a, theirs_state[name], rtol=1e-5, atol=cfg.lr / 30,
                                   msg=lambda m: f"{name}: {m}")
    moved = sum(int(((a - b).abs() > cfg.lr / 2).sum())
                for a, b in zip(mine_state.values(), initial.values()))
    assert moved > 100_000  # the step moved far more parameters than that bound could hide


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_after_keep_freed_pages_an_update_reuses_the_pages_of_the_last():
    """glibc's defaults give the pages of an update's large tensors back to the OS, so that each
    update faults in thousands again (6.5 MB activations here); main() keeps them: most warm
    updates fault in none (the heap still grows now and then while it settles: measured, by
    100-3,400 pages in up to 5 of the updates after the first three; without keep_freed_pages every
    update faults in 1,600-19,000)."""
    import resource
    lffds.keep_freed_pages()
    sac, _ = small_sac()
    batch = random_batch(256)
    faults = []
    for _ in range(20):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        sac.update(batch)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    # 16 warm updates: the settling ones cannot reach the median
    assert np.median(faults[4:]) < 100, faults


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


def test_update_touches_each_network_with_its_own_loss(monkeypatch):
    """Each of the update's three backward passes reaches its own network's parameters and no
    other's (a hook on every parameter records the gradients each computes): the entropy loss
    log_alpha alone, the critic loss the critic alone, the actor loss the actor alone (SB3's also
    fills the critic's .grad, which its next step discards); each optimizer steps that network."""
    sac, _ = small_sac()
    names = {p: n for n, p in sac.named_parameters()}
    passes = []  # (optimizer, the parameters its loss's backward reached)
    for p, name in names.items():
        if p.requires_grad:  # the target critic has no gradient, and no hook
            p.register_hook(lambda grad, name=name: passes[-1][1].add(name))
    real_adam_step = lffds.adam_step

    def adam_step(optimizer, loss):
        passes.append((optimizer, set()))
        real_adam_step(optimizer, loss)

    monkeypatch.setattr(lffds, "adam_step", adam_step)
    before = {k: v.clone() for k, v in sac.state_dict().items()}
    sac.update(random_batch())
    own = {"alpha": {"log_alpha"},
           "critic": {n for n in names.values() if n.startswith("critic.")},
           "actor": {n for n in names.values() if n.startswith("actor.")}}
    assert own["critic"] and own["actor"] and not own["critic"] & own["actor"]
    network_of = {optimizer: network for network, optimizer in sac.optimizers().items()}
    assert [network_of[optimizer] for optimizer, _ in passes] == ["alpha", "critic", "actor"]
    for optimizer, reached in passes:  # the parameters reached but not its own, or missed
        network = network_of[optimizer]
        assert reached == own[network], (network, sorted(reached ^ own[network]))
    for network, optimizer in sac.optimizers().items():
        assert {names[p] for group in optimizer.param_groups for p in group["params"]} == (
            own[network])
    after = sac.state_dict()
    changed = lambda prefix: any(not torch.equal(before[k], after[k])
                                 for k in after if k.startswith(prefix))
    assert changed("actor.") and changed("critic.q") and changed("critic.extractor.")
    assert changed("critic_target.") and changed("log_alpha")
    # the critic's heads, frozen for the actor's pass, take gradients again in the next update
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


def load_script(relative):
    """A script of the repository (not a package module) imported from its path, e.g.
    "results/run_cost.py", without writing its bytecode beside it (a __pycache__ in results/)."""
    path = HERE / relative
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    dont_write, sys.dont_write_bytecode = sys.dont_write_bytecode, True
    try:
        spec.loader.exec_module(module)
    finally:
        sys.dont_write_bytecode = dont_write
    return module


def sb3_maker():
    return load_script("tests/make_sb3_reference.py")


@pytest.fixture(params=["lffds", "ds", "flat"])
def sb3_reference(request):
    """SB3's own SAC.train() from our initial weights on real Parking batches
    (tests/make_sb3_reference.py wrote it with stable-baselines3 installed by hand), and our SAC of
    the same seed, as a run starts it."""
    maker = sb3_maker()
    with np.load(maker.data_path(request.param), allow_pickle=False) as f:
        data = dict(f)
    sac, _ = maker.initial_sac(request.param)
    assert maker.weights_sha256(sac) == str(data["initial_sha256"]), \
        "our initial weights changed: remake tests/data with tests/make_sb3_reference.py"
    return maker, data, sac


def sb3_parameters(data, tag):
    n = sum(k.startswith(f"params_{tag}_") for k in data)
    return [torch.from_numpy(data[f"params_{tag}_{i}"]) for i in range(n)]


def test_one_update_is_sb3s_update(sb3_reference):
    """From the same weights, on the same batch, with the same torch seed: SB3's losses and entropy
    coefficient, and its new parameters to float32 rounding, except where the element's gradient
    is itself within rounding of zero: Adam's first step is lr g / (|g| + 1e-8), which for such a
    g follows its rounding. (SB3's data were made on an AMD EPYC: there no element differs; on an
    Intel Xeon 56 of Flat's 1.17M do, each with |g| under 6e-6 of its tensor's largest.)"""
    maker, data, sac = sb3_reference
    initial = maker.trained_parameters(sac)
    torch.manual_seed(int(data["update_seeds"][0]))
    losses = sac.update(maker.batch(data, 0))
    ours = [losses["critic_loss"].item(), losses["actor_loss"].item(), losses["alpha"].item()]
    np.testing.assert_allclose(ours, data["losses"][0], rtol=1e-5)
    mine, theirs = maker.trained_parameters(sac), sb3_parameters(data, "first")
    assert [p.shape for p in mine] == [p.shape for p in theirs]
    off = lambda x, y: ~torch.isclose(x, y, rtol=1e-5, atol=1e-7)
    # one update moves far more than the rounding allowed below
    assert sum(int(off(x, y).sum()) for x, y in zip(initial, theirs)) > 100_000
    # each parameter's gradient of its last loss (update() leaves them), in trained_parameters'
    # order; a float32 sum of the batch's B terms rounds by up to about B eps of their size
    grads = [p.grad for p in (*sac.actor.parameters(), *sac.critic.parameters())]
    rounding = len(data["batches"][0]) * torch.finfo(torch.float32).eps
    ratios = [(tuple(x.shape), float(g[differs].abs().max() / g.abs().max()))
              for x, y, g in zip(mine, theirs, grads) if (differs := off(x, y)).any()]
    beyond = [(shape, ratio) for shape, ratio in ratios if ratio > rounding]
    assert not beyond, ("parameters that differ from SB3's beyond rounding, with a gradient of "
                        f"(shape, |g| / its tensor's largest |g|): {beyond}")


def test_twenty_updates_stay_with_sb3(sb3_reference):
    """Over 20 updates ours stays far closer to SB3 than SB3 stays to itself when only the noise
    differs."""
    maker, data, sac = sb3_reference
    for k, seed in enumerate(data["update_seeds"]):
        torch.manual_seed(int(seed))
        losses = sac.update(maker.batch(data, k))
    np.testing.assert_allclose([losses["critic_loss"].item(), losses["actor_loss"].item(),
                                losses["alpha"].item()], data["losses"][-1], rtol=1e-3)
    apart = maker.distance(maker.trained_parameters(sac), sb3_parameters(data, "last"))
    assert apart < 0.01 * float(data["sb3_vs_sb3_other_noise"]), (
        apart, float(data["sb3_vs_sb3_other_noise"]))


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

def test_evaluation_summary_follows_the_originals_definitions():
    episodes = []
    for speeds, rewards, failure in (([10.0, 20.0, 90.0], [0.1, 0.2, -1.0], True),
                                     ([4.0, 6.0], [0.3, 0.4], False)):
        e = lffds.Episode()
        for i, (v, r) in enumerate(zip(speeds, rewards)):
            e.add(r, {"speed": v, "failure": failure and i == len(speeds) - 1})
        episodes.append(e)
    row = lffds.summarise(7, episodes)
    assert row["return_mean"] == pytest.approx((-0.7 + 0.7) / 2) and row["failure_rate"] == 0.5
    # every step but the last, as the original
    assert row["speed_mean"] == pytest.approx((15.0 + 4.0) / 2)
    assert "collision_rate" not in row  # Highway's split alone


def test_highway_failures_split_into_collisions_and_leaving_the_road():
    """Highway's episodes end on a collision or off the road (highway-env's offroad_terminal):
    the summary splits its failure rate in the two, from the adapter's info at the end of real
    episodes: one driven off the road at full left steering, one into the traffic ahead at full
    throttle, one that does nothing and lasts (truncated short)."""
    episodes = []
    for action, steps in (([0.0, -1.0], 400), ([1.0, 0.0], 400), ([0.0, 0.0], 3)):
        env, e = lffds.make_env("highway"), lffds.Episode()
        env.reset(seed=1)
        for _ in range(steps):
            _, reward, terminated, _, info = env.step(np.array(action, np.float32))
            e.add(reward, info)
            if terminated:
                break
        episodes.append(e)
    ends = [(e.info["crashed"], e.info["offroad"], e.info["failure"]) for e in episodes]
    assert ends == [(False, True, True), (True, False, True), (False, False, False)], ends
    row = lffds.summarise(0, episodes)
    assert (row["collision_rate"], row["offroad_rate"]) == (1 / 3, 1 / 3)
    assert row["collision_rate"] + row["offroad_rate"] == row["failure_rate"]


def test_an_evaluation_episode_does_not_depend_on_the_episodes_beside_it():
    # Matrix products take other code paths, rounding otherwise, for other batch sizes (here
    # below 4 rows), and a closed loop grows last-bit differences: with a batch of the episodes
    # still running, 3 of the 100k-step LFF-DS seed-0 agent's first 4 Parking episodes ended
    # otherwise alone than in one wave (episode 0: 2.52 with a cone hit alone, 3.61 in the
    # campaign's evaluation). Each episode must depend on its seed alone.
    agent, _, _ = lffds.load_agent(HERE / "results" / "parking-100k" / "parking-lffds-s0"
                                   / "agent.pt")
    together = lffds.evaluate(agent, [lffds.make_env("parking") for _ in range(4)], 4, 0, "cpu")
    alone = [lffds.evaluate(agent, [lffds.make_env("parking")], 1, seed, "cpu")
             for seed in range(4)]
    assert [row["returns"] for row in alone] == together["returns"].split()
    assert np.mean([row["failure_rate"] for row in alone]) == together["failure_rate"]


def test_rate_line_at_once_then_every_60_s_at_the_rate_since_the_line_before(monkeypatch,
                                                                           capsys):
    clock = [1000.0]
    monkeypatch.setattr(lffds.time, "time", lambda: clock[0])
    progress = lffds.Progress(total=2000, start=0)
    # a 2 h pause (SIGSTOP) after step 1,000: one line shows it, the next is at 10 steps/s again
    for t, step in ((0.0, 0), (30.0, 300), (61.0, 610), (90.0, 900), (122.0, 1000),
                    (7322.0, 1010), (7383.0, 1620)):
        clock[0] = 1000.0 + t
        progress.show(step, 0.5 if step > 900 else None, 3)
    lines = capsys.readouterr().err.splitlines()
    assert lines[0] == "step 0/2,000 | starting | eval - | episodes 3"
    assert lines[1:] == ["step 610/2,000 | 10.0 steps/s | ETA 2 min | eval - | episodes 3",
                         "step 1,000/2,000 | 6.4 steps/s | ETA 3 min | eval 0.50 | episodes 3",
                         "step 1,010/2,000 | 0.0 steps/s | ETA 11,880 min | eval 0.50 | episodes 3",
                         "step 1,620/2,000 | 10.0 steps/s | ETA 1 min | eval 0.50 | episodes 3"]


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


def refused(args, *words):
    """The CLI refuses `args` with exit code 2 and one line that holds every word."""
    code, _, err = run_cli(*args, check=False)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and all(str(w) in lines[0] for w in words), err


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def eval_steps(run):
    return [int(r["step"]) for r in read_csv(Path(run) / "evals.csv")]


MINI = ["--env", "parking", "--extractor", "ds", "--hidden", "16", "--batch-size", "8",
        "--learning-starts", "20", "--buffer-size", "500", "--eval-every", "50", "--eval-episodes",
        "1", "--threads", "1", "--device", "cpu"]  # with --steps 100: evaluations at 50 and 100


def signal_during_step(monkeypatch, step, signum=signal.SIGINT):
    """Send `signum` to this process during training step `step`, and once more while the
    checkpoint it asks for is written (bytes out, not yet in place: the worst moment)."""
    sent, real_show_progress, real_fsync = [], lffds.Trainer.show_progress, os.fsync

    def show_progress(self):  # the last hook of a step
        if self.learner.step == step:
            sent.append(os.kill(os.getpid(), signum))
        return real_show_progress(self)

    def fsync(fd):
        if len(sent) == 1:
            sent.append(os.kill(os.getpid(), signum))
        return real_fsync(fd)

    monkeypatch.setattr(lffds.Trainer, "show_progress", show_progress)
    monkeypatch.setattr(os, "fsync", fsync)
    return sent


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A finished MINI run of 100 steps; copy it before changing it."""
    out = tmp_path_factory.mktemp("finished") / "run"
    run_cli(*MINI, "--steps", "100", "--out", out)
    return out


def test_each_evaluation_logs_what_it_cost(tmp_path):
    """A line on stderr for every evaluation row, with its episodes, seconds and return, so that
    a run's log splits its time into training and evaluation."""
    _, _, err = run_cli(*MINI, "--steps", "100", "--final-eval-episodes", "2", "--out",
                        tmp_path / "run")
    rows = read_csv(tmp_path / "run" / "evals.csv")
    lines = re.findall(r"evaluation at step ([0-9,]+): (\d+) episodes? in ([0-9.]+) s, "
                       r"return (-?[0-9.]+)\n", err)
    assert [(int(s.replace(",", "")), int(n)) for s, n, _, _ in lines] == [(50, 1), (100, 2)]
    assert [r for *_, r in lines] == [f"{float(row['return_mean']):.2f}" for row in rows]
    assert "1 episode in" in err and "2 episodes in" in err


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory):
    """A MINI run of 100 steps that SIGINT stopped at step 70; copy it before changing it."""
    out = tmp_path_factory.mktemp("stopped") / "run"
    with pytest.MonkeyPatch.context() as mp:
        signal_during_step(mp, 70)
        code, _, err = run_cli(*MINI, "--steps", "100", "--out", out, check=False)
    assert code == 130 and "SIGINT: stopped at step 70" in err, err
    return out


@pytest.mark.slow
def test_train_resume_eval_end_to_end(tmp_path):
    out = str(tmp_path / "run")
    run_cli(*MINI, "--extractor", "lffds", "--eval-episodes", "2", "--steps", "100", "--out", out)
    evals = read_csv(os.path.join(out, "evals.csv"))
    assert [int(r["step"]) for r in evals] == [50, 100]
    assert all(len(r["returns"].split()) == 2 for r in evals)
    assert all(r["dx"] != "" and 0 <= float(r["r_pose"]) <= 1 for r in evals)
    assert read_csv(os.path.join(out, "train.csv"))
    config = json.load(open(os.path.join(out, "config.json")))
    assert config["env"] == "parking" and config["b_cut"] == 30.0 and config["ou"] is False
    state = lffds.load_file(os.path.join(out, "checkpoint.pt"))
    assert state["step"] == 100 and "optimizers" in state and "rng" in state

    run_cli("--steps", "150", "--out", out, "--resume")
    assert eval_steps(out) == [50, 100, 150]
    assert lffds.load_file(os.path.join(out, "checkpoint.pt"))["step"] == 150

    _, stdout, _ = run_cli("--eval", os.path.join(out, "agent.pt"), "--eval-episodes", "2")
    assert "2 episodes" in stdout and "return" in stdout

    # the experiment commands work on this run: report, Fig. 7, a video of an episode
    report_dir = tmp_path / "report"
    _, stdout, _ = run_cli("--report", out, "--out", report_dir, "--n-boot", "2000")
    assert "Table II" in stdout and "Parking" in stdout and "(n=1, 150)" in stdout
    assert (report_dir / "report.md").is_file() and (report_dir / "fig4_return.png").is_file()
    run_cli("--activations", os.path.join(out, "agent.pt"), "--out", tmp_path / "act.png")
    assert (tmp_path / "act.png").stat().st_size > 1000
    gif = tmp_path / "episode.gif"
    run_cli("--eval", os.path.join(out, "agent.pt"), "--eval-episodes", "1", "--video", gif)
    from PIL import Image
    with Image.open(gif) as image:
        assert image.n_frames > 1 and image.size[0] > 100

    # another extractor (or env) cannot resume this run; a fresh run does not overwrite it
    refused(["--out", out, "--resume", "--extractor", "ds"],
            "--extractor (run: 'lffds', now: 'ds')")
    refused([*MINI, "--out", out], "holds a run", "--resume")


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_training_with_a_checkpoint_that_resumes(tmp_path, monkeypatch, signum):
    out, handlers = (tmp_path / "run",
                     [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)])
    sent = signal_during_step(monkeypatch, 70, signum)
    code, _, err = run_cli(*MINI, "--steps", "100", "--out", out, check=False)
    assert len(sent) == 2  # the second signal came while the checkpoint was written
    assert code == 130 and f"{signal.Signals(signum).name}: stopped at step 70;" in err
    assert (f"saved {out / 'checkpoint.pt'}; continue with: python lffds.py --resume --out {out}"
            in err)
    assert lffds.load_file(out / "checkpoint.pt")["step"] == 70
    assert (not list(out.glob("*.tmp")) and not (out / "agent.pt").exists()
            and not (out / "lock").exists())
    assert [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)] == handlers
    run_cli("--resume", "--out", out)
    assert eval_steps(out) == [50, 100] and lffds.load_file(out / "agent.pt")["step"] == 100


@pytest.mark.slow
@pytest.mark.parametrize("at", [50, 100])  # a periodic evaluation, the final one
def test_an_evaluation_cut_short_is_redone_on_resume(tmp_path, monkeypatch, at):
    out, real = tmp_path / "run", lffds.evaluate

    def evaluate(*args, **kwargs):
        if kwargs.get("step", args[5] if len(args) > 5 else 0) == at:
            monkeypatch.setattr(lffds, "evaluate", real)
            os.kill(os.getpid(), signal.SIGINT)
        return real(*args, **kwargs)

    monkeypatch.setattr(lffds, "evaluate", evaluate)
    code, _, err = run_cli(*MINI, "--steps", "100", "--out", out, check=False)
    assert code == 130 and f"stopped at step {at}, its evaluation is redone on resume" in err
    assert eval_steps(out) == [50, 100][:[50, 100].index(at)] and not (out / "agent.pt").exists()
    run_cli("--resume", "--out", out)
    assert eval_steps(out) == [50, 100] and lffds.load_file(out / "agent.pt")["step"] == 100


@pytest.mark.slow
def test_sigkill_leaves_a_run_that_resumes(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, lffds.__file__, *MINI, "--steps", "100000",
                             "--eval-every", "100000", "--checkpoint-every", "1", "--out",
                             str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    train, deadline = out / "train.csv", time.time() + 60
    try:  # killed as the first episode ends, while its checkpoint is written
        while time.time() < deadline and not (train.is_file()
                                              and lffds.csv_records(train, lffds.TRAIN_HEADER)):
            time.sleep(0.01)
    finally:
        proc.kill()
        proc.wait()
    step = lffds.load_file(out / "checkpoint.pt")["step"]
    run_cli("--resume", "--out", out, "--steps", step + 20)
    rows = read_csv(out / "train.csv")
    assert [int(r["step"]) for r in rows] == sorted({int(r["step"]) for r in rows})
    assert lffds.load_file(out / "agent.pt")["step"] == step + 20


def test_resume_alone_continues_with_the_saved_settings(tmp_path, finished_run, monkeypatch):
    out = tmp_path / "run"
    shutil.copytree(finished_run, out)
    files = {p.name: p.read_bytes() for p in out.iterdir()}
    _, _, err = run_cli("--resume", "--out", out, "--batch-size", "8")  # a setting given again
    assert ("is finished: 100 steps" in err
            and {p.name: p.read_bytes() for p in out.iterdir()} == files)
    refused(["--resume", "--out", out, "--lr", "1e-3", "--extractor", "lffds"],
            f"--lr (run: {lffds.Config().lr!r}, now: 0.001)",
            "--extractor (run: 'ds', now: 'lffds')")
    refused(["--resume", "--out", out, "--steps", "60"], "steps=60", "at step 100")
    refused(["--resume", "--out", out / "agent.pt"], "checkpoint.pt: cannot be read")

    updates, real = [], lffds.SAC.update
    monkeypatch.setattr(lffds.SAC, "update",
                        lambda self, batch: updates.append(1) or real(self, batch))
    _, _, err = run_cli("--resume", "--out", out, "--steps", "150")
    # no buffer saved: steps 101-120 refill it with random actions, 121-150 update
    assert "20 steps of random actions refill it" in err and len(updates) == 30
    assert json.loads((out / "config.json").read_text())["steps"] == 150
    assert lffds.load_file(out / "checkpoint.pt")["config"]["hidden"] == [16]  # MINI's, kept
    assert eval_steps(out) == [50, 100, 150] and lffds.load_file(out / "agent.pt")["step"] == 150


@pytest.mark.slow
def test_resume_with_the_buffer_from_an_episode_end_is_exact(tmp_path, monkeypatch):
    """A run resumed from a checkpoint at an episode end, with another checkpoint cadence, goes on
    as if never stopped, and a run's checkpoints do not change its training: a run checkpointing
    at every episode end, and one resumed from its first checkpoint with --checkpoint-every 2000
    (results/campaign.sh's cadence since 2026-12-25), equal a run of the default 10k cadence that
    wrote none before its end."""
    a, b, c, first, real = tmp_path / "a", tmp_path / "b", tmp_path / "c", [], lffds.save_atomic

    def save_atomic(state, path, kind):  # keeps the first checkpoint at an episode end
        real(state, path, kind)
        if kind == "lffds-checkpoint" and 0 < state["step"] < 150 and not first:
            first.append(Path(path).read_bytes())

    monkeypatch.setattr(lffds, "save_atomic", save_atomic)
    run_cli(*MINI, "--steps", "150", "--save-buffer", "--checkpoint-every", "1", "--out", a)
    monkeypatch.undo()
    assert first, "no episode ended in 150 steps"
    b.mkdir()
    (b / "checkpoint.pt").write_bytes(first[0])
    for name in ("config.json", "evals.csv", "train.csv"):
        shutil.copy(a / name, b / name)
    run_cli("--resume", "--out", b, "--checkpoint-every", "2000")
    assert json.loads((b / "config.json").read_text())["checkpoint_every"] == 2000
    run_cli(*MINI, "--steps", "150", "--save-buffer", "--out", c)
    model_c = lffds.load_file(c / "agent.pt")["model"]
    for run in (a, b):
        assert (run / "evals.csv").read_text() == (c / "evals.csv").read_text(), run
        assert (run / "train.csv").read_text() == (c / "train.csv").read_text(), run
        model = lffds.load_file(run / "agent.pt")["model"]
        assert all(torch.equal(model[k], model_c[k]) for k in model_c), run


def test_a_mid_episode_checkpoint_joins_no_two_episodes(tmp_path, monkeypatch):
    out = tmp_path / "run"
    signal_during_step(monkeypatch, 30)
    run_cli(*MINI, "--steps", "100", "--save-buffer", "--out", out, check=False)
    before = lffds.load_file(out / "checkpoint.pt")["buffer"]
    assert not before["episode_start"]
    end = before["pos"]  # the slot of the interrupted episode's last observation
    run_cli("--resume", "--out", out, "--steps", "40")
    after = lffds.load_file(out / "checkpoint.pt")["buffer"]["data"]
    for key, data in before["data"].items():  # the stored episode is kept as it was ...
        assert torch.equal(after[key][:end + 1], data[:end + 1]), key
    # ... and ends there: no transition from its last slot, the new episode in the next one
    assert after["valid"][end - 1] and not after["valid"][end] and after["valid"][end + 1]


def test_config_json_records_the_commit_torch_and_hardware_of_the_start(tmp_path, finished_run,
                                                                        monkeypatch):
    def git(*args):
        return subprocess.run(["git", "-C", HERE, *args], capture_output=True, text=True,
                              check=True).stdout.strip()

    config = json.loads((finished_run / "config.json").read_text())
    try:
        dirty = git("status", "--porcelain", "--", "lffds.py", "parking.py", "countryroad.py")
        commit = git("rev-parse", "HEAD") + "-dirty" * bool(dirty)
    except (OSError, subprocess.CalledProcessError):  # the suite runs outside a git checkout
        commit = None
    assert config["commit"] == commit
    assert config["torch"] == torch.__version__ and config["hardware"].startswith("cpu: ")
    assert (set(config) == {*lffds.SETTINGS, "commit", "torch", "hardware"}
            and config["device"] in lffds.DEVICES)
    run = tmp_path / "run"  # resumed by other code: the commit of the start is kept, with a note
    shutil.copytree(finished_run, run)
    (run / "config.json").write_text(json.dumps({**config, "commit": "0123abc"}))
    _, _, err = run_cli("--resume", "--out", run, "--steps", "150")
    assert (f"the run started at commit 0123abc and goes on at {config['commit']}; config.json "
            "keeps the first" in err)
    kept = {**config, "commit": "0123abc", "steps": 150, "out": str(run)}
    assert json.loads((run / "config.json").read_text()) == kept
    assert "(n=1, 150)" in run_cli("--report", run, "--out", tmp_path / "report", "--n-boot",
                                   "100")[1]

    def no_git(*args, **kwargs):
        raise FileNotFoundError("git")

    monkeypatch.setattr(subprocess, "run", no_git)
    assert lffds.provenance(torch.device("cpu"))["commit"] is None


def test_the_hardware_names_the_cpu_family_and_model_that_one_model_name_hides(tmp_path):
    """Linux names CPUs of several generations "AMD EPYC" alike (our machines: Zen 2 to Zen 5):
    config.json tells them apart by the first processor's family and model, a later processor's
    block aside."""
    def block(processor, family, model):
        return (f"processor\t: {processor}\nvendor_id\t: AuthenticAMD\ncpu family\t: {family}\n"
                f"model\t\t: {model}\nmodel name\t: AMD EPYC\n\n")

    def cpuinfo(family, model):  # a second processor of another family and model, not read
        path = tmp_path / f"cpuinfo-{family}"
        path.write_text(block(0, family, model) + block(1, 99, 99))
        return lffds.cpu_name(path)

    capability = torch.backends.cpu.get_cpu_capability()
    assert cpuinfo(25, 1) == f"AMD EPYC, family 25 model 1, torch {capability}"
    assert cpuinfo(26, 2) == f"AMD EPYC, family 26 model 2, torch {capability}"
    (tmp_path / "bare").write_text("model name\t: Some CPU\n")  # no family: the name alone
    assert lffds.cpu_name(tmp_path / "bare") == f"Some CPU, torch {capability}"
    missing = lffds.cpu_name(tmp_path / "none")  # not Linux: what platform says
    assert missing.endswith(f", torch {capability}") and len(missing) > len(capability) + 8


def test_a_new_run_never_replaces_a_folder_that_holds_run_files(tmp_path):
    for name in lffds.RunFolder.FILES:
        folder = tmp_path / name
        folder.mkdir()
        (folder / name).write_text("kept")
        refused([*MINI, "--steps", "100", "--out", folder], f"{folder} holds a run ({name})")
        assert ([p.name for p in folder.iterdir()] == [name]
                and (folder / name).read_text() == "kept")


def hashes(folder):
    """{name: SHA-256} of every file in `folder`."""
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in Path(folder).iterdir()}


def test_a_run_folder_in_use_is_refused_and_a_stale_lock_taken_over(tmp_path, finished_run,
                                                                    monkeypatch):
    run, fresh = tmp_path / "run", tmp_path / "fresh"
    shutil.copytree(finished_run, run)
    files = hashes(run)
    for pid, host in ((os.getppid(), socket.gethostname()), (os.getpid() + 1, "another-host")):
        (run / "lock").write_text(f"{pid} {host}\n")
        refused(["--resume", "--out", run, "--steps", "150"],
                f"{run / 'lock'}: the folder is in use by PID {pid} on {host}")
        refused([*MINI, "--steps", "100", "--out", run], f"in use by PID {pid}")
        assert hashes(run) == {**files, "lock": hashes(run)["lock"]}
    fresh.mkdir()
    (fresh / "lock").write_text(f"{os.getppid()} {socket.gethostname()}\n")
    refused([*MINI, "--steps", "100", "--out", fresh], "in use by PID")
    assert [p.name for p in fresh.iterdir()] == ["lock"]

    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()  # a run killed by SIGKILL leaves its lock behind
    (run / "lock").write_text(f"{ended.pid} {socket.gethostname()}\n")
    _, _, err = run_cli("--resume", "--out", run)
    assert f"{run / 'lock'}: taking over the lock of PID {ended.pid}, which has ended" in err
    assert "is finished" in err and hashes(run) == files  # no lock is left behind
    identity = lffds._process_identity(os.getppid())
    # where /proc tells: the holder is the PID of the same boot and start time, not a PID
    # reused since
    if identity:
        (run / "lock").write_text(f"{os.getppid()} {socket.gethostname()} {identity}\n")
        refused(["--resume", "--out", run], f"in use by PID {os.getppid()}")
        (run / "lock").write_text(f"{os.getppid()} {socket.gethostname()} "
                                  f"{identity.split(':')[0]}:1\n")
        _, _, err = run_cli("--resume", "--out", run)
        assert f"taking over the lock of PID {os.getppid()}" in err and hashes(run) == files
    refused([*MINI, "--steps", "100", "--env-kw", "no_such_key=1", "--out", tmp_path / "a" / "b"],
            "no_such_key")
    assert not (tmp_path / "a").exists()  # a refused new run leaves no folder

    replaced = []  # temporary files are named for their process
    monkeypatch.setattr(os, "replace", lambda src, dst: replaced.append(src))
    lffds.write_atomic(str(tmp_path / "x"), b"x")
    assert replaced == [f"{tmp_path / 'x'}.{os.getpid()}.tmp"]


@pytest.mark.slow
def test_a_second_process_on_a_training_run_is_refused(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, lffds.__file__, *MINI, "--steps", "100000",
                             "--eval-every", "100000", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    try:
        while time.time() < deadline and not (out / "train.csv").is_file():
            time.sleep(0.01)
        for args in ([*MINI, "--steps", "100", "--seed", "1"], ["--resume"],
                     ["--resume", "--steps", "200000"]):
            refused([*args, "--out", out], f"in use by PID {proc.pid} on {socket.gethostname()}")
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "SIGTERM: stopped at step" in err, err
    assert not (out / "lock").exists() and not list(out.glob("*.tmp"))
    # the refused seed-1 run wrote nothing
    assert json.loads((out / "config.json").read_text())["seed"] == 0


class RunsCode:
    """Pickles as a call of os.system: loading it must not run it."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_a_file_of_another_lffds_version_is_refused_by_name(tmp_path):
    """A whole file whose settings this version does not know: one line naming it, for --eval and
    --resume."""
    state = {key: 0 for key in lffds.FILE_KEYS["lffds-checkpoint"]}
    state.update(action_dim=2, last_eval=None,
                 config={"env": "parking", "a_setting_of_another_version": 1})
    lffds.save_atomic(state, str(tmp_path / "agent.pt"), "lffds-agent")
    refused(["--eval", tmp_path / "agent.pt"], "agent.pt: not the settings of this lffds version")
    lffds.save_atomic(state, str(tmp_path / "checkpoint.pt"), "lffds-checkpoint")
    refused(["--resume", "--out", tmp_path],
            "checkpoint.pt: not the settings of this lffds version")


def test_a_checkpoint_of_another_run_is_refused_by_name_and_changes_nothing(tmp_path,
                                                                            finished_run):
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    state, original = lffds.load_file(run / "checkpoint.pt"), (run / "checkpoint.pt").read_bytes()
    # a Country Road checkpoint of another seed copied into this Parking folder
    lffds.save_atomic({**state, "config": {**state["config"], "env": "countryroad", "seed": 3,
                                           "steps": 300}},
                      str(run / "checkpoint.pt"), "lffds-checkpoint")
    foreign = hashes(run)
    refused(["--resume", "--out", run, "--steps", "150"],
            f"{run / 'checkpoint.pt'} is not the checkpoint of the run in {run / 'config.json'}: "
            "env (checkpoint: 'countryroad', config.json: 'parking'), seed (checkpoint: 3, "
            "config.json: 0)")  # steps may differ: a resume with --steps changes it
    assert hashes(run) == foreign
    (run / "checkpoint.pt").write_bytes(original)
    text = (run / "config.json").read_text()
    for changed, words in ((text.replace('"lr": 0.0003', '"lr": 1.0'),
                            "lr (checkpoint: 0.0003, config.json: 1.0)"),
                           (text[:-20], f"{run / 'config.json'}: not a run's settings")):
        (run / "config.json").write_text(changed)
        files = hashes(run)
        refused(["--resume", "--out", run, "--steps", "150"], words)
        assert hashes(run) == files
    (run / "config.json").write_text(text)
    run_cli("--resume", "--out", run, "--steps", "150")  # the matching pair resumes
    assert eval_steps(run) == [50, 100, 150]


def test_a_file_of_foreign_contents_is_refused_by_name(tmp_path, finished_run):
    agent, run = lffds.load_file(finished_run / "agent.pt"), tmp_path / "run"
    shutil.copytree(finished_run, run)
    checkpoint = lffds.load_file(run / "checkpoint.pt")
    weights = dict(agent["model"])
    weights.pop(next(iter(weights)))
    whole = "not a whole lffds-agent file: config"
    cases = {"list.pt": ([1, 2], whole),
             "no_config.pt": ({k: v for k, v in agent.items() if k != "config"}, whole),
             "no_weight.pt": ({**agent, "model": weights},
                              "its weights do not fit its settings (Error(s) in loading")}
    for name, (state, words) in cases.items():
        lffds.save_atomic(state, str(tmp_path / name), "lffds-agent")
        refused(["--eval", tmp_path / name], f"{tmp_path / name}: {words}")
    files = hashes(run)
    for state, words in (({**checkpoint, "model": weights}, "its weights do not fit"),
                         ({**checkpoint, "optimizers": {}},
                          "its optimiser, buffer or RNG state does not fit"),
                         ({k: v for k, v in checkpoint.items() if k != "rng"},
                          "not a whole lffds-checkpoint file")):
        lffds.save_atomic(state, str(run / "checkpoint.pt"), "lffds-checkpoint")
        changed = hashes(run)
        refused(["--resume", "--out", run, "--steps", "150"], f"{run / 'checkpoint.pt'}: {words}")
        assert hashes(run) == changed != files


def test_every_file_is_verified_before_it_is_loaded(tmp_path, finished_run):
    good = (finished_run / "agent.pt").read_bytes()
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0xFF
    code, foreign = io.BytesIO(), io.BytesIO()
    torch.save(RunsCode(tmp_path / "ran"), code)
    torch.save({"weights": torch.zeros(2)}, foreign)
    code = code.getvalue()  # behind a header that is right for it
    header = {"format": "lffds-agent", "bytes": len(code),
              "sha256": hashlib.sha256(code).hexdigest()}
    broken = "truncated or corrupted"
    cases = {"flipped.pt": (bytes(flipped), broken), "cut.pt": (good[:-4096], broken),
             "empty.pt": (b"", "not an lffds"), "foreign.pt": (foreign.getvalue(), "not an lffds"),
             "random.pt": (np.random.default_rng(0).bytes(4096), "not an lffds"),
             "config.json": ((finished_run / "config.json").read_bytes(), "not an lffds"),
             "code.pt": (json.dumps(header).encode() + b"\n" + code, "not loadable as weights")}
    for name, (data, words) in cases.items():
        (tmp_path / name).write_bytes(data)
        refused(["--eval", tmp_path / name], f"{tmp_path / name}: {words}")
    assert not (tmp_path / "ran").exists()
    (tmp_path / "folder.pt").mkdir()
    refused(["--eval", tmp_path / "folder.pt"], "folder.pt: cannot be read (Is a directory)")
    refused(["--activations", tmp_path / "flipped.pt"], "flipped.pt: truncated or corrupted")
    run = tmp_path / "run"  # --resume: the checkpoint is checked, and must be one
    shutil.copytree(finished_run, run)
    shutil.copy(run / "agent.pt", run / "checkpoint.pt")
    refused(["--resume", "--out", run],
            "checkpoint.pt: an lffds-agent file, expected lffds-checkpoint")
    checkpoint = bytearray((finished_run / "checkpoint.pt").read_bytes())
    checkpoint[-1000] ^= 0x01
    (run / "checkpoint.pt").write_bytes(bytes(checkpoint))
    refused(["--resume", "--out", run], "checkpoint.pt: truncated or corrupted")


@pytest.mark.slow
def test_path_errors_are_one_line(tmp_path, finished_run):
    (tmp_path / "file").write_text("x")
    agent = finished_run / "agent.pt"
    refused([*MINI, "--out", tmp_path / "file"], "File exists", tmp_path / "file")
    refused(["--eval", agent, "--video", tmp_path / "no" / "x.gif"], tmp_path / "no" / "x.gif")
    refused(["--activations", agent, "--out", tmp_path / "no" / "a.png"],
            tmp_path / "no" / "a.png")
    refused(["--report", tmp_path / "none"], tmp_path / "none")


def test_non_finite_values_stop_training_and_name_the_likely_setting(tmp_path, monkeypatch):
    real, updates = lffds.SAC.update, []

    def update(self, batch):  # the networks diverge at the 10th update
        updates.append(1)
        if len(updates) == 10:
            with torch.no_grad():
                for p in self.actor.parameters():
                    p.fill_(math.nan)
        return real(self, batch)

    monkeypatch.setattr(lffds.SAC, "update", update)
    code, _, err = run_cli(*MINI, "--steps", "100", "--b-cut", "20", "--init-alpha", "0.5", "--lr",
                           "1e-3", "--out", tmp_path / "a", check=False)
    assert code == 1 and "non-finite action at step 30" in err
    assert "b_cut=20, init_alpha=0.5, lr=0.001" in err and "checkpoint.pt keeps step 0" in err
    state = lffds.load_file(tmp_path / "a" / "checkpoint.pt")
    assert all(torch.isfinite(v).all() for v in state["model"].values())
    monkeypatch.undo()

    # a poisoned state is never saved: the checkpoint on disk stays the last good one
    trainer = lffds.Trainer(lffds.Config(env="parking", extractor="ds", hidden=(16,),
                                         buffer_size=500, eval_episodes=1, device="cpu",
                                         out=str(tmp_path / "b")))
    saved = (tmp_path / "b" / "checkpoint.pt").read_bytes()
    with torch.no_grad():
        next(trainer.learner.agent.critic.parameters()).fill_(math.inf)
    with pytest.raises(FloatingPointError, match="non-finite loss or weight.*keeps step 0"):
        trainer.save()
    assert (tmp_path / "b" / "checkpoint.pt").read_bytes() == saved

    real_step = parking.ParkingEnv.step

    def step(self, action):
        obs, *rest = real_step(self, action)
        return ({k: np.full_like(v, np.nan) for k, v in obs.items()}, *rest)

    monkeypatch.setattr(parking.ParkingEnv, "step", step)
    code, _, err = run_cli(*MINI, "--steps", "100", "--out", tmp_path / "c", check=False)
    assert code == 1 and "non-finite observation or reward at step 0" in err and "env_kw" in err


def test_eval_honours_eval_seed_env_kw_and_env(finished_run, capsys):
    agent = finished_run / "agent.pt"
    rows = [lffds.main(["--eval", str(agent), "--eval-episodes", "2", "--eval-seed", str(seed)])
            for seed in (5, 5, 6)]
    assert rows[0]["returns"] == rows[1]["returns"] != rows[2]["returns"]
    assert "2 episodes from seed 6" in capsys.readouterr().out
    # reaches the env
    refused(["--eval", agent, "--env-kw", "no_such_keyword=1"], "no_such_keyword")
    refused(["--eval", agent, "--env", "highway"], "holds a parking agent", "--env highway")
    refused(["--eval", agent, "--eval-seed", "-1"], "eval_seed=-1")
    refused(["--eval", agent, "--render", "--video", "x.gif"], "--render and --video")


def test_an_evaluation_with_a_non_finite_return_fails_naming_the_likely_setting(finished_run,
                                                                                monkeypatch):
    """`--eval countryroad-lffds-actor.pt --env-kw dt=1e6` printed `return nan +- nan` and exited
    0 (issue 57). Such a run now stops in the env (the first state its physics cannot keep finite,
    naming dt, exit 1, as training does), and an evaluation whose return is not finite for any
    other reason fails as well, one line naming the env's settings, with no result printed."""
    actor = HERE / "results" / "countryroad-100k" / "countryroad-lffds-actor.pt"
    code, out, err = run_cli("--eval", actor, "--eval-episodes", "1", "--env-kw", "dt=1e6",
                             check=False)
    assert code == 1 and len(err.strip().splitlines()) == 1 and "dt=1000000.0" in err, err
    assert out == ""
    real_step = parking.ParkingEnv.step

    def step(self, action):  # a NaN reward, whatever the keywords
        obs, _, *rest = real_step(self, action)
        return (obs, math.nan, *rest)

    monkeypatch.setattr(parking.ParkingEnv, "step", step)
    code, out, err = run_cli("--eval", finished_run / "agent.pt", "--eval-episodes", "2",
                             "--env-kw", "x_max=40", check=False)
    assert code == 1 and len(err.strip().splitlines()) == 1, err
    assert "non-finite return_mean" in err and "env_kw ['x_max=40']" in err and out == ""


def test_env_keywords_and_output_paths_are_refused_naming_the_option_and_what_it_takes(
        finished_run, tmp_path):
    """Four messages that did not say what was wrong (issue 57): a keyword of another env ended
    in `ParkingEnv.__init__() got an unexpected keyword argument`, mass=1e-300 in `math domain
    error`, --export-actor into a missing folder named its temporary file, and --report --out
    FILE said `[Errno 17] File exists`."""
    agent = finished_run / "agent.pt"
    refused(["--eval", agent, "--env-kw", "left_first=true"],
            "env_kw='left_first' is not accepted: expected a keyword of parking, one of x_max, "
            "y_max, c, ")
    refused(["--eval", agent, "--env-kw", "mass=1e-300"],
            "mass=1e-300", "expected a car whose speed stays a float32 number")
    missing = tmp_path / "no" / "actor.pt"
    refused(["--export-actor", agent, "--out", missing],
            f"out='{missing}' is not accepted: expected a file in a folder that exists and can "
            f"be written ({missing.parent})")
    (tmp_path / "file").write_text("kept")
    refused(["--report", tmp_path, "--out", tmp_path / "file"],
            f"out='{tmp_path / 'file'}' is not accepted: expected a folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_an_exported_actor_evaluates_as_its_agent_and_is_a_fraction_of_its_size(finished_run,
                                                                                tmp_path):
    agent, actor = finished_run / "agent.pt", tmp_path / "actor.pt"
    run_cli("--export-actor", agent, "--out", actor)
    assert (lffds.load_file(actor)["actor"].keys()
            == lffds.load_agent(agent)[0].actor.state_dict().keys())
    assert actor.stat().st_size < 0.5 * agent.stat().st_size
    rows = [lffds.main(["--eval", str(path), "--eval-episodes", "3"]) for path in (agent, actor)]
    assert rows[0]["returns"] == rows[1]["returns"]
    # never overwrites
    refused(["--export-actor", agent, "--out", actor], "out=", "no file is yet")
    refused(["--export-actor", actor, "--out", tmp_path / "again.pt"], "an lffds-actor file")
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    shutil.copy(actor, run / "checkpoint.pt")
    refused(["--resume", "--out", run, "--steps", "150"],
            "an lffds-actor file, expected lffds-checkpoint")


def test_eval_checks_the_video_path_before_the_evaluation(finished_run, tmp_path, monkeypatch):
    monkeypatch.setattr(lffds, "evaluate", lambda *args, **kwargs: pytest.fail("evaluated"))
    agent = finished_run / "agent.pt"
    refused(["--eval", agent, "--video", tmp_path / "x.mp4"],
            "x.mp4' is not accepted: expected a path ending in .gif")
    refused(["--eval", agent, "--video", tmp_path / "no" / "x.gif"],
            f"a folder that exists and can be written ({tmp_path / 'no'})")
    (tmp_path / "dir.gif").mkdir()
    refused(["--eval", agent, "--video", tmp_path / "dir.gif"], "expected a file, not a folder")
    if os.path.isdir("/proc"):  # a folder that exists and passes os.access, but takes no new file
        refused(["--eval", agent, "--video", "/proc/v.gif"],
                "video='/proc/v.gif' is not accepted: expected a file in a folder that exists and "
                "can be written (/proc)")


def test_activations_draws_every_agent_given(finished_run, tmp_path, monkeypatch):
    """One panel per agent given, in their order, each showing that agent's own item encoder, as
    read back from the PNG: a panel holds the colour of the strongest of phi's first 20 features
    (tab20) times its magnitude over the panel's largest, for one left cone at each position,
    x forward up and y (left) to the left. An agent given twice gets a panel each time."""
    from matplotlib import colormaps
    from matplotlib.image import imread

    agent = finished_run / "agent.pt"
    shipped = HERE / "results" / "parking-100k" / "parking-lffds-actor.pt"
    drawn = []
    real_plot = lffds.plot_activations

    def plot_activations(grids, extent, out_png):
        drawn.append(real_plot(grids, extent, out_png))
        return drawn[-1]

    monkeypatch.setattr(lffds, "plot_activations", plot_activations)
    out = tmp_path / "fig7.png"
    _, stdout, _ = run_cli("--activations", agent, shipped, agent, "--out", out)
    labels = ["DS (seed 0)", "LFF-DS (seed 2)", "DS (seed 0) #3"]
    assert stdout == f"{out}: item-encoder activations of {', '.join(labels)}\n"
    (fig,) = drawn
    png = imread(out)[..., :3]  # (H, W, 3) in [0, 1], top row first
    height, width = png.shape[:2]
    assert (width, height) == tuple(round(120 * v) for v in fig.get_size_inches())  # 120 dpi
    panels = [ax for ax in fig.axes if ax.get_images()]  # the colour bar holds no image
    assert [ax.get_title() for ax in panels] == labels
    x_min, x_max, y_min, y_max = ENV_FACTS["parking"].box

    def features(xy):  # one left cone at (x, y) m
        return np.c_[xy / (x_max, y_max), np.ones(len(xy)), np.zeros(len(xy))]

    def agreement(crop, picture):
        """The share of a panel's pixels (its frame left out) within 0.05 of the picture's colour
        at their point: picture [i, j] at (x_i, y_j), the PNG's rows down x, its columns right
        to left along y."""
        rows, columns = (((np.arange(n) + 0.5) * len(picture) / n).astype(int)
                         for n in crop.shape[:2])
        expected = picture[::-1, ::-1][rows][:, columns]
        return (np.abs(crop - expected).max(-1) < 0.05)[3:-3, 3:-3].mean()

    crops, pictures = [], []
    for ax, path in zip(panels, [agent, shipped, agent]):
        phi = lffds.load_agent(path)[0].actor.extractor.phi
        index, magnitude = activation_grid(phi, features, (x_min, x_max, y_min, y_max))
        assert index.max() < 20
        pictures.append(colormaps["tab20"](index)[..., :3]
                        * (magnitude / magnitude.max())[..., None])
        x0, y0, x1, y1 = ax.get_position().extents  # figure fractions, y up
        crops.append(png[round((1 - y1) * height):round((1 - y0) * height),
                         round(x0 * width):round(x1 * width)])
        assert crops[-1][3:-3, 3:-3].std() > 0.05  # not blank
    # each panel shows its agent's grid, but at the cells' edges and under the two arrows at the
    # origin (98-99.5 % of the pixels here, 41-78 % in any other orientation), not another's
    assert [agreement(c, p) > 0.95 for c, p in zip(crops, pictures)] == [True] * 3
    assert agreement(crops[1], pictures[0]) < 0.9 and agreement(crops[0], pictures[1]) < 0.9


def test_activations_write_where_they_say_or_refuse_before_the_work(finished_run, tmp_path,
                                                                    monkeypatch):
    """--out DIR (a folder) said it wrote DIR and wrote DIR.png."""
    agent = finished_run / "agent.pt"
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder.png").mkdir()
    real_load_agent = lffds.load_agent
    monkeypatch.setattr(lffds, "load_agent", lambda *args, **kwargs: pytest.fail("loaded"))
    for out, words in (("folder", "a path ending in .eps, .gif"),
                       ("folder.png", "expected a file, not a folder"),
                       ("no/fig.png",
                        f"a file in a folder that exists and can be written ({tmp_path / 'no'})")):
        refused(["--activations", agent, "--out", tmp_path / out],
                f"out='{tmp_path / out}' is not accepted", words)
    monkeypatch.setattr(lffds, "load_agent", real_load_agent)
    _, stdout, _ = run_cli("--activations", agent, "--out", tmp_path / "fig7.pdf")
    assert (stdout.startswith(f"{tmp_path / 'fig7.pdf'}: ")
            and (tmp_path / "fig7.pdf").read_bytes()[:4] == b"%PDF")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig7.pdf", "folder", "folder.png"]


def test_video_and_activations_refuse_a_file_that_exists_before_the_work(finished_run, tmp_path,
                                                                         monkeypatch):
    """A signal during `--video keep.gif` left the keep.gif that was there at 0 bytes (issue 57):
    an output file that exists is refused before the agent is loaded, as --export-actor refuses
    one, and keeps its bytes."""
    agent = finished_run / "agent.pt"
    monkeypatch.setattr(lffds, "load_agent", lambda *args, **kwargs: pytest.fail("loaded"))
    for args, kept in ((["--eval", agent, "--eval-episodes", "1", "--video"], "keep.gif"),
                       (["--activations", agent, "--out"], "keep.png")):
        (tmp_path / kept).write_text("precious")
        refused([*args, tmp_path / kept],
                f"='{tmp_path / kept}' is not accepted: expected a path where no file is yet")
        assert (tmp_path / kept).read_text() == "precious"


def test_a_signal_while_the_video_or_a_figure_is_written_leaves_no_file(finished_run, tmp_path,
                                                                         monkeypatch):
    """A signal during `--video keep.gif` left a torn file (issue 57). The GIF, --activations'
    figure, the report's figures and countryroad.py's tracks are encoded in memory, then written
    whole or not at all (write_atomic): here each encoder writes half its bytes where it is asked
    to and is cut short (SIGINT through the command line, an error in a direct call), and no file
    is left, neither at the path nor as a temporary one beside it."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from PIL import Image

    def cut_short(encode, stop):  # encode, write half of the bytes to the target, then stop()
        @functools.wraps(encode)  # its signature: matplotlib passes only the keywords it names
        def encoder(obj, target, *args, **kwargs):
            whole = io.BytesIO()
            encode(obj, whole, *args, **kwargs)
            half = whole.getvalue()[:len(whole.getvalue()) // 2]
            if hasattr(target, "write"):
                target.write(half)
            else:  # a path (matplotlib's savefig to a file name)
                Path(target).write_bytes(half)
            stop()
        return encoder

    def sigint():
        os.kill(os.getpid(), signal.SIGINT)

    def error():
        raise RuntimeError("cut short")

    agent, out, real_png = finished_run / "agent.pt", tmp_path / "out", FigureCanvasAgg.print_png
    out.mkdir()
    Image.init()  # registers the encoders, GIF's among them
    monkeypatch.setitem(Image.SAVE_ALL, "GIF", cut_short(Image.SAVE_ALL["GIF"], sigint))
    monkeypatch.setattr(FigureCanvasAgg, "print_png", cut_short(real_png, sigint))
    for args in (["--eval", agent, "--eval-episodes", "1", "--video", out / "keep.gif"],
                 ["--activations", agent, "--out", out / "fig7.png"]):
        code, _, err = run_cli(*args, check=False)
        assert code == 130, err
    monkeypatch.setattr(FigureCanvasAgg, "print_png", cut_short(real_png, error))
    write_run(tmp_path / "runs", "lffds_0", "parking", "lffds", 0, {100: 1.0, 200: 2.0})
    with pytest.raises(RuntimeError, match="cut short"):
        report([tmp_path / "runs"], out, n_boot=10)
    with pytest.raises(RuntimeError, match="cut short"):
        countryroad.plot_tracks(1, out / "tracks.png")
    assert sorted(p.name for p in out.iterdir()) == []


def test_torn_and_blank_csv_rows_break_neither_resume_nor_report(tmp_path, stopped_run):
    out = tmp_path / "run"
    shutil.copytree(stopped_run, out)
    with open(out / "evals.csv", "a") as f:  # a blank line, then a row torn by a kill
        f.write("\n60,1,0.5")
    with open(out / "train.csv", "a") as f:
        f.write("\n\n60,3")
    _, stdout, _ = run_cli("--report", out, "--out", tmp_path / "report", "--n-boot", "100")
    assert "(n=1, 50)" in stdout
    run_cli("--resume", "--out", out)
    assert eval_steps(out) == [50, 100]
    assert all(len(row) == 5 for row in csv.reader(open(out / "train.csv", newline="")))


def test_options_of_another_command_and_two_commands_are_refused():
    for args, words in ((["--video", "x.gif"], "--video: not an option of training"),
                        (["--render"], "--render: not an option of training"),
                        (["--n-boot", "10", "--steps", "5"],
                         "--n-boot: not an option of training"),
                        (["--report", "runs", "--lr", "1e-3"], "--lr: not an option of --report"),
                        (["--eval", "a.pt", "--n-boot", "5"], "--n-boot: not an option of --eval"),
                        (["--eval", "a.pt", "--report", "runs"], "--eval and --report"),
                        (["--resume", "--bench"], "--resume and --bench")):
        refused(args, words)


def test_bench_seconds_and_n_boot_are_refused_at_start(tmp_path):
    for seconds in ("0", "-1", "nan", "inf"):
        refused(["--env", "parking", "--bench", "--bench-seconds", seconds],
                f"bench_seconds={float(seconds)!r}")
    root, _ = make_runs(tmp_path)
    for n in ("0", "-3"):
        refused(["--report", root, "--out", tmp_path / "report", "--n-boot", n],
                f"n_boot={n} is not accepted")
    assert not (tmp_path / "report").exists()


@pytest.mark.slow
def test_bench_prints_the_figures_last():
    _, stdout, _ = run_cli("--env", "parking", "--bench", "--bench-seconds", "1", "--batch-size",
                           "32", "--threads", "1")
    last = stdout.strip().splitlines()[-1]
    assert re.fullmatch(r"bench: env=parking updates_per_s=[0-9.]+ env_steps_per_s=[0-9]+ "
                        r"buffer_bytes_per_transition=2045", last), last


def test_bench_highway_sets_highway_envs_own_loop_beside_the_adapter():
    _, stdout, _ = run_cli("--env", "highway", "--bench", "--bench-seconds", "1", "--batch-size",
                           "8", "--threads", "1")
    assert re.search(r"highway-env's own loop with its Kinematics observation: [0-9.]+ steps/s "
                     r".*the adapter x[0-9.]+", stdout), stdout
    assert stdout.strip().splitlines()[-1].startswith("bench: env=highway ")


@pytest.mark.slow
def test_seeded_runs_are_reproducible(tmp_path):
    rows = []
    for name in ("a", "b"):
        out = str(tmp_path / name)
        run_cli(*MINI, "--steps", "100", "--out", out, "--seed", "3")
        rows.append(open(os.path.join(out, "evals.csv")).read())
    assert rows[0] == rows[1]


def test_cli_rejects_bad_values_by_name(tmp_path):
    for args, words in ((["--steps", "0"], "steps=0"), (["--gamma", "1.5"], "gamma=1.5"),
                        (["--extractor", "gnn"], "invalid choice: 'gnn'"),
                        (["--b-cut", "nan"], "b_cut=nan"), (["--env-kw", "x_max"], "KEY=VALUE"),
                        (["--b-cut", "1e39"], "b_cut=1e+39"),
                        (["--eval-seed", "-1"], "eval_seed=-1"),
                        (["--lr", "1e-50"], "lr=1e-50"), (["--b-cut", "1e-50"], "b_cut=1e-50"),
                        (["--seed", str(2**63)],
                         f"seed={2**63} is not accepted: expected an integer from 0 to 2^63"),
                        (["--steps", str(2**63)],  # as a config.json's (the report's int64)
                         f"steps={2**63} is not accepted: expected at most 2^63 - 1 steps")):
        code, _, err = run_cli(*args, "--out", tmp_path / "run", check=False)
        assert code == 2 and words in err, err
    assert not (tmp_path / "run").exists()
    for args in ([*MINI], ["--resume"], ["--report", tmp_path], ["--activations", "a.pt"]):
        refused([*args, "--out", ""], "out='' is not accepted: expected a path")
    refused(["--env-kw", "dt=1e-300", "--out", tmp_path / "run"], "dt")  # the env's own limit


@pytest.mark.slow
def test_ctrl_c_while_the_libraries_load_exits_130_without_a_traceback():
    proc = subprocess.Popen([sys.executable, "-X", "importtime", lffds.__file__,
                             "--list-extractors"], cwd=HERE,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    # -X importtime: a line as each module has loaded; torch loads after gymnasium
    for line in proc.stderr:
        if line.rstrip().endswith("| gymnasium"):
            break
    proc.send_signal(signal.SIGINT)
    rest = proc.stderr.read()
    assert proc.wait(timeout=60) == 130 and "Traceback" not in rest, rest


@pytest.mark.slow
def test_import_lffds_registers_both_env_ids():
    code = ("import gymnasium, lffds; print(*(gymnasium.make(i).unwrapped.__class__.__name__ "
            "for i in ('lffds/Parking-v0', 'lffds/CountryRoad-v0')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=HERE, capture_output=True, text=True,
                         check=True).stdout
    assert out.split() == ["ParkingEnv", "CountryRoadEnv"]


def test_extractor_listing():
    _, stdout, _ = run_cli("--list-extractors")
    lines = stdout.strip().splitlines()
    assert [line.split(":")[0] for line in lines] == list(lffds.ENVS)
    assert all(name in line for line in lines for name in lffds.EXTRACTORS)


def test_help_lists_every_config_option_with_its_default():
    text = run_cli("--help")[1]
    for f in lffds.dataclasses.fields(lffds.Config):
        assert "--" + f.name.replace("_", "-") in text
    assert "(default: 0.95)" in text and "(default: 256)" in text


def test_a_lock_that_is_not_a_runs_says_what_it_is_and_how_to_clear_it(tmp_path, finished_run):
    """A PID beyond the C int (an OverflowError), empty, garbage, PID 0 or a folder: one line each,
    naming the lock and saying to remove it; nothing changes. A PID in range that runs nothing is
    taken over."""
    run, host = tmp_path / "run", socket.gethostname()
    shutil.copytree(finished_run, run)
    files = hashes(run)
    for text, words in ((f"99999999999999999999 {host}\n",
                         "not a lock of lffds ('99999999999999999999 "),
                        ("", "an empty lock"), ("\x00garbage\xff", "not a lock of lffds"),
                        (f"0 {host}\n", f"not a lock of lffds ('0 {host}': expected a process ID"),
                        (f"-3 {host}\n", "not a lock of lffds")):
        (run / "lock").write_text(text)
        refused(["--resume", "--out", run], f"{run / 'lock'}: {words}", "remove")
        assert (run / "lock").read_text() == text
    (run / "lock").unlink()
    (run / "lock").mkdir()
    refused(["--resume", "--out", run], f"{run / 'lock'}: a folder, not a lock file: remove it")
    (run / "lock").rmdir()
    assert hashes(run) == files
    (run / "lock").write_text(f"{2**31 - 1} {host}\n")  # no such process
    _, _, err = run_cli("--resume", "--out", run)
    assert (f"taking over the lock of PID {2**31 - 1}, which has ended" in err
            and hashes(run) == files)


def test_sizes_that_cannot_be_allocated_or_would_run_for_ever_are_refused_at_start_by_name(
        tmp_path, finished_run):
    huge = str(10**23)
    for args, name in ((["--hidden", "99999999999999999999999"],
                        "hidden=(99999999999999999999999,)"),
                       (["--hidden", "99999999999"], "hidden=(99999999999,)"),
                       (["--hidden", "64", huge], "hidden="),
                       (["--batch-size", huge], "batch_size="),
                       (["--buffer-size", huge], "buffer_size="),
                       (["--eval-episodes", huge], "eval_episodes="),
                       (["--final-eval-episodes", huge], "final_eval_episodes="),
                       (["--threads", huge], "threads="),
                       (["--threads", "2147483647"], "threads=")):
        refused([*MINI, "--steps", "5", *args, "--out", tmp_path / "run"], f"{name}",
                "is not accepted: expected")
    assert not (tmp_path / "run").exists()
    refused(["--env", "parking", "--bench", "--bench-seconds", "1e23"],
            "bench_seconds=1e+23 is not accepted")
    refused(["--env", "parking", "--bench", "--batch-size", huge],
            f"batch_size={huge} is not accepted")
    refused(["--eval", finished_run / "agent.pt", "--eval-episodes", huge],
            f"eval_episodes={huge} is not accepted")
    refused(["--eval", finished_run / "agent.pt", "--threads", huge],
            f"threads={huge} is not accepted")
    root, _ = make_runs(tmp_path)
    refused(["--report", root, "--out", tmp_path / "report", "--n-boot", huge],
            f"n_boot={huge} is not accepted")


def test_eval_takes_the_device_option(finished_run):
    """--device on --eval failed with `load_agent() got multiple values for argument 'device'`."""
    agent = finished_run / "agent.pt"
    rows = [run_cli("--eval", agent, "--eval-episodes", "1", "--device", device)[1]
            for device in ("cpu", "auto")]
    assert rows[0] == rows[1] and "1 episodes from seed 0" in rows[0]
    if not torch.cuda.is_available():
        refused(["--eval", agent, "--device", "cuda"],
                "device='cuda' is not accepted: torch sees no CUDA device")


@pytest.mark.slow
@pytest.mark.parametrize("start", ["folder", "training"])
def test_sigint_every_few_ms_exits_130_with_no_traceback_and_no_lock_left(tmp_path, start):
    """SIGINT every 2-5 ms from the moment the run folder appears (its setup, then the unwinding),
    or from the first train.csv row (the stop, the checkpoint, the shutdown): exit 130, no
    traceback, no atexit noise, no lock left. Three runs at once, each stormed on its own once it
    is ready (three in a row took 14 s, mostly interpreter start-ups)."""
    rng = np.random.default_rng(0)
    outs = [tmp_path / f"run{attempt}" for attempt in range(3)]
    procs = [subprocess.Popen([sys.executable, lffds.__file__, *MINI, "--steps", "100000",
                               "--eval-every", "100000", "--out", str(out)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for out in outs]

    def ready(out):
        return out.is_dir() if start == "folder" else len(csv_lines(out / "train.csv")) > 1

    deadline, stormed = time.time() + 120, set()
    while any(proc.poll() is None for proc in procs):
        for i, (proc, out) in enumerate(zip(procs, outs)):
            if i not in stormed and (ready(out) or time.time() > deadline):
                stormed.add(i)
            if i in stormed and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        time.sleep(rng.uniform(0.002, 0.005) if stormed else 0.001)
    for proc, out in zip(procs, outs):
        err = proc.stderr.read()
        assert (proc.returncode == 130 and "Traceback" not in err
                and "Exception ignored" not in err), err
        assert not (out / "lock").exists() and not list(tmp_path.glob("*/*.tmp")), err
        if start == "training":
            assert ("SIGINT: stopped at step" in err
                    and lffds.load_file(out / "checkpoint.pt")["step"] > 0), err


def csv_lines(path):
    with contextlib.suppress(OSError):
        return path.read_text().splitlines()
    return []


def test_files_of_wrong_types_or_non_finite_weights_are_refused_naming_them_and_write_nothing(
        tmp_path, finished_run):
    """--export-actor of a step "abc" wrote the actor and then failed; of NaN weights it succeeded;
    a wrong-typed action_dim or gamma named no file."""
    agent, out = lffds.load_file(finished_run / "agent.pt"), tmp_path / "actor.pt"
    nan_weights = {k: torch.full_like(v, math.nan) if v.is_floating_point() else v
                   for k, v in agent["model"].items()}
    for name, state, words in (
            ("step.pt", {**agent, "step": "abc"},
             "step='abc' is not accepted: expected an integer"),
            ("nan.pt", {**agent, "model": nan_weights}, "its weights are not all finite"),
            ("dim.pt", {**agent, "action_dim": "2"}, "action_dim='2' is not accepted"),
            ("dim3.pt", {**agent, "action_dim": 3}, "action_dim=3 does not fit parking"),
            ("gamma.pt", {**agent, "config": {**agent["config"], "gamma": "abc"}},
             "gamma='abc' is not accepted: expected a number"),
            ("hidden.pt", {**agent, "config": {**agent["config"], "hidden": [16, "x"]}},
             "hidden=(16, 'x') is not accepted: expected a list of integers")):
        lffds.save_atomic(state, str(tmp_path / name), "lffds-agent")
        for command in (["--export-actor", tmp_path / name, "--out", out],
                        ["--eval", tmp_path / name]):
            refused(command, f"{tmp_path / name}: {words}")
        assert not out.exists()
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    checkpoint = lffds.load_file(run / "checkpoint.pt")
    lffds.save_atomic({**checkpoint, "config": {**checkpoint["config"], "gamma": "abc"}},
                      str(run / "checkpoint.pt"), "lffds-checkpoint")
    files = hashes(run)
    refused(["--resume", "--out", run, "--steps", "150"],
            f"{run / 'checkpoint.pt'}: gamma='abc' is not accepted")
    assert hashes(run) == files


def test_resume_refuses_a_csv_that_is_not_ours_naming_it_before_it_writes(tmp_path, finished_run):
    """--resume with a garbage evals.csv or train.csv named no file and rewrote config.json first.
    """
    for name, text in (("evals.csv", ",".join(lffds.EVAL_HEADER) + "\nabc,1,2,3,4,,,,,,5\n"),
                       ("train.csv", "step,episode,return,length,failure\n151,1,0.5,151,0\n"
                                     "300.7,2,0.1,149,1\n"),
                       ("train.csv", b"\xff\xfe\x00\x01 not text\n")):
        run = tmp_path / f"run-{len(list(tmp_path.iterdir()))}"
        shutil.copytree(finished_run, run)
        (run / name).write_bytes(text if isinstance(text, bytes) else text.encode())
        files = hashes(run)
        refused(["--resume", "--out", run, "--steps", "150"], f"{run / name}: ")
        assert hashes(run) == files  # config.json too


def test_resume_refuses_a_row_it_cannot_read_naming_its_line_and_deletes_nothing(tmp_path,
                                                                                finished_run):
    """A row with a cell too many or too few was deleted from its CSV for good when --resume
    rewrote it (exit 0), and a header of other columns was replaced by lffds's: each is refused,
    naming the file and the row's line or the columns, and no file changes; so are a row twice
    and rows out of order, which the report refuses."""
    train = (finished_run / "train.csv").read_text().splitlines()
    assert len(train) >= 3
    for name, edit, words in (
            ("evals.csv", lambda lines: [lines[0], lines[1] + ",1", *lines[2:]],
             "line 2 has 12 cells: expected 11, one a column"),
            ("train.csv", lambda lines: [*lines, "90,3,0.5"],
             f"line {len(train) + 1} has 3 cells: expected 5, one a column"),
            ("train.csv", lambda lines: [line.rpartition(",")[0] for line in lines],
             "columns step,episode,return,length: expected step,episode,return,length,failure, "
             "each once, in any order"),
            # a row twice, or rows out of order: kept, the report then left the run out
            ("evals.csv", lambda lines: [*lines, lines[-1]], "a row of step "),
            ("train.csv", lambda lines: [lines[0], lines[2], lines[1], *lines[3:]],
             f"a row of step {train[1].split(',')[0]} after one of step {train[2].split(',')[0]}: "
             "expected one row a step, in order, as lffds writes them")):
        run = tmp_path / f"run-{len(list(tmp_path.iterdir()))}"
        shutil.copytree(finished_run, run)
        (run / name).write_text("\n".join(edit((run / name).read_text().splitlines())) + "\n")
        files = hashes(run)
        refused(["--resume", "--out", run, "--steps", "150"], f"{run / name}: {words}")
        assert hashes(run) == files


def test_resume_reads_the_csvs_columns_by_name(tmp_path):
    """--resume read each row's step from column 0 whatever the header said and wrote the rows back
    under lffds's header: a CSV of reordered columns was refused for a step it misread, or came
    back with its columns mixed. Rows are read by name and written back in lffds's order, those
    after the checkpoint's steps cut."""
    cfg = lffds.Config(env="parking", extractor="ds", out=str(tmp_path)).resolved()
    evals = [dict(zip(lffds.EVAL_HEADER, (step, "1", value, "0", "0", "", "", "", "", "", value)))
             for step, value in (("50", "0.5"), ("150", "0.7"))]
    train = [dict(zip(lffds.TRAIN_HEADER, (step, episode, "-0.5", step, "1")))
             for step, episode in (("40", "1"), ("120", "2"))]
    moved = ["return_mean", "step", *(c for c in lffds.EVAL_HEADER if c not in ("step",
                                                                                 "return_mean"))]
    for name, rows, columns in (("evals.csv", evals, moved),
                                ("train.csv", train, lffds.TRAIN_HEADER[::-1])):
        with open(tmp_path / name, "w", newline="") as f:
            writer = csv.DictWriter(f, columns)
            writer.writeheader()
            writer.writerows(rows)
    lffds.RunFolder(tmp_path).start(cfg, 100, 50, {})
    for name, rows, header in (("evals.csv", evals, lffds.EVAL_HEADER),
                               ("train.csv", train, lffds.TRAIN_HEADER)):
        assert (tmp_path / name).read_text().splitlines()[0] == ",".join(header)
        assert read_csv(tmp_path / name) == rows[:1]


def test_an_evaluation_row_holds_its_step_exactly_and_1e06_still_reads(tmp_path):
    """Steps were written as %.6g: 1,234,567 as 1.23457e+06, and a resume after 1,000,000 steps
    failed on 1e+06."""
    trainer = lffds.Trainer(lffds.Config(env="parking", extractor="ds", hidden=(16,),
                                         buffer_size=500, steps=2_000_000, eval_episodes=1,
                                         device="cpu", out=str(tmp_path / "run")))
    trainer.learner.step = 1_234_567
    trainer.evaluate()
    assert [r["step"] for r in read_csv(tmp_path / "run" / "evals.csv")] == ["1234567"]
    with open(tmp_path / "run" / "evals.csv", "a") as f:
        f.write("1e+06," + ",".join(["1"] * 10) + "\n")
    # as --resume at an evaluation of step 1,000,000
    trainer.files.start(trainer.cfg, 0, 1_000_000, {})
    assert [r["step"] for r in read_csv(tmp_path / "run" / "evals.csv")] == ["1e+06"]


def test_env_kw_refuses_render_mode_by_name(tmp_path, finished_run):
    refused([*MINI, "--steps", "5", "--env-kw", "render_mode=human", "--out", tmp_path / "run"],
            "env_kw='render_mode=human' is not accepted: expected an env setting (--video or "
            "--render choose")
    refused(["--eval", finished_run / "agent.pt", "--env-kw", "render_mode=rgb_array"],
            "env_kw='render_mode=")


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_campaign_status_counts_committed_agents_done_and_reads_a_run_without_train_csv(tmp_path):
    """`campaign.sh status` with an empty CAMPAIGN called the committed runs "not started", and a
    run with evals.csv but no train.csv printed a tail: error. The SIREN+DS runs waited, held, for
    issue 53's choice of SIREN's reading; it is made, and no run waits now."""
    script = HERE / "results" / "campaign.sh"
    status = lambda: subprocess.run(["bash", str(script), "status"],
                                    env={**os.environ, "CAMPAIGN": str(tmp_path)},
                                    capture_output=True, text=True, timeout=60)
    # committed under results/<task>-<steps>k/, whatever its steps
    done = lambda run: any((HERE / "results").glob(f"{run.split('-')[0]}-*k/{run}/agent.pt"))
    proc = status()
    states = dict(line.split(None, 1) for line in proc.stdout.splitlines())
    assert proc.returncode == 0 and not proc.stderr and any(map(done, states)), proc.stderr
    held = {run for run, state in states.items() if state.startswith("held for issue ")}
    assert all((state == "done") == done(run) and (state in ("done", "not started") or run in held)
               for run, state in states.items())
    assert not held and {f"{env}-siren-s{seed}" for env in ("parking", "countryroad", "highway")
                         for seed in range(4)} <= set(states)
    partial = next((run for run in states if not done(run) and run not in held), None)
    if partial:  # one the campaign has not finished yet
        (tmp_path / partial).mkdir()
        (tmp_path / partial / "evals.csv").write_text(HEADER + "\n10000,1,2.5,0,0,,,,,,2.5\n")
        proc = status()
        assert not proc.stderr and f"{partial} " in proc.stdout, proc.stderr
        assert dict(line.split(None, 1) for line in proc.stdout.splitlines())[partial] == (
            "at step 0 (last episode end); last evaluation (step,return): 10000,2.5")


# The commit of the campaign's latest runs (results/campaign.sh): main's seeded training must
# replay it bit for bit, so that runs started from main and from it stay comparable.
CAMPAIGN_COMMIT = "ca74016"
REPLAY_SCRIPT = """
import hashlib, json, torch, lffds
torch.set_num_threads(1)
out = {}
for env_name, extractor in %r:
    cfg = lffds.Config(env=env_name, extractor=extractor, seed=3, steps=110, batch_size=16,
                       learning_starts=40, buffer_size=1000).resolved()
    learner = lffds.make_learner(cfg, lffds.make_env(env_name))
    lffds.train_sac(cfg, learner, lffds.Hooks())
    digest = hashlib.sha256()
    for name, tensor in learner.agent.state_dict().items():
        digest.update(name.encode() + tensor.numpy().tobytes())
    for array in (learner.buffer.reward, learner.buffer.action, *learner.buffer.obs.values()):
        digest.update(array.tobytes())
    row = lffds.evaluate(learner.agent, [lffds.make_env(env_name) for _ in range(2)], 2, 0,
                         torch.device("cpu"))
    out[env_name + "-" + extractor] = [digest.hexdigest(), row["returns"]]
print(json.dumps(out))
"""


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_seeded_training_replays_the_campaign_commit_bit_for_bit(tmp_path):
    """A seeded run of main takes the same steps, updates and evaluations as one of the campaign's
    commit, to the last bit: both codes train each extractor (every env at least once) for 70
    updates from the same seed in one process each on this machine, and the weights, the replay
    buffer and two evaluation episodes compare equal. (Only the machine's rounding may differ
    between machines; here both run on one.)"""
    old = tmp_path / CAMPAIGN_COMMIT
    old.mkdir()
    for name in lffds.CODE_FILES:
        shown = subprocess.run(["git", "-C", str(HERE), "show", f"{CAMPAIGN_COMMIT}:{name}"],
                               capture_output=True, timeout=60)
        if shown.returncode:
            pytest.skip(f"commit {CAMPAIGN_COMMIT} is not in this clone's history")
        (old / name).write_bytes(shown.stdout)
    # every extractor once, every env at least once; Highway, whose steps cost the most, once
    cases = [("parking", "lffds"), ("countryroad", "ds"), ("parking", "flat"),
             ("countryroad", "siren"), ("parking", "positional"), ("highway", "cnn")]
    runs = [subprocess.Popen([sys.executable, "-c", REPLAY_SCRIPT % (cases,)], cwd=code,
                             env={**os.environ, "PYTHONPATH": str(code)}, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            for code in (old, HERE)]  # side by side, one core each
    outputs = [run.communicate(timeout=300) for run in runs]
    for run, (_, err) in zip(runs, outputs):
        assert run.returncode == 0, err[-2000:]
    was, now = (json.loads(out) for out, _ in outputs)
    assert list(now) == [f"{env}-{extractor}" for env, extractor in cases]
    assert now == was


# `git worktree add --detach DIR COMMIT` in campaign.sh start: an empty DIR (nothing added to this
# repository)
STUB_GIT = '#!/bin/sh\n[ "$3" = worktree ] && mkdir -p "$6"\nexit 0\n'


def stub_path(tmp_path, **scripts):
    """A PATH whose first folder holds the given stub executables (name: its sh script)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name, text in scripts.items():
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    return f"{bin_dir}{os.pathsep}{os.environ['PATH']}"


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_campaign_start_refuses_a_python_without_the_requirements(tmp_path):
    """On a new machine without `pip install -r requirements.txt`, `campaign.sh start` would go
    through the whole queue, every run failing at its import; it refuses before making anything.
    (A stub git as well, so that a start that went on could not add worktrees to this
    repository.)"""
    path = stub_path(tmp_path, python="#!/bin/sh\nexit 1\n", git="#!/bin/sh\nexit 1\n")
    campaign = tmp_path / "campaign"
    proc = subprocess.run(["bash", str(HERE / "results" / "campaign.sh"), "start"],
                          env={**os.environ, "CAMPAIGN": str(campaign), "PATH": path},
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "pip install -r" in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not campaign.exists()


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_campaign_start_runs_each_queued_run_once_with_its_own_options(tmp_path):
    """xargs -L joins a line that ends in a blank with the next: every run without options ended
    its line so, and took the following runs' lines as its options (a resumed run ignored them,
    a new one failed on them), so that those runs never ran and the next run with options came
    after the first. Each unfinished, unheld run of the queue now starts once, alone, with its
    own options (stub python and git record what would run)."""
    calls = tmp_path / "calls.txt"
    path = stub_path(  # the import check passes; a run records its arguments
        tmp_path, python=f'#!/bin/sh\n[ "$1" = -c ] && exit 0\necho "$*" >> {calls}\n',
        git=STUB_GIT)
    env = {**os.environ, "CAMPAIGN": str(tmp_path / "campaign"), "PARALLEL": "2", "PATH": path}
    script = str(HERE / "results" / "campaign.sh")
    status = subprocess.run(["bash", script, "status"], env=env, capture_output=True, text=True,
                            timeout=120, check=True).stdout.splitlines()
    queued = [line.split()[0] for line in status
              if not line.split(None, 1)[1].startswith(("done", "held"))]
    assert len(queued) > 20  # Highway's runs, issue 53's and 55's, the CNN's
    proc = subprocess.run(["bash", script, "start"], env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    ran = {}
    for line in calls.read_text().splitlines():
        args = line.split()
        ran[Path(args[args.index("--out") + 1]).name] = args
    assert sorted(ran) == sorted(queued)
    for run, args in ran.items():
        env_name, extractor, seed = run.split("-")[:3]
        steps = 200_000 if run.endswith("-200k") else 50_000 if "-omega" in run else 100_000
        options = ["--siren-omega", run.split("omega")[1]] if "-omega" in run else []
        assert args[:9] == ["lffds.py", "--env", env_name, "--extractor", extractor, "--seed",
                            seed[1:], "--steps", str(steps)], args
        assert args[9:9 + len(options)] == options and args[9 + len(options)] == "--eval-every"


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_campaign_start_measures_each_checkpoint_of_a_siren_run_and_of_no_other(tmp_path):
    """Issue 53's collapse measure (median Q) must be taken on each checkpoint of a SIREN+DS run
    before the next replaces it; a watcher started by hand was lost with a machine. `start` now
    runs `campaign.sh watch` beside each SIREN+DS run: the run's checkpoint is measured once, from
    a hard link that holds its bytes, into the run's median_q.csv, after the run has ended too,
    and no other agent's run is measured (stub python: a run writes a checkpoint and ends)."""
    calls = tmp_path / "calls.txt"
    path = stub_path(tmp_path, git=STUB_GIT, python=f"""#!/bin/sh
[ "$1" = -c ] && exit 0
echo "$*" >> {calls}
if [ "$1" = lffds.py ]; then
  while [ "$1" != --out ]; do shift; done
  printf 'step,episode\\n10037,1\\n' > "$2/train.csv"
  echo "checkpoint of $2" > "$2/checkpoint.pt"; sleep 1
elif cmp -s "$3" "$(dirname "$3")/checkpoint.pt"; then echo "linked $3" >> {calls}
fi
""")
    campaign = tmp_path / "campaign"
    env = {**os.environ, "CAMPAIGN": str(campaign), "PARALLEL": "2",
           "ONLY": "^parking-(siren|cnn)-s1$", "PATH": path}
    proc = subprocess.run(["bash", str(HERE / "results" / "campaign.sh"), "start"], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    started = {Path(line.split("--out ")[1].split()[0]).name
               for line in calls.read_text().splitlines() if line.startswith("lffds.py")}
    sirens = {run for run in started if "-siren-" in run}
    assert sirens and started - sirens  # both kinds ran
    want = {f"linked {campaign / run / 'q-probe.pt'}" for run in sirens}
    for _ in range(120):  # each watcher's last look follows its run's end by up to 5 s
        lines = calls.read_text().splitlines()
        if want <= set(lines) and not list(campaign.glob("*/q-probe.pt")):
            break
        time.sleep(0.5)
    measured = [line.split("--median-q ")[1] for line in lines if "--median-q" in line]
    assert sorted(measured) == sorted(f"{campaign / run / 'q-probe.pt'} --append "
                                      f"{campaign / run / 'median_q.csv'}" for run in sirens)
    assert want <= set(lines)  # the link it measured held the checkpoint's bytes
    for run in started:
        assert (campaign / run / "checkpoint.pt").is_file()
        assert not (campaign / run / "q-probe.pt").exists()


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_campaign_watch_measures_the_first_checkpoint_past_each_10k_and_the_last(tmp_path):
    """Runs checkpoint every 2k steps since 2026-12-25, and issue 53's runs were measured on their
    10k checkpoints: while the run lives, `campaign.sh watch` measures the first checkpoint past
    each multiple of 10k (its step the last train.csv row when it appears) and no other, the
    step-0 checkpoint not at all; once the run has ended, its last checkpoint (at its last step,
    past every episode end: the first version of watch missed Highway SIREN+DS s0's 100k). The
    stub measure appends the checkpoint's step to median_q.csv, once, as siren_updates.py
    --append does."""
    run = tmp_path / "run"
    run.mkdir()
    path = stub_path(tmp_path, python=(
        '#!/bin/sh\n[ -f "$5" ] || echo step,median_q,max_q,alpha > "$5"\n'
        'grep -q "^$(cat "$3")," "$5" || echo "$(cat "$3"),0.5,1,0.01" >> "$5"\n'))
    script = str(HERE / "results" / "campaign.sh")
    (run / "train.csv").write_text("step,episode\n")
    live = subprocess.Popen(["sleep", "60"])
    watcher = subprocess.Popen(["bash", script, "watch", str(run), str(live.pid)],
                               env={**os.environ, "WATCH_POLL": "0.1", "PATH": path})
    try:
        for episode_end, step in ((0, 0), (2100, 2100), (9990, 9990), (10200, 10200),
                                  (12300, 12300), (20050, 20050), (29950, 30000)):
            if episode_end:
                with open(run / "train.csv", "a") as f:
                    f.write(f"{episode_end},1\n")
            (run / "new.pt").write_text(str(step))
            os.replace(run / "new.pt", run / "checkpoint.pt")  # a new inode, as a run writes it
            time.sleep(0.6)  # the watcher looks
    finally:
        live.kill()
        live.wait()
    assert watcher.wait(timeout=60) == 0
    rows = (run / "median_q.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[0]) for r in rows] == [10200, 20050, 30000]  # 30000: the last
    assert not (run / "q-probe.pt").exists()
    for argv, env in (([str(run)], {}), ([str(run), "1"], {"WATCH_POLL": "soon"})):
        proc = subprocess.run(["bash", script, "watch", *argv], capture_output=True, text=True,
                              env={**os.environ, **env}, timeout=60)
        assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_campaign_collect_keeps_a_further_committed_copy_and_describes_that_copy(tmp_path):
    """A run started again from step 0 on a new machine (another CPU) leaves the committed copy,
    evaluated further, as it is; its state row named the new copy's hardware and progress beside
    the old copy's files. The row describes the committed copy, and where the new one stands;
    once the new copy is as far, its files replace the old ones, all of them."""
    repo, campaign, run = tmp_path / "repo", tmp_path / "campaign", "highway-lffds-s1"
    (repo / "results" / "highway-100k").mkdir(parents=True)
    shutil.copy(HERE / "results" / "campaign.sh", repo / "results")
    readme = repo / "results" / "highway-100k" / "README.md"
    readme.write_text("# kept\n\n<!-- the runs' states: collect writes from here -->\n"
                      "<!-- to here -->\n\ntail kept\n")

    def folder(path, hardware, evals, rate):
        path.mkdir(parents=True, exist_ok=True)
        (path / "config.json").write_text(json.dumps(
            {"env": "highway", "extractor": "lffds", "seed": 1, "steps": 100_000,
             "commit": "3128db9abc", "hardware": hardware}))
        (path / "evals.csv").write_text(HEADER + "\n" + "".join(
            f"{step},200,{ret},1,0.9,20,,,,,{ret}\n" for step, ret in evals))
        (path / "train.csv").write_text(f"step,episode,return,length,failure\n"
                                        f"{evals[-1][0] + 17 if evals else 5000},3,1.5,40,1\n")
        (path / "log.txt").write_text(f"step 1,000/100,000 | {rate} steps/s | ETA 9 min\n")
        return {f.name: f.read_bytes() for f in path.iterdir()}

    committed = folder(repo / "results" / "highway-100k" / run, "cpu: Old", [(20000, 6.5),
                                                                            (40000, 8.3)], 11.3)
    folder(campaign / run, "cpu: New", [(20000, 7.1)], 16.3)
    collect = lambda: subprocess.run(["bash", str(repo / "results" / "campaign.sh"), "collect"],
                                     env={**os.environ, "CAMPAIGN": str(campaign)},
                                     capture_output=True, text=True, timeout=60)
    proc = collect()
    assert proc.returncode == 0 and not proc.stderr, proc.stderr
    dst = repo / "results" / "highway-100k" / run
    assert {f.name: f.read_bytes() for f in dst.iterdir()} == committed
    text = readme.read_text()
    row = next(line for line in text.splitlines() if line.startswith(f"| {run} |"))
    assert row == (f"| {run} | at step 40017 (last episode end); last evaluation (step,return): "
                   "40000,8.3; started again from step 0 on cpu: New: at step 20017 (last "
                   "episode end); last evaluation (step,return): 20000,7.1 | 3128db9 | cpu: Old "
                   "| 11.3 steps/s |"), row
    assert text.startswith("# kept\n") and text.endswith("\ntail kept\n")
    new = folder(campaign / run, "cpu: New", [(20000, 7.1), (40000, 9.2)], 16.1)
    assert collect().returncode == 0
    assert {f.name: f.read_bytes() for f in dst.iterdir()} == new
    row = next(line for line in readme.read_text().splitlines() if line.startswith(f"| {run} |"))
    assert row.endswith("40000,9.2 | 3128db9 | cpu: New | 16.1 steps/s |"), row


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_campaign_collect_copies_only_whole_runs_of_the_queue_and_never_replaces_a_finished_one(
        tmp_path):
    """`collect` copied whatever a CAMPAIGN folder held: a foreign config.json replaced a
    committed finished run's (its README row then read "deadbee | evil"), and one stray folder
    made every committed run's row "not started". Now it copies a run only when its folder is
    whole and its config.json is the queue's run, never replaces a finished committed run with
    other files, refuses (exit 1, naming the folder) what it leaves, and writes the rows from what
    is committed; a stray folder changes nothing."""
    repo, campaign = tmp_path / "repo", tmp_path / "campaign"
    results = HERE / "results" / "parking-100k"
    kept, done = repo / "results" / "parking-100k", "parking-lffds-s0"
    kept.mkdir(parents=True)
    shutil.copy(HERE / "results" / "campaign.sh", repo / "results")
    shutil.copy(results / "README.md", kept)
    shutil.copytree(results / done, kept / done)
    before = {f: (kept / done / f).read_bytes() for f in os.listdir(kept / done)}
    collect = lambda: subprocess.run(["bash", str(repo / "results" / "campaign.sh"), "collect"],
                                     env={**os.environ, "CAMPAIGN": str(campaign)},
                                     capture_output=True, text=True, timeout=120)
    row = lambda run: next(line for line in (kept / "README.md").read_text().splitlines()
                           if line.startswith(f"| {run} |"))
    done_row = row(done)
    assert done_row.startswith(f"| {done} | done | 8033e5c | cpu: AMD EPYC |")

    (campaign / "parking-foo").mkdir(parents=True)  # a stray folder: nothing to collect
    (campaign / "parking-foo" / "config.json").write_text("{}")
    readme = (kept / "README.md").read_bytes()
    proc = collect()
    assert proc.returncode == 0 and not proc.stderr and (kept / "README.md").read_bytes() == readme

    (campaign / done).mkdir()  # a foreign config.json where the finished run's would be
    (campaign / done / "config.json").write_text('{"commit": "deadbeef", "hardware": "evil"}')
    proc = collect()
    assert proc.returncode == 1 and f"{campaign / done} not copied: no evals.csv train.csv" in (
        proc.stderr), proc.stderr
    for name in ("evals.csv", "train.csv"):
        shutil.copy(results / done / name, campaign / done)
    proc = collect()
    assert proc.returncode == 1, proc.stderr
    assert (f"{campaign / done} not copied: {campaign / done / 'config.json'} is not the queued "
            f"{done}: env None (queued: 'parking')") in proc.stderr, proc.stderr
    # the queue's own settings, but other evaluations than the committed finished run's
    shutil.copy(results / done / "config.json", campaign / done)
    (campaign / done / "evals.csv").write_text(HEADER + "\n")
    measure = "step,median_q,max_q,alpha\n10058,0.5,1.2,0.001\n"  # issue 53's, not copied here
    (campaign / done / "median_q.csv").write_text(measure)
    proc = collect()
    assert proc.returncode == 1 and "its evals.csv differs from that of the finished run" in (
        proc.stderr), proc.stderr
    assert {f: (kept / done / f).read_bytes() for f in os.listdir(kept / done)} == before
    assert row(done) == done_row

    shutil.rmtree(campaign / done)  # a whole run of the queue is copied, with its row
    shutil.copytree(results / "parking-ds-s0", campaign / "parking-ds-s0")
    proc = collect()
    assert proc.returncode == 0 and not proc.stderr, proc.stderr
    assert all((kept / "parking-ds-s0" / f).read_bytes() == (results / "parking-ds-s0" / f)
               .read_bytes() for f in os.listdir(results / "parking-ds-s0"))
    assert row("parking-ds-s0").startswith("| parking-ds-s0 | done | 8033e5c |")
    assert row(done) == done_row and row("parking-ds-s1") == "| parking-ds-s1 | not started | | | |"
    # the finished run's own files again: its collapse measure (taken on its checkpoints, also
    # after it finished) is copied beside them, nothing else changes
    shutil.copytree(results / done, campaign / done)
    (campaign / done / "median_q.csv").write_text(measure)
    proc = collect()
    assert proc.returncode == 0 and not proc.stderr, proc.stderr
    assert (kept / done / "median_q.csv").read_text() == measure
    assert {f: (kept / done / f).read_bytes() for f in before} == before


CONTINUED_RUNS = sorted(HERE.glob("results/*-200k/*-200k/evals.csv"))
# the 200k runs that part from their 100k run, with the last train.csv step the two share and why
PARTED = {row["run"]: int(row["equal_until"]) for path in HERE.glob("results/*-200k/parted.csv")
          for row in csv.DictReader(path.open(encoding="utf-8"))}


@pytest.mark.parametrize("evals", CONTINUED_RUNS, ids=lambda p: p.parent.name)
def test_a_committed_200k_run_begins_with_its_100k_run(evals):
    """Issue 55: a 200k run trains at its 100k run's commit (resumed from its checkpoint, or again
    from step 0), so its first evaluations and episodes are that run's rows to 100k, line for
    line; the report counts the two once. Where the 100k run was stopped mid-episode and resumed,
    it went on as another run, and one trained again from step 0 shares its rows only to there:
    results/<task>-200k/parted.csv names that step, and the rows must part exactly there."""
    run = evals.parent.name
    first = HERE / "results" / f"{run.split('-')[0]}-100k" / run.removesuffix("-200k")
    step = lambda line: int(line.split(",")[0])  # noqa: E731
    for csv_name in ("evals.csv", "train.csv"):
        mine, theirs = ((folder / csv_name).read_text().splitlines()
                        for folder in (first, evals.parent))
        assert mine[0] == theirs[0]  # the header
        end = min(step(rows[-1]) if len(rows) > 1 else 0 for rows in (mine, theirs))  # both
        until = min(end, PARTED.get(run, end))
        assert ([line for line in theirs[1:] if step(line) <= until]
                == [line for line in mine[1:] if step(line) <= until]), (
            f"{evals.parent / csv_name} parts from {first / csv_name} before step {until}")
    # mine, theirs and end are train.csv's now, the last file read
    if run in PARTED and end > PARTED[run]:  # the next episode differs: they part where recorded
        after = lambda lines: next(line for line in lines[1:] if step(line) > PARTED[run])  # noqa
        assert after(mine) != after(theirs), f"{run} does not part at step {PARTED[run]}"


def test_every_finished_campaign_run_has_its_agent_committed():
    """A campaign run folder (results/<task>-<steps>k/<run>/, the folders whose README collect
    writes) whose last evaluation is at its target step has its agent.pt tracked by git
    (`campaign.sh start` trains a run without one again), and .gitignore lets a run's agent.pt
    and the shipped actors through, but no checkpoint."""
    try:
        tracked = subprocess.run(["git", "-C", str(HERE), "ls-files", "-z", "--", "results"],
                                 capture_output=True, check=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        pytest.skip("not a git checkout")
    tracked = set(tracked.stdout.decode().split("\0"))
    finished = []
    campaign = {readme.parent for readme in HERE.glob("results/*-*k/README.md")
                if "<!-- the runs' states: collect writes from here -->" in readme.read_text()}
    for config in sorted(c for c in HERE.glob("results/*-*k/*/config.json")
                         if c.parent.parent in campaign):
        rows = read_csv(config.parent / "evals.csv")
        if rows and float(rows[-1]["step"]) >= json.loads(config.read_text())["steps"]:
            finished.append(config.parent.relative_to(HERE).as_posix())
    missing = [run for run in finished if f"{run}/agent.pt" not in tracked]
    assert len(finished) >= 16  # Parking's and Country Road's LFF-DS and DS runs at least
    assert not missing, f"finished campaign runs without a committed agent.pt: {missing}"
    probe = ["results/a-100k/run/agent.pt", "results/a-100k/a-lffds-actor.pt", "runs/a/agent.pt",
             "results/a-100k/run/checkpoint.pt"]
    ignored = subprocess.run(["git", "-C", str(HERE), "check-ignore", "--no-index", *probe],
                             capture_output=True, text=True, timeout=60).stdout.split()
    assert ignored == probe[2:]


def test_episode0_replays_the_logged_evaluation_episodes_alone_and_in_their_wave(capsys):
    """results/episode0.py (the READMEs' looks at an agent) replays the committed Parking
    Positional+DS seed 0 agent's evaluation episodes 0 and 3 (at 93df418, whose batch keeps
    EVAL_WAVE rows, as today's) to the returns its evals.csv logged at 100k, alone and, episode 3,
    recorded in the whole first wave of 100 envs, where the recorded env must be the one reset
    with seed eval_seed + 3. Its trajectory's last pose error is that episode's final one."""
    script = load_script("results/episode0.py")
    threads = torch.get_num_threads()  # main() sets the run's own (1), as its evaluations had it
    try:
        check_episode0(script, capsys)
    finally:
        torch.set_num_threads(threads)


def check_episode0(script, capsys):
    folder = HERE / "results" / "parking-100k" / "parking-positional-s0"
    rows = list(csv.DictReader(io.StringIO((folder / "evals.csv").read_text(encoding="utf-8"))))
    logged = [float(r) for r in rows[-1]["returns"].split()]
    for args, episode in (([], 0), (["--episode", "3"], 3), (["--episode", "3", "--wave"], 3)):
        total = script.main([str(folder / "agent.pt"), "--every", "1000", *args])
        out = capsys.readouterr().out.splitlines()
        assert total == pytest.approx(logged[episode], rel=1e-5), (args, out)
        assert out[-1] == f"evals.csv at step 100,000: {logged[episode]:.6g}, the same", args
        assert out[0].endswith(f"evaluation episode {episode} (env seed {episode})")
        ending = out[-3]  # the last step's line, then the return's
        assert f"R {total:8.3f}" in ending and "r_pose" in ending
    agent, _, env = lffds.load_agent(folder / "agent.pt")
    alone = lffds.evaluate(agent, [env], 1, 3, "cpu")
    assert float(alone["returns"]) == pytest.approx(total, rel=1e-6)
    dx, dy = (float(v) for v in re.search(r"dx ([-+.\d]+) m dy ([-+.\d]+) m", ending).groups())
    assert (abs(dx), abs(dy)) == (pytest.approx(alone["dx"], abs=0.006),
                                  pytest.approx(alone["dy"], abs=0.006))
    with pytest.raises(SystemExit) as refused:
        script.main([str(folder / "agent.pt"), "--episode", "100", "--wave"])
    assert refused.value.code == 2
    assert "expected one of the first wave's 100 episodes (0-99)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        script.main([str(folder / "config.json")])
    assert "not an lffds checkpoint or agent file" in capsys.readouterr().err


def test_run_cost_finds_the_evaluations_of_a_log_of_known_times(tmp_path):
    """results/run_cost.py on a made-up log.txt written as Progress writes it (a line a minute,
    the rate since the segment's start rounded to 0.1), whose training rate and evaluation
    seconds are known: 12 steps/s, evaluations of 300 s at 20k and 420 s at 40k (the second
    made twice, a death and a resume at 30,500 between: the later one, 420 s, counts), and the
    last one at 60k of 1,000 s, after the last line, found from the files' times, in the run's
    own folder only: in a copy (results/ keeps one) those times are not the run's."""
    run_cost = load_script("results/run_cost.py")
    rate, evals = 12.0, {20000: 300.0, 40000: 420.0, 60000: 1000.0}
    lines = []

    def segment(start, stop, durations, header):
        lines.extend([header, f"step {start:,}/60,000 | starting | eval - | episodes 0"])
        step, t, shown = start, 0.0, 0.0
        while step < stop:
            if step in durations and step != 60000:
                t += durations[step]
            step, t = step + 1, t + 1 / rate
            if t - shown >= 60.0:
                shown = t
                lines.append(f"step {step:,}/60,000 | {(step - start) / t:.1f} steps/s | ETA 1 "
                             "min | eval 1.00 | episodes 3")
        return t - shown  # seconds from the last line to the end

    segment(0, 45000, {20000: 300.0, 40000: 333.0}, "training lffds on highway for 60,000 "
            "steps on cpu; run folder /x")
    tail = segment(30500, 60000, evals, "training lffds on highway for 60,000 steps on cpu, "
                   "resumed at step 30,500; run folder /x")
    run = tmp_path / "run"
    run.mkdir()
    (run / "log.txt").write_text("\n".join(lines) + "\n")
    (run / "config.json").write_text(json.dumps({"eval_every": 20000, "steps": 60000,
                                                 "out": str(run)}))
    (run / "evals.csv").write_text("step,return_mean\n20000,1\n40000,2\n60000,3\n")
    (run / "agent.pt").write_bytes(b"")
    os.utime(run / "log.txt", (1e9, 1e9))
    os.utime(run / "evals.csv", (1e9 + tail + evals[60000],) * 2)
    cost = run_cost.cost(run)
    assert cost["train_rate"] == pytest.approx(rate, rel=0.01)
    assert sorted(cost["evals"]) == [20000, 40000, 60000] and not cost["untimed"]
    for step, (seconds, bound) in cost["evals"].items():
        assert abs(seconds - evals[step]) <= bound + 6.0, (step, seconds, bound)
        assert bound < 60.0
    copy = shutil.copytree(run, tmp_path / "copy")  # times kept, but not the run's folder
    assert run_cost.cost(copy) == {**cost, "untimed": True,
                                   "evals": {s: cost["evals"][s] for s in (20000, 40000)}}


def test_run_cost_takes_the_logged_evaluations_and_leaves_a_pause_out(tmp_path, monkeypatch,
                                                                      capsys):
    """results/run_cost.py on a log as today's training writes it: Progress's lines (the rate
    since the line before) on a made-up clock, 12 steps/s, a 2 h pause (SIGSTOP) at step 30,000,
    and an evaluation line with its seconds at 20k (300 s) and at the last step, 40k (1,000 s):
    those seconds, and the training rate without the pause."""
    run_cost = load_script("results/run_cost.py")
    clock = [0.0]
    monkeypatch.setattr(lffds.time, "time", lambda: clock[0])
    evals = {20000: 300.0, 40000: 1000.0}
    print("training lffds on highway for 40,000 steps on cpu; run folder /x", file=sys.stderr)
    progress = lffds.Progress(40000, 0)
    for step in range(40001):
        if step in evals:
            clock[0] += evals[step]
            print(f"evaluation at step {step:,}: 200 episodes in {evals[step]:.1f} s, return 1.00",
                  file=sys.stderr)
        progress.show(step, None, 0)
        clock[0] += 1 / 12 + 7200.0 * (step == 30000)
    (tmp_path / "log.txt").write_text(capsys.readouterr().err)
    (tmp_path / "config.json").write_text(json.dumps({"eval_every": 20000, "steps": 40000,
                                                      "out": "/elsewhere"}))
    (tmp_path / "evals.csv").write_text("step,return_mean\n20000,1\n40000,2\n")
    (tmp_path / "agent.pt").write_bytes(b"")
    cost = run_cost.cost(tmp_path)
    assert cost["train_rate"] == pytest.approx(12.0, rel=0.01)
    assert cost["evals"] == {20000: (300.0, 0.0), 40000: (1000.0, 0.0)}


# A stand-in for a campaign commit's lffds.py in results/device.py's tests: Parking's run ends at
# once as a finished run, Country Road's reaches step 10 and would take days for the rest.
DEVICE_STUB = '''import json, pathlib, sys, time
args = dict(zip(sys.argv[1::2], sys.argv[2::2]))
out = pathlib.Path(args["--out"])
(out / "argv.json").write_text(json.dumps(sys.argv[1:]))
(out / "train.csv").write_text("step,episode,return,length,failure\\n10,1,0.5,10,0\\n")
if args["--env"] == "countryroad":
    time.sleep(600)
config = {"env": args["--env"], "extractor": args["--extractor"], "seed": int(args["--seed"]),
          "steps": int(args["--steps"]), "commit": "ca74016" + "0" * 33, "hardware": "cuda: stub"}
(out / "config.json").write_text(json.dumps(config))
(out / "evals.csv").write_text("step,episodes,return_mean\\n")
(out / "agent.pt").write_bytes(b"agent")
print("step 100,000/100,000 | done")
'''


def test_device_train_returns_the_finished_runs_and_stops_one_that_cannot_end_in_time(
        tmp_path, monkeypatch):
    """results/device.py train starts each run as campaign.sh queues it, on the GPU; the run
    whose rate says it cannot end within the call is stopped (its process killed) and left out;
    a finished one comes back as RUN.tar with exactly the files `import` takes."""
    device = load_script("results/device.py")
    code, out = tmp_path / "code", tmp_path / "out"
    code.mkdir()
    (code / "lffds.py").write_text(DEVICE_STUB)
    monkeypatch.setattr(device, "CAMPAIGN", tmp_path / "campaign")
    monkeypatch.setattr(device, "STAGE", tmp_path / "stage")  # nothing prepared
    with pytest.raises(SystemExit, match="is not a git checkout of ca74016 here"):
        device.train(100, ["parking-cnn-s0"], out)
    monkeypatch.setattr(device, "code_folder", lambda commit: code)
    t0 = time.monotonic()
    device.train(40, ["countryroad-cnn-s0", "parking-cnn-s0"], out, tick=0.2, settle=1.0,
                 reserve=35.0)
    assert time.monotonic() - t0 < 30  # the slow run was stopped, not waited for
    assert sorted(p.name for p in out.iterdir()) == ["device.txt", "parking-cnn-s0.tar"]
    with tarfile.open(out / "parking-cnn-s0.tar") as tar:
        assert sorted(tar.getnames()) == sorted(device.RETURNED)
    argv = json.loads((tmp_path / "campaign" / "parking-cnn-s0" / "argv.json").read_text())
    assert argv == ["--env", "parking", "--extractor", "cnn", "--seed", "0", "--steps", "100000",
                    "--eval-every", "10000", "--checkpoint-every", "10000", "--device", "cuda",
                    "--threads", "1", "--out", str(tmp_path / "campaign" / "parking-cnn-s0")]
    report = (out / "device.txt").read_text()
    assert "parking-cnn-s0: finished" in report
    assert "countryroad-cnn-s0: stopped after" in report and "at step 10" in report
    for runs, accepted in ((["countryroad-lffds-s0-200k"], "Parking's or Country Road's"),
                           (["highway-cnn-s0"], "Parking's or Country Road's"),
                           (["parking-cnn-s9"], "expected one run of the queue"),
                           (["parking-cnn-s1"] * 2, "at most 7 different runs")):
        with pytest.raises(SystemExit, match=re.escape(accepted)):
            device.train(100, runs, out)


def test_device_import_takes_a_returned_run_and_refuses_a_foreign_or_started_one(tmp_path,
                                                                                 monkeypatch):
    """results/device.py import unpacks RUN.tar into $CAMPAIGN/RUN, where campaign.sh counts it
    done; a tar of other files, of another run's settings or commit, or of a run started here is
    refused in one line that names it, and nothing of it is written."""
    device = load_script("results/device.py")
    monkeypatch.setattr(device, "CAMPAIGN", tmp_path / "campaign")
    good = {"env": "parking", "extractor": "siren", "seed": 2, "steps": 100000,
            "commit": "ca74016" + "0" * 33, "hardware": "cuda: NVIDIA H100 80GB HBM3"}

    def returned(run, config=good, extra=None):
        folder = tmp_path / f"files-{len(list(tmp_path.glob('files-*')))}"
        (folder / run).mkdir(parents=True)
        for name in device.RETURNED:
            (folder / run / name).write_text(json.dumps(config) if name == "config.json" else "x")
        with tarfile.open(folder / f"{run}.tar", "w") as tar:
            for name in device.RETURNED:
                tar.add(folder / run / name, arcname=name)
            if extra:
                tar.add(folder / run / "agent.pt", arcname=extra)
        return folder

    for folder, why in ((returned("parking-siren-s2", extra="../evil.py"), "expected the files"),
                        (returned("parking-siren-s2", {**good, "seed": 1}),
                         "seed 1 (queued: 2)"),
                        (returned("parking-siren-s2", {**good, "commit": "8033e5c"}),
                         "commit '8033e5c' (queued: ca74016)")):
        with pytest.raises(SystemExit, match=re.escape(why)) as e:
            device.import_runs(folder)
        assert str(e.value).count("\n") == 0 and "parking-siren-s2.tar is not imported" in str(
            e.value)
        assert not (tmp_path / "campaign").exists() and not (tmp_path / "evil.py").exists()
    device.import_runs(returned("parking-siren-s2"))
    run = tmp_path / "campaign" / "parking-siren-s2"
    assert sorted(p.name for p in run.iterdir()) == sorted(device.RETURNED)
    assert json.loads((run / "config.json").read_text()) == good
    with pytest.raises(SystemExit, match="holds a run started here"):
        device.import_runs(returned("parking-siren-s2"))


# =============================================================================================
# the comparison extractors: Flat, CNN, Positional+DS, SIREN+DS
# =============================================================================================

ENVS = list(ENV_SHAPES)
PHIS = ("lffds", "ds", "positional", "siren")


def space(env_name):
    return obs_space(*ENV_SHAPES[env_name])


B_CUT = {"parking": 30.0, "countryroad": 30.0, "highway": 3.0}


def deep_sets(name, env_name):
    return make_extractor(name, space(env_name), env_name)


def extractor(name, env_name):
    return make_extractor(name, space(env_name), env_name)


def batch(env_name, size=16, seed=0, empty=False):
    """Observations as the envs emit them: present rows first, nearest first, empty rows zero."""
    g = torch.Generator().manual_seed(seed)
    n_slots, n_state, n_features = ENV_SHAPES[env_name]
    objects = torch.zeros(size, n_slots, 1 + n_features)
    state = torch.rand(size, n_state, generator=g) * 2 - 1
    if empty:
        return {"state": state, "objects": objects}
    (x_lo, x_hi, y_lo, y_hi), (sx, sy) = ENV_FACTS[env_name].box, ENV_FACTS[env_name].scale
    for b in range(size):
        n = int(torch.randint(1, n_slots + 1, (1,), generator=g))
        x = x_lo + (x_hi - x_lo) * torch.rand(n, generator=g)  # m
        y = y_lo + (y_hi - y_lo) * torch.rand(n, generator=g)  # m
        order = torch.hypot(x, y).argsort()
        rows = torch.zeros(n, 1 + n_features)
        rows[:, 0], rows[:, 1], rows[:, 2] = 1.0, x / sx, y / sy
        if env_name == "highway":
            rows[:, 3:] = torch.rand(n, n_features - 2, generator=g) * 2 - 1  # dv_x, dv_y, heading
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
        assert out.shape == (16, net.features_dim) and torch.isfinite(out).all()
    out = net(batch(env_name, seed=1))
    out.square().mean().backward()
    grads = [p.grad for p in net.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)


def test_features_dims_follow_table_iii():
    # rho / FC output width plus state' (the state itself on the cone envs, FC(64) on highway).
    expected = {"parking": (128 + 2, 256 + 2), "countryroad": (128 + 4, 256 + 4),
                "highway": (256 + 64, 256 + 64)}
    for env_name, (ds_dim, baseline_dim) in expected.items():
        assert (deep_sets("positional", env_name).features_dim
                == deep_sets("siren", env_name).features_dim == ds_dim)
        assert (extractor("flat", env_name).features_dim
                == extractor("cnn", env_name).features_dim == baseline_dim)


@pytest.mark.parametrize("env_name", ["parking", "countryroad"])
def test_row_order_matters_to_flat_only(env_name):
    """The cone envs emit rows in the original's array order; nearest first (or any order of the
    present rows) leaves Deep Sets, LFF-DS and CNN unchanged, and only Flat sees the difference."""
    env = lffds.make_env(env_name)
    obs, _ = env.reset(seed=3)
    k = int(obs["objects"][:, 0].sum())
    order = np.argsort(np.hypot(obs["objects"][:k, 1], obs["objects"][:k, 2]),
                       kind="stable")  # nearest first
    assert not np.array_equal(order, np.arange(k))
    nearest = obs["objects"].copy()
    nearest[:k] = obs["objects"][order]
    as_batch = [{"state": torch.as_tensor(obs["state"])[None], "objects": torch.as_tensor(o)[None]}
                for o in (obs["objects"], nearest)]
    torch.manual_seed(0)
    for name in ("lffds", "ds", "cnn", "flat"):
        net = make_extractor(name, env.observation_space, env_name)
        a, b = (net(o) for o in as_batch)
        if name == "flat":
            assert not torch.allclose(a, b)
        else:
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("env_name", ENVS)
def test_flat_sees_presence_flag(env_name):
    torch.manual_seed(0)
    net = extractor("flat", env_name)
    obs = batch(env_name, size=4)
    flipped = {"state": obs["state"], "objects": obs["objects"].clone()}
    flipped["objects"][:, 0, 0] = 0.0  # features kept, only the flag changes
    assert not torch.allclose(net(obs), net(flipped))


def one_object(env_name, x, y, features):
    """Object table (1, N, 1 + F) with a single present object at (x, y) m."""
    sx, sy = ENV_FACTS[env_name].scale
    n_slots, _, n_features = ENV_SHAPES[env_name]
    objects = torch.zeros(1, n_slots, 1 + n_features)
    objects[0, 0] = torch.tensor([1.0, x / sx, y / sy, *features])
    return objects


@pytest.mark.parametrize("env_name, x, y, channel, row, col, shape", [
    # row floor(-3.5 + 30), col floor(10.5 + 30)
    ("parking", 10.5, -3.5, 1, 26, 40, (60, 60)),
    ("parking", -29.5, 29.5, 0, 59, 0, (60, 60)),
    # row floor(-34.5 + 35), col floor(59.5 + 15)
    ("countryroad", 59.5, -34.5, 0, 0, 74, (70, 75)),
    ("countryroad", 0.2, 0.7, 1, 35, 15, (70, 75)),
])
def test_cnn_grid_places_cone(env_name, x, y, channel, row, col, shape):
    net = extractor("cnn", env_name)
    types = (1.0, 0.0) if channel == 0 else (0.0, 1.0)  # object columns 3 and 4: the cone's type
    grid = net.grid(one_object(env_name, x, y, types))
    assert grid.shape == (1, 2, *shape)  # the original's images: (2, 60, 60) and (2, 70, 75)
    assert grid[0, channel, row, col] == 1.0 and grid.sum() == 1.0


def test_cnn_grid_highway_cell_channels_and_nearest_wins():
    net = extractor("cnn", "highway")
    assert (net.height, net.width) == (14, 54)  # ceil(40 / 3), ceil(160 / 3)
    sx, sy = ENV_FACTS["highway"].scale
    # Two vehicles in the cell x in [40, 43) m, y in [-5, -2) m: row floor(16 / 3) = 5, col 40.
    # Both row orders: the grid must keep the nearer one by distance, whatever the row order.
    # presence, dx, dy, dv_x, dv_y, heading
    near = torch.tensor([1.0, 40.5 / sx, -4.0 / sy, -0.5, 0.25, 0.1])
    far = torch.tensor([1.0, 42.5 / sx, -4.0 / sy, 0.5, -0.25, -0.1])
    objects = torch.zeros(2, 99, 6)
    objects[0, :2], objects[1, :2] = torch.stack([near, far]), torch.stack([far, near])
    for grid in net.grid(objects):
        assert grid.shape == (6, 14, 54)  # presence, then every feature of the nearest vehicle
        torch.testing.assert_close(grid[:, 5, 40], near)
        assert grid[0].sum() == 1.0 and (grid[1:].abs().sum(dim=0) > 0).sum() == 1


def test_cnn_grid_drops_outside_and_shares_cells():
    net = extractor("cnn", "parking")
    objects = torch.zeros(2, 100, 5)
    objects[0, :3] = torch.tensor([[1.0, 31 / 30, 0.0, 1.0, 0.0],      # beyond x_hi = 30 m
                                   [1.0, 0.0, -30.5 / 30, 1.0, 0.0],  # beyond y_lo = -30 m
                                   [0.0, 0.0, 0.0, 1.0, 0.0]])        # absent row
    objects[1, :3] = torch.tensor([[1.0, 5.2 / 30, 5.2 / 30, 1.0, 0.0],  # three cones in one cell
                                   [1.0, 5.7 / 30, 5.9 / 30, 1.0, 0.0],
                                   [1.0, 5.5 / 30, 5.5 / 30, 0.0, 1.0]])
    grid = net.grid(objects)
    assert grid[0].sum() == 0.0
    assert grid[1, :, 35, 35].tolist() == [1.0, 1.0] and grid[1].sum() == 2.0


@pytest.mark.parametrize("env_name", ENVS)
@pytest.mark.parametrize("name", ["lffds", "ds", "cnn"])
def test_a_row_is_present_when_its_flag_is_above_0_in_deep_sets_and_the_cnn(name, env_name):
    """One presence rule, the original's (flag > 0, LFF-DS's batchify_set): rows flagged -1, 0
    or NaN change nothing, though they hold objects that count when flagged 1; a row flagged 0.3
    counts as if flagged 1 (in the CNN's grid but for Highway's presence channel, the per-cell
    maximum of the flag itself, which reads 0.3)."""
    torch.manual_seed(0)
    net = extractor(name, env_name)
    obs = batch(env_name, size=4)
    flag_one = obs["objects"]
    flag_one[:, 20:] = 0.0  # room for the absent rows
    kept = flag_one.clone()
    kept[:, 0, 0] = 0.3  # each sample's nearest object
    flagged = kept.clone()
    flagged[:, 20:23] = batch(env_name, size=4, seed=1)["objects"][:, :3]  # other objects ...
    flagged[:, 20:23, 0] = torch.tensor([-1.0, 0.0, math.nan])  # ... flagged absent
    counted, dropped = flagged.clone(), flag_one.clone()
    counted[:, 20:23, 0], dropped[:, 0, 0] = 1.0, 0.0

    def out(objects):
        return (net.grid(objects) if name == "cnn"
                else net({"state": obs["state"], "objects": objects}))

    assert torch.equal(out(flagged), out(kept))  # -1, 0 and NaN: absent
    assert not torch.equal(out(counted), out(kept))  # what absent rows would have changed
    keep = ([c for c, column in enumerate(net.max_cols + net.nearest_cols) if column != 0]
            if name == "cnn" else slice(None))  # the CNN's channels but the flag's own
    assert torch.equal(out(kept)[:, keep], out(flag_one)[:, keep])  # 0.3: present, as 1
    assert not torch.equal(out(dropped)[:, keep], out(flag_one)[:, keep])


def test_cnn_grid_cell_override_and_limit():
    net = CNNExtractor(space("parking"), "parking", cell=1.5)
    assert (net.height, net.width) == (40, 40)
    assert torch.isfinite(net(batch("parking", size=2))).all()
    with pytest.raises(ValueError, match="36 x 36"):  # 8x8/4 -> 4x4/2 -> 3x3/1 needs 36 cells
        CNNExtractor(space("parking"), "parking", cell=2.0)
    with pytest.raises(ValueError, match="2 x 43"):  # 1x7/3 twice, then 2x3/2
        CNNExtractor(space("highway"), "highway", cell=4.0)
    with pytest.raises(ValueError, match="grid_cell=1.0.*cnn"):
        lffds.Config(extractor="flat", grid_cell=1.0).resolved()
    with pytest.raises(ValueError, match="'gnn'"):
        make_extractor("gnn", space("parking"), "parking")
    with pytest.raises(ValueError, match="'fourier'"):
        make_phi("fourier", 4, (64, 32), 30.0)
    with pytest.raises(ValueError, match="'racetrack'"):
        make_extractor("cnn", space("parking"), "racetrack")


@pytest.mark.parametrize("in_features, out_features, b_cut",
                         [(4, 64, 30.0), (4, 128, 3.0), (3, 20, 10.0)])
def test_positional_encoding_closed_form_and_fixed(in_features, out_features, b_cut):
    enc = PositionalEncoding(in_features, out_features, b_cut)
    assert (count_parameters(enc) == 0 and len(list(enc.parameters())) == 0
            and "freqs" in dict(enc.named_buffers()))
    x = torch.rand(7, in_features, dtype=torch.float64) * 2 - 1
    out = enc.double()(x)
    assert out.shape == (7, out_features)
    n = math.ceil(out_features / (2 * in_features))
    freqs = np.geomspace(1.0, b_cut, n)  # log-spaced from 1 to b_cut, both ends included
    expected = []
    for f in freqs:
        expected += [torch.sin(f * math.pi * x[:, i]) for i in range(in_features)]
        expected += [torch.cos(f * math.pi * x[:, i]) for i in range(in_features)]
    torch.testing.assert_close(out, torch.stack(expected[:out_features], dim=-1), rtol=0,
                               atol=1e-5)


def test_siren_init_ranges():
    torch.manual_seed(0)
    first, hidden = SirenLayer(4, 64, is_first=True), SirenLayer(64, 32)
    w = first.linear.weight
    assert w.abs().max() <= 1 / 4 and w.abs().max() > 0.9 / 4
    bound = math.sqrt(6 / 64) / 30.0
    assert (hidden.linear.weight.abs().max() <= bound
            and hidden.linear.weight.abs().max() > 0.9 * bound)
    x = torch.rand(5, 4)
    torch.testing.assert_close(first(x), torch.sin(30.0 * (x @ w.T + first.linear.bias)))
    phi = make_phi("siren", 4, (64, 32, 128), 30.0)
    assert [type(m) for m in phi] == [SirenLayer] * 3 and phi[0].linear.weight.abs().max() <= 1 / 4


@pytest.mark.parametrize("omega", [30.0, 1.0])
def test_siren_omega_sets_the_later_layers_by_sirens_formulas(omega):
    """siren_omega is omega_0 of every SIREN layer after the first (the first keeps 30): each
    layer's weights U(-1/in, 1/in) first, U(-sqrt(6/in)/omega_0, +) after (Sitzmann et al. 2020,
    Sec. 3.2), and phi's forward the composition of sin(omega_0 (W x + b)), written out here."""
    torch.manual_seed(0)
    phi = make_phi("siren", 4, (64, 32, 128), 30.0, siren_omega=omega)
    assert [layer.omega_0 for layer in phi] == [30.0, omega, omega]
    for k, layer in enumerate(phi):
        n_in = layer.linear.in_features
        bound = 1 / n_in if k == 0 else math.sqrt(6 / n_in) / omega
        top = layer.linear.weight.abs().max().item()
        assert 0.9 * bound < top <= bound
    x = torch.rand(7, 4) * 2 - 1
    h = x.double()
    for k, layer in enumerate(phi):
        w, b = layer.linear.weight.double(), layer.linear.bias.double()
        h = torch.sin((30.0 if k == 0 else omega) * (h @ w.T + b))
    torch.testing.assert_close(phi(x).double(), h, rtol=0, atol=1e-4)
    # the setting reaches both extractors of the agent, and only SIREN+DS reads it
    cfg = lffds.Config(env="parking", extractor="siren", siren_omega=omega).resolved()
    agent = lffds.make_sac(cfg, space("parking"), 2)
    for net in (agent.actor, agent.critic, agent.critic_target):
        assert [layer.omega_0 for layer in net.extractor.phi] == [30.0, omega, omega]


def test_siren_verdict_applies_issue_53s_collapse_rule_and_chooses_the_default(tmp_path, capsys):
    """results/siren_updates.py --verdict: collapsed when an evaluation after 20k fails in more
    than 90 % of its episodes or the median Q at a checkpoint exceeds 100; a reading holds when
    each of its seeds finished without; the default is the reading that holds (30 when both do),
    none when neither does or a reading is undecided."""
    script = load_script("results/siren_updates.py")

    def run(root, omega, seed, failures, medians, steps=50_000):
        folder = write_run(root, f"s{seed}-omega{omega:g}", "parking", "siren", seed,
                           {10_000 * (i + 1): 1.0 for i in range(len(failures))}, steps=steps,
                           failure=failures.__getitem__)
        config = json.loads((folder / "config.json").read_text())
        (folder / "config.json").write_text(json.dumps({**config, "siren_omega": omega}))
        for i, m in enumerate(medians):
            script.append_row(folder / "median_q.csv", (10_000 * (i + 1), m, 2 * m, 0.01))
        return folder

    healthy, q = [0.0] * 5, [0.5] * 5
    both = tmp_path / "both"
    for omega in (30.0, 1.0):
        for seed in (1, 2):
            run(both, omega, seed, healthy, q)
    lines, choice = script.verdicts([str(both)])
    assert choice == 30.0 and "siren_omega 30: 2 runs, holds; siren_omega 1: 2 runs, holds" in (
        "\n".join(lines))
    # the same checkpoint measured twice gives one row
    script.append_row(both / "s1-omega1" / "median_q.csv", (10_000, 0.5, 1.0, 0.01))
    assert len((both / "s1-omega1" / "median_q.csv").read_text().splitlines()) == 6

    one = tmp_path / "one"
    run(one, 30.0, 1, healthy, [0.5, 0.5, 133.0])  # collapses by its critic, still running
    run(one, 30.0, 2, healthy, q)
    run(one, 1.0, 1, [0.0, 0.95, 0.0, 0.0, 0.0], q)  # 95 % failed at 20k: not after 20k
    run(one, 1.0, 2, healthy, q)
    lines, choice = script.verdicts([str(one)])
    text = "\n".join(lines)
    assert choice == 1.0, text
    assert "| s1-omega30 | 30 |" in text and "collapsed at step 30,000 (median Q 133)" in text
    assert "Default: siren_omega 1, the reading whose runs do not collapse." in text

    (one / "s2-omega1" / "evals.csv").write_text(  # 30k: 95 % failed
        (one / "s2-omega1" / "evals.csv").read_text().replace("30000,2,1.0,1.0,0.0,",
                                                              "30000,2,1.0,1.0,0.95,"))
    lines, choice = script.verdicts([str(one)])
    assert choice is None and "collapsed at step 30,000 (95 % of its evaluation episodes failed)" \
        in "\n".join(lines) and "Neither reading holds" in lines[-1]

    partial = tmp_path / "partial"  # seed 2 of omega 1 not yet finished
    run(partial, 30.0, 1, healthy, q), run(partial, 30.0, 2, healthy, q)
    run(partial, 1.0, 1, healthy, q), run(partial, 1.0, 2, healthy[:3], q[:3])
    lines, choice = script.verdicts([str(partial)])
    assert choice is None and lines[-1].startswith("No decision yet")
    assert [line for line in lines if line.startswith("| s2-omega1 | 1 |")][0].endswith(
        "| running, holds so far |")


def test_siren_omega_setting_is_checked_recorded_and_read_back(tmp_path, capsys):
    """--siren-omega: a positive finite number, with --extractor siren only, refused in one line
    naming it; config.json records the value a run used (30 when not given); a SIREN+DS
    config.json written before the setting existed reads back as 30, what that code ran."""
    for bad in ("0", "-1", "nan", "inf", "1e39"):
        with pytest.raises(SystemExit) as stop:
            lffds.main(["--env", "parking", "--extractor", "siren", "--siren-omega", bad,
                        "--out", str(tmp_path / "x")])
        assert stop.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].endswith(f"siren_omega={float(bad)!r} is not accepted: expected a number "
                                "from 1.18e-38 to 3.4e+38"), err
    for extractor in ("lffds", "ds", "positional"):
        with pytest.raises(ValueError, match="^siren_omega=1.0 is not accepted: expected only "
                                             "with --extractor siren$"):
            lffds.Config(extractor=extractor, siren_omega=1.0).resolved()
    assert lffds.Config(extractor="siren").resolved().siren_omega == 30.0
    assert lffds.Config(extractor="ds").resolved().siren_omega is None
    for given, recorded in ((["--siren-omega", "1"], 1.0), ([], 30.0)):
        out = tmp_path / f"run{recorded:g}"
        lffds.main(["--env", "parking", "--extractor", "siren", *given, "--steps", "3",
                    "--eval-every", "3", "--eval-episodes", "1", "--threads", "1",
                    "--out", str(out)])
        assert json.loads((out / "config.json").read_text())["siren_omega"] == recorded
        agent, cfg, _ = lffds.load_agent(out / "agent.pt")
        assert cfg.siren_omega == recorded
        assert [layer.omega_0 for layer in agent.actor.extractor.phi] == [30.0, recorded,
                                                                          recorded]
    old = json.loads((HERE / "results/parking-100k/parking-siren-s0/config.json").read_text())
    assert "siren_omega" not in old  # trained at ca74016, before the setting
    settings = {k: v for k, v in old.items() if k not in lffds.PROVENANCE}
    assert lffds.config_from_dict(settings, "old.json").resolved().siren_omega == 30.0


@pytest.mark.parametrize("env_name", ENVS)
def test_parameter_counts(env_name):
    arch = ENV_FACTS[env_name].arch
    counts = {name: count_parameters(deep_sets(name, env_name)) for name in PHIS}
    n_features = ENV_SHAPES[env_name][2]
    lff_layer = count_parameters(LFF(n_features, arch["phi"][0], B_CUT[env_name]))
    assert lff_layer == (n_features + 1) * arch["phi"][0]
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
# experiments: IQM, bootstrap, report, activations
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


def test_iqm_vectorised_over_the_last_axis():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4, 9, 3))
    by_loop = np.array([[np.mean(np.sort(x[i, :, j])[2:7]) for j in range(3)] for i in range(4)])
    np.testing.assert_allclose(iqm(np.swapaxes(x, 1, 2)), by_loop)


# --- bootstrap ------------------------------------------------------------------------------

EXP_IQM = 2 * ((math.log(4 / 3) + 1) * 0.75 - (math.log(4) + 1) * 0.25)
"""Population IQM of Exp(1): E[X | q25 <= X <= q75] = 2 [-(x + 1) e^-x] from ln 4/3 to ln 4."""


def test_bootstrap_coverage_near_nominal():
    # population IQM 50 EXP_IQM (exponential, scale 50), 10 runs
    truth = 50 * EXP_IQM
    rng = np.random.default_rng(123)
    reps = 200
    hits = {0.95: 0, 0.5: 0}
    for rep in range(reps):
        scores = 50 * rng.exponential(size=10)
        for ci in hits:
            _, low, high = bootstrap_ci(scores, n_boot=1000, ci=ci, seed=rep)
            hits[ci] += low <= truth <= high
    assert 0.89 <= hits[0.95] / reps <= 0.995
    assert 0.38 <= hits[0.5] / reps <= 0.62


def test_bootstrap_width_matches_asymptotic_variance():
    # the 25 % trimmed mean of N(0, 1) has asymptotic variance s_w^2 / (1 - 2 * 0.25)^2 / n,
    # s_w^2 the winsorised variance
    q = 0.6744897501960817  # standard normal upper quartile
    pdf = math.exp(-q * q / 2) / math.sqrt(2 * math.pi)
    s_w2 = (0.5 - 2 * q * pdf) + 2 * 0.25 * q * q
    n = 2000
    se = math.sqrt(s_w2 / 0.25 / n)
    x = np.random.default_rng(5).normal(size=n)
    point, low, high = bootstrap_ci(x, n_boot=4000)
    assert point == iqm(x)
    assert (high - low) == pytest.approx(2 * 1.959964 * se, rel=0.15)
    assert low < 0.0 < high


def test_bootstrap_seeded():
    x = np.random.default_rng(2).normal(size=10)
    assert bootstrap_ci(x, seed=3) == bootstrap_ci(x, seed=3)
    assert bootstrap_ci(x, seed=3) != bootstrap_ci(x, seed=4)
    assert bootstrap_ci(np.full(6, 2.5), n_boot=100) == (2.5, 2.5, 2.5)


# --- run folders and report -----------------------------------------------------------------

HEADER = "step,episodes,return_mean,return_std,failure_rate,speed_mean,dx,dy,dyaw,r_pose,returns"


def write_run(root, name, env, extractor, seed, returns_by_step, steps=300_000, b_cut=None,
              speed=None, pose=None, failure=None):
    """One run folder; returns_by_step: {step: mean return}, written as two episodes m -+ 1;
    failure(i): the failure rate of row i (default 0.5 / (i + 1))."""
    run = Path(root) / name
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps(
        {"env": env, "extractor": extractor, "seed": seed, "steps": steps, "b_cut": b_cut,
         "lr": 3e-4}))
    lines = [HEADER]
    for i, (step, mean) in enumerate(returns_by_step.items()):
        v = "" if speed is None else f"{speed + i}"
        dx, dy, dyaw, r_pose = ("", "", "", "") if pose is None else pose(i)
        rate = 0.5 / (i + 1) if failure is None else failure(i)
        lines.append(f"{step},2,{mean},1.0,{rate},{v},{dx},{dy},{dyaw},{r_pose},"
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


def percentile_interval(values, n_boot, decimals=2, seed=0):
    """Independent 95 % percentile bootstrap interval of the IQM, rounded as the report prints it:
    n_boot resamples of len(values) runs drawn with replacement, the draws
    bootstrap_ci's (n_boot rows of indices from numpy's default_rng(seed), the values in the
    order load_runs finds their folders), each resample's trimmed(), and the 2.5 and 97.5 %
    points of their sorted list, interpolated linearly between its neighbours."""
    x = list(values)
    draws = np.random.default_rng(seed).integers(0, len(x), size=(n_boot, len(x)))
    boot = sorted(trimmed([x[i] for i in row]) for row in draws.tolist())

    def point(p):
        h = (n_boot - 1) * p
        k = min(int(h), n_boot - 2)
        return boot[k] + (h - k) * (boot[k + 1] - boot[k])

    return round(point(0.025), decimals), round(point(0.975), decimals)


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
    """Each cell's IQM and 95 % interval as trimmed() and percentile_interval() compute them from
    the runs' values, which the test knows."""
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
        assert (low, high) == percentile_interval(finals, 2000) and low < high
    assert t2["DS"]["Country Road"] == "-"

    t4 = table(text, "Table IV")
    failure = "failure rate ↓ (not in the paper's table)"
    assert list(t4) == ["Δx [m] ↓", "Δy [m] ↓", "Δyaw [deg] ↓", "r_pose ↑", failure]
    ds_failures = [float(read_csv(run / "evals.csv")[-1]["failure_rate"])
                   for run in sorted(Path(root).rglob("*")) if (run / "config.json").exists() and
                   json.loads((run / "config.json").read_text())["env"] == "parking" and
                   json.loads((run / "config.json").read_text())["extractor"] == "ds"]
    assert len(ds_failures) == 4 and len(set(ds_failures)) > 1  # each DS run's last evaluation
    point, low, high, _ = parse(t4[failure]["DS"])
    assert point == pytest.approx(trimmed(ds_failures), abs=0.006)
    assert (low, high) == percentile_interval(ds_failures, 2000) and low < high
    # the synthetic pose depends on the seed only, so each run's final pose is known
    dx_lffds = [0.1 * (s + 1) for s in range(5)]
    point, low, high, _ = parse(t4["Δx [m] ↓"]["LFF-DS"])
    assert point == pytest.approx(trimmed(dx_lffds), abs=0.006)
    assert (low, high) == percentile_interval(dx_lffds, 2000)
    r_ds = [0.85 + 0.01 * s for s in range(4)]
    point, low, high, _ = parse(t4["r_pose ↑"]["DS"])
    assert point == pytest.approx(trimmed(r_ds), abs=0.0006)
    assert (low, high) == percentile_interval(r_ds, 2000, decimals=3)

    t5 = table(text, "Table V")
    assert list(t5) == ["DS", "LFF-DS"]  # Positional+DS and SIREN+DS have no runs
    assert t5["LFF-DS"]["Parking"] == t2["LFF-DS"]["Parking"]

    # per-step curve: at 300k the unfinished run is absent, at 150k only the 50k-grid DS run
    curve = table(text, "Fig. 4 data: evaluation return over training, Parking")
    lffds_300k = [f for s, f in enumerate(park["lffds"]) if s != 3]
    point, low, high, where = parse(curve["300k"]["LFF-DS"])
    assert where == "n=4" and point == pytest.approx(trimmed(lffds_300k), abs=0.006)
    assert (low, high) == percentile_interval(lffds_300k, 2000)
    lffds_200k = [f if s == 3 else f - 0.5 for s, f in enumerate(park["lffds"])]
    point, low, high, where = parse(curve["200k"]["LFF-DS"])
    assert where == "n=5" and point == pytest.approx(trimmed(lffds_200k), abs=0.006)
    assert (low, high) == percentile_interval(lffds_200k, 2000)
    assert parse(curve["150k"]["DS"])[3] == "n=1" and curve["150k"]["LFF-DS"] == "-"

    speed = table(text, "Fig. 5 data: mean velocity [m/s] over training, Country Road")
    point, low, high, _ = parse(speed["300k"]["LFF-DS"])
    assert point == pytest.approx(trimmed([12.0, 13.0, 14.0]))
    assert (low, high) == percentile_interval([12.0, 13.0, 14.0], 2000)



def test_report_follows_highways_failure_rate_and_speed_over_training(tmp_path):
    """Highway's runs get Fig. 5's curves as Country Road's do: the failure rate (a collision or
    off the road) and the mean speed at every evaluation, each cell the IQM over the runs."""
    root = tmp_path / "runs"
    grid = [20_000, 40_000, 60_000, 80_000, 100_000]
    for ex, speeds in (("lffds", [20.0, 22.0, 21.0, 25.0]), ("ds", [19.0, 18.0, 23.0, 20.0])):
        for seed, speed in enumerate(speeds):
            write_run(root, f"{ex}_{seed}", "highway", ex, seed,
                      {s: 30.0 + seed + i for i, s in enumerate(grid)}, steps=100_000,
                      b_cut=3.0, speed=speed)
    write_run(root, "ds_4", "highway", "ds", 4, {}, steps=100_000, b_cut=3.0)  # just started
    out = tmp_path / "out"
    text = report(root, out, n_boot=2000)
    # named by its folder, not by a path of this machine (report.md is committed)
    assert "\nLeft out, no evaluation yet: ds_4\n" in text
    assert (out / "fig5_highway.png").stat().st_size > 0
    assert not (out / "fig5_countryroad.png").exists()
    failure = table(text, "Fig. 5 data: failure rate (a collision or off the road) over training, "
                          "Highway")
    speed = table(text, "Fig. 5 data: mean velocity [m/s] over training, Highway")
    assert list(failure) == list(speed) == ["20k", "40k", "60k", "80k", "100k"]
    for i, step in enumerate(failure):
        # write_run: evaluation i of every run has failure rate 0.5 / (i + 1), speed its own + i
        assert parse(failure[step]["LFF-DS"])[0] == pytest.approx(0.5 / (i + 1), abs=6e-4)
        for agent, speeds in (("LFF-DS", [20.0, 22.0, 21.0, 25.0]),
                              ("DS", [19.0, 18.0, 23.0, 20.0])):
            point, low, high, where = parse(speed[step][agent])
            assert where == "n=4" and point == pytest.approx(trimmed(speeds) + i, abs=0.006)
            assert min(speeds) + i - 0.006 <= low <= point <= high <= max(speeds) + i + 0.006
    assert "Country Road" not in text.split("## Fig. 5")[1]


def test_report_names_the_evaluations_where_two_agents_intervals_are_apart(tmp_path):
    """Beside P(X > Y), the evaluations at which the IQM intervals of X and Y do not overlap: X's
    four runs end every run of Y's above at 100k, equal at 200k, below at 300k; at 150k, which
    seed 0 of each has alone, one run's interval is no test."""
    root = tmp_path / "runs"
    for seed in range(4):
        d = 0.1 * seed
        write_run(root, f"lffds_{seed}", "parking", "lffds", seed,
                  {100_000: 5.0 + d, **({150_000: 9.0} if seed == 0 else {}), 200_000: 3.0 + d,
                   300_000: 1.0 + d})
        write_run(root, f"ds_{seed}", "parking", "ds", seed,
                  {100_000: 1.0 + d, **({150_000: 0.0} if seed == 0 else {}), 200_000: 3.0 + d,
                   300_000: 5.0 + d})
    rows = table(report(root, tmp_path / "out", n_boot=2000), "Probability of improvement", key=1)
    assert rows["LFF-DS > DS"]["IQM intervals apart"] == (
        "X above at 100k; below at 300k (of 3 evaluations; 1 with one run untested)")
    assert parse(rows["LFF-DS > DS"]["P(X > Y) [95 % CI]"])[0] == 0.0  # every final below


def test_report_compares_the_failure_rate_lower_better_and_the_speed_higher_better(tmp_path):
    """Country Road's 200k claim is in Fig. 5's two objectives: the report's P(X > Y) of the final
    failure rate is the chance that a run of X fails less often (a count over the run pairs), of
    the mean speed that it drives faster, and the intervals column says better or worse; Parking,
    without Fig. 5, gets neither table."""
    root = tmp_path / "runs"
    failure = {"lffds": [0.1, 0.15, 0.2, 0.25], "ds": [0.7, 0.8, 0.9, 1.0]}
    for ex, rates in failure.items():
        for seed, rate in enumerate(rates):
            write_run(root, f"{ex}_{seed}", "countryroad", ex, seed,
                      {100_000: 10.0 + seed, 200_000: 20.0 + seed},
                      speed=15.0 if ex == "ds" else 10.0 + 2 * seed,  # one LFF-DS faster
                      failure=lambda i, rate=rate: rate)
        write_run(root, f"park_{ex}", "parking", ex, 0, {100_000: 1.0})
    text = report(root, tmp_path / "out", n_boot=2000)
    fail = table(text, "Probability of improvement, final failure rate", key=1)["LFF-DS > DS"]
    assert parse(fail["P(X > Y) [95 % CI]"])[:3] == (1.0, 1.0, 1.0)  # every LFF-DS fails less
    assert fail["Env"] == "Country Road" and fail["interval above 0.5"] == "yes"
    assert fail["IQM intervals apart"] == "X worse at none; better at 100k, 200k (of 2 evaluations)"
    speed = table(text, "Probability of improvement, final mean speed", key=1)["LFF-DS > DS"]
    # speeds 10, 12, 14, 16 (+1 at 200k) against 15 (16): a count over the run pairs
    assert parse(speed["P(X > Y) [95 % CI]"])[0] == pytest.approx(1 / 4, abs=0.006)
    assert speed["interval above 0.5"] == "no"
    assert speed["IQM intervals apart"] == "X better at none; worse at none (of 2 evaluations)"
    ret = table(text, "Probability of improvement, final evaluation return", key=0)
    assert set(ret) == {"Parking", "Country Road"}  # one row each (key: the env)


def test_report_probability_of_improvement_counts_run_pairs(tmp_path):
    """The report's P(X > Y) of each pair the paper compares, against a count over every pair of
    final returns."""
    root, park = make_runs(tmp_path)
    # one run: above some, below some
    write_run(root / "parking", "flat_0", "parking", "flat", 0, {300_000: 6.0})
    rows = table(report(root, tmp_path / "out", n_boot=2000), "Probability of improvement", key=1)
    # Parking only: Country Road has LFF-DS alone
    assert list(rows) == ["LFF-DS > DS", "LFF-DS > Flat", "DS > Flat"]
    for pair, (x, y) in {"LFF-DS > DS": (park["lffds"], park["ds"]),
                         "LFF-DS > Flat": (park["lffds"], [6.0]),
                         "DS > Flat": (park["ds"], [6.0])}.items():
        point, low, high, where = parse(rows[pair]["P(X > Y) [95 % CI]"])
        count = (sum(1.0 if a > b else 0.5 if a == b else 0.0 for a in x for b in y)
                 / (len(x) * len(y)))
        assert point == pytest.approx(count, abs=0.006) and low <= point <= high
        assert where.startswith(f"n={len(x)} vs {len(y)}")
        # Flat's one run has an interval of its value alone: neither test is made
        assert rows[pair]["interval above 0.5"] == (
            "no test: one run of Flat" if len(y) == 1 else "yes" if low > 0.5 else "no")
        assert (rows[pair]["IQM intervals apart"] == "no test: one run") == (len(y) == 1)
    # every LFF-DS run ends above every DS run
    assert rows["LFF-DS > DS"]["interval above 0.5"] == "yes"
    assert 6.0 in park["ds"]  # DS > Flat holds a tie, which counts one half


def test_probability_of_improvement_is_rliables():
    """P(X > Y) and its 95 % interval against rliable's own on made-up scores
    (tests/make_rliable_reference.py): the point to rounding, the interval's ends equal (they are
    atoms of the statistic's lattice, multiples of 1 / (2 n_x n_y), where both 50,000-resample
    bootstraps land alike)."""
    data = json.loads((HERE / "tests" / "data" / "rliable_poi.json").read_text())
    assert len(data["cases"]) >= 6
    for name, case in data["cases"].items():
        point, low, high = lffds.improvement_ci(case["x"], case["y"], n_boot=data["reps"],
                                                ci=data["confidence"])
        assert point == pytest.approx(case["point"], abs=1e-12), name
        assert (low, high) == pytest.approx(tuple(case["interval"]), abs=1e-9), name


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


def test_report_keeps_runs_of_other_settings_apart_naming_what_differs(tmp_path):
    """A cell pools the runs whose settings agree but for the seed: two readings of SIREN+DS
    become two agents named by their siren_omega, and a run whose config.json leaves a setting
    out is read with that setting's default (SIREN+DS written before siren_omega: 30)."""
    root = tmp_path / "runs"
    for seed in range(2):
        write_run(root, f"siren1_{seed}", "parking", "siren", seed, {100_000: 1.0 + seed})
        new30 = write_run(root, f"siren30_{seed}", "parking", "siren", seed,
                          {100_000: 3.0 + seed})
        if seed:  # the other seed's config.json names siren_omega 30, as a run of today writes
            config = json.loads((new30 / "config.json").read_text())
            (new30 / "config.json").write_text(json.dumps({**config, "siren_omega": 30}))
        config = json.loads((root / f"siren1_{seed}" / "config.json").read_text())
        (root / f"siren1_{seed}" / "config.json").write_text(
            json.dumps({**config, "siren_omega": 1.0}))
    write_run(root, "lr", "parking", "ds", 0, {100_000: 5.0})
    odd = write_run(root, "lr2", "parking", "ds", 1, {100_000: 7.0})
    config = json.loads((odd / "config.json").read_text())
    (odd / "config.json").write_text(json.dumps({**config, "lr": 0.1, "gamma": 0.5}))
    t5 = table(report(root, tmp_path / "out", n_boot=500), "Table V")
    assert list(t5) == ["DS (gamma=0.5, lr=0.1)", "DS (gamma=0.95, lr=0.0003)",
                        "SIREN+DS (siren_omega=1)", "SIREN+DS (siren_omega=30)"]
    assert parse(t5["SIREN+DS (siren_omega=1)"]["Parking"])[:3] == (1.5, 1.0, 2.0)
    assert parse(t5["SIREN+DS (siren_omega=30)"]["Parking"])[:3] == (3.5, 3.0, 4.0)
    assert parse(t5["DS (gamma=0.5, lr=0.1)"]["Parking"])[0] == 7.0


def test_load_runs_errors_name_the_file(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="no runs in .*empty"):
        (tmp_path / "empty").mkdir()
        load_runs(tmp_path / "empty")
    run = write_run(tmp_path, "bad", "parking", "ds", 0, {100_000: 5.0, 200_000: 6.0})
    assert load_runs(run)[0]["evals"]["step"].tolist() == [100_000, 200_000]
    (run / "config.json").write_text(json.dumps({"env": "parkin", "extractor": "ds", "seed": 0,
                                                 "steps": 10, "b_cut": None}))
    with pytest.raises(ValueError, match="no run in .*bad can be read"):
        load_runs(run)
    assert f"warning: {run / 'config.json'}: env='parkin'" in capsys.readouterr().err


def test_report_leaves_out_a_run_it_cannot_read_naming_the_file(tmp_path, capsys):
    root = tmp_path / "runs"
    good = write_run(root, "good", "parking", "ds", 0, {100_000: 5.0, 200_000: 6.0})
    number = write_run(root, "number", "parking", "ds", 1, {100_000: 5.0})
    (number / "evals.csv").write_text(
        (number / "evals.csv").read_text().replace(",2,5.0,", ",2,five,"))
    cut = write_run(root, "cut", "parking", "ds", 2, {100_000: 5.0})
    (cut / "config.json").write_text((cut / "config.json").read_text()[:-10])
    foreign = root / "foreign"
    foreign.mkdir()
    (foreign / "config.json").write_text(json.dumps({"name": "another tool's run"}))
    incomplete = write_run(root, "incomplete", "parking", "ds", 3, {100_000: 5.0})
    (incomplete / "evals.csv").unlink()
    text = report(root, tmp_path / "out", n_boot=200)
    t2 = table(text, "Table II")
    assert list(t2) == ["DS"] and parse(t2["DS"]["Parking"])[::3] == (6.0, "n=1, 200k")
    err = capsys.readouterr().err
    for words in (f"{number / 'evals.csv'}: return_mean='five' in the row of step 100000: "
                  "expected a finite number",
                  f"{cut / 'config.json'}: not a run's settings",
                  f"{foreign / 'config.json'}: env=None",
                  f"{incomplete / 'evals.csv'}: missing"):
        assert f"warning: {words}" in err and err.count(words) == 1, (words, err)
    assert len(err.strip().splitlines()) == 4 and str(good) not in err


def test_report_leaves_a_run_with_a_bad_step_or_a_non_finite_number_out_of_every_table(tmp_path,
                                                                                       capsys):
    """A step of inf or 1e30 raised OverflowError, 300.7 was read as 300; nan in one run's last
    return_mean gave Table II n=1 beside Table IV's n=2, 1e999 dropped Table II: now a warning
    names the file and the run is left out of every table alike."""
    root = tmp_path / "runs"
    runs = [write_run(root, f"s{seed}", "parking", "ds", seed,
                      {100_000: 5.0 + seed, 200_000: 6.0 + seed},
                      pose=lambda i: (0.1, 0.05, 2.0, 0.95)) for seed in range(3)]
    evals = runs[2] / "evals.csv"
    good = evals.read_text()
    for old, new, words in (("200000,2,8.0,", "200000,2,nan,",
                             "return_mean='nan' in the row of step 200000"),
                            ("200000,2,8.0,", "200000,2,1e999,", "return_mean='1e999'"),
                            ("7.0 9.0", "7.0 inf", "returns='7.0 inf'"),
                            ("200000,2,8.0,", "inf,2,8.0,",
                             "step='inf' in a row: expected a whole number"),
                            ("200000,2,8.0,", "300.7,2,8.0,", "step='300.7'"),
                            ("200000,2,8.0,", "1e30,2,8.0,",
                             "step='1e30': expected at most the run's steps=300000")):
        evals.write_text(good.replace(old, new))
        text = report(root, tmp_path / "out", n_boot=100)
        assert f"warning: {evals}: {words}" in capsys.readouterr().err
        assert "(n=2, 200k)" in table(text, "Table II")["DS"]["Parking"]
        assert all("(n=2, 200k)" in row["DS"] for row in table(text, "Table IV").values())


def test_report_counts_a_run_found_twice_once(tmp_path, capsys):
    root = tmp_path / "runs"
    first = write_run(root / "a", "parking-ds-s0", "parking", "ds", 0,
                      {100_000: 5.0, 200_000: 6.0})
    stale = write_run(root / "b", "parking-ds-s0", "parking", "ds", 0, {100_000: 5.0})  # a copy
    write_run(root / "b", "parking-ds-s1", "parking", "ds", 1, {100_000: 7.0, 200_000: 8.0})
    text = report(root, tmp_path / "out", n_boot=200)
    assert parse(table(text, "Table II")["DS"]["Parking"])[::3] == (7.0, "n=2, 200k")
    assert (f"warning: {stale.resolve()}: parking/ds seed 0 with the same settings as "
            f"{first.resolve()}, its evaluations are {first.resolve()}'s first: counted once, as "
            in capsys.readouterr().err)
    assert ("Counted once, as the furthest evaluated (one seed with the same settings found "
            "twice): b/parking-ds-s0 as a/parking-ds-s0 (its first evaluations)\n") in text
    assert [run["path"] for run in load_runs(root)][0] == first.resolve()


def test_report_counts_a_100k_run_and_its_continuation_to_200k_once(tmp_path, capsys):
    """Issue 55's 200k runs beside the 100k runs they continue (`--report results/parking-100k
    results/parking-200k`): one run each, its Table II cell and curve to 200k, not a second agent
    split by the planned steps; a run whose first evaluations differ (another machine's rounding)
    is counted once too, the report saying at which step they part."""
    root = tmp_path / "results"
    r100 = {s * 10_000: 1.0 + 0.1 * s for s in range(1, 11)}
    r200 = r100 | {s * 10_000: 3.0 + 0.1 * s for s in range(11, 21)}
    for seed in range(3):
        write_run(root / "parking-100k", f"parking-lffds-s{seed}", "parking", "lffds", seed,
                  {k: v + seed for k, v in r100.items()}, steps=100_000)
        write_run(root / "parking-200k", f"parking-lffds-s{seed}-200k", "parking", "lffds", seed,
                  {k: v + seed + 0.5 * (seed == 2 and k >= 30_000) for k, v in r200.items()},
                  steps=200_000)
    write_run(root / "parking-100k", "parking-ds-s0", "parking", "ds", 0, r100, steps=100_000)
    text = report(root, tmp_path / "out", n_boot=200)
    cell = parse(table(text, "Table II")["LFF-DS"]["Parking"])
    # 200k's returns 5, 6, 7.5 (three runs: the IQM trims none)
    assert cell[0] == round((5.0 + 6.0 + 7.5) / 3, 2) and cell[3] == "n=3, 200k"
    assert parse(table(text, "Table II")["DS"]["Parking"])[3] == "n=1, 100k"
    curve = table(text, "Fig. 4 data: evaluation return over training, Parking")
    assert list(curve)[-1] == "200k" and curve["200k"]["DS"] == "-"
    assert "(n=3)" in curve["150k"]["LFF-DS"] and "(n=1)" in curve["100k"]["DS"]
    assert ("parking-100k/parking-lffds-s0 as parking-200k/parking-lffds-s0-200k (its first "
            "evaluations); ") in text
    assert ("parking-100k/parking-lffds-s2 as parking-200k/parking-lffds-s2-200k (which differs "
            "from it at 30k)") in text
    err = capsys.readouterr().err
    assert "its evaluations differ from" in err and "'s at step 30000: counted once" in err
    assert len(err.strip().splitlines()) == 3


def test_report_reads_evals_columns_by_name_and_refuses_other_columns(tmp_path, capsys):
    """A header reordered to return_mean,episodes,step,... gave `7.00 (n=1, 7)`: the step was read
    from column 0. Columns are read by name; a header of other columns (one missing, one added,
    one twice) leaves its run out, the warning naming the file."""
    root = tmp_path / "runs"
    moved = write_run(root, "moved", "parking", "ds", 0, {100_000: 5.0, 200_000: 7.0})
    rows = [line.split(",") for line in (moved / "evals.csv").read_text().splitlines()]
    (moved / "evals.csv").write_text("".join(",".join([r[2], r[1], r[0], *r[3:]]) + "\n"
                                             for r in rows))
    others = {}
    for seed, header in enumerate((HEADER.replace(",dyaw", ""), HEADER + ",extra",
                                   HEADER.replace("return_std", "return_mean")), 1):
        run = write_run(root, f"other{seed}", "parking", "ds", seed, {100_000: 9.0})
        (run / "evals.csv").write_text((run / "evals.csv").read_text().replace(HEADER, header))
        others[run / "evals.csv"] = header
    text = report(root, tmp_path / "out", n_boot=200)
    assert parse(table(text, "Table II")["DS"]["Parking"])[::3] == (7.0, "n=1, 200k")
    err = capsys.readouterr().err
    for path, header in others.items():
        assert (f"warning: {path}: columns {header}: expected {HEADER}, each once, in any order: "
                "left out of the report") in err, err


def test_report_final_is_the_largest_step_and_a_step_twice_is_refused(tmp_path, capsys):
    """Rows of steps 200k then 100k gave Table II step 100k's value (the last row), and two rows of
    one step gave Table II one value and Fig. 4 another: rows are ordered by step, and a step
    twice leaves its run out, the warning naming the file."""
    root = tmp_path / "runs"
    write_run(root, "late", "parking", "ds", 0, {200_000: 7.0, 100_000: 5.0})
    twice = write_run(root, "twice", "parking", "ds", 1, {100_000: 1.0, 200_000: 2.0})
    (twice / "evals.csv").write_text((twice / "evals.csv").read_text().replace("100000,",
                                                                               "200000,"))
    text = report(root, tmp_path / "out", n_boot=200)
    assert parse(table(text, "Table II")["DS"]["Parking"])[::3] == (7.0, "n=1, 200k")
    fig4 = table(text, "Fig. 4 data: evaluation return over training, Parking")
    assert {step: parse(row["DS"])[0] for step, row in fig4.items()} == {"100k": 5.0,
                                                                         "200k": 7.0}
    assert (f"warning: {twice / 'evals.csv'}: step=200000 in two rows: expected one evaluation "
            "a step" in capsys.readouterr().err)


def test_report_refuses_a_row_of_a_cell_too_many_or_too_few_naming_its_line(tmp_path, capsys):
    """A row with a cell too many or too few was dropped without a word; now its run is left out,
    the warning naming the file and the row's line (blank lines counted, as an editor shows)."""
    root = tmp_path / "runs"
    write_run(root, "good", "parking", "ds", 0, {100_000: 5.0})
    bad = {}
    for seed, (old, new, line, cells) in enumerate(((",2,7.0,", ",2,7.0,1,", 3, 12),
                                                    (",2,7.0,1.0,", ",2,7.0,", 4, 10)), 1):
        run = write_run(root, f"cells{seed}", "parking", "ds", seed, {100_000: 6.0, 200_000: 7.0})
        text = (run / "evals.csv").read_text().replace(old, new)
        (run / "evals.csv").write_text(text if line == 3 else text.replace("\n", "\n\n", 1))
        bad[run / "evals.csv"] = f"line {line} has {cells} cells: expected 11, one a column"
    assert parse(table(report(root, tmp_path / "out", n_boot=200), "Table II")["DS"]["Parking"]
                 )[::3] == (5.0, "n=1, 100k")
    err = capsys.readouterr().err
    for path, words in bad.items():
        assert f"warning: {path}: {words}: left out of the report" in err, err


def test_report_reads_a_runs_settings_as_the_command_line_does(tmp_path, capsys):
    """A config.json of b_cut NaN or true is checked as the command line's: the run is left out,
    named, and not counted in the header; b_cut 30 is the command line's 30.0, not another setting
    (it split LFF-DS into a one-point b_cut sweep, "LFF-DS (b_cut=30)", out of Table II's tests).
    """
    root = tmp_path / "runs"
    write_run(root, "float", "countryroad", "lffds", 0, {100_000: 5.0}, b_cut=30.0)
    write_run(root, "whole", "countryroad", "lffds", 1, {100_000: 7.0}, b_cut=30)
    nan = write_run(root, "nan", "countryroad", "lffds", 2, {100_000: 9.0}, b_cut=math.nan)
    true = write_run(root, "true", "countryroad", "lffds", 3, {100_000: 9.0}, b_cut=True)
    text = report(root, tmp_path / "out", n_boot=200)
    assert text.splitlines()[2].startswith("2 runs.") and "Fig. 6" not in text
    t2 = table(text, "Table II")
    assert list(t2) == ["LFF-DS"] and parse(t2["LFF-DS"]["Country Road"])[::3] == (6.0,
                                                                                   "n=2, 100k")
    err = capsys.readouterr().err
    for run, words in ((nan, "b_cut=nan is not accepted: expected a number from"),
                       (true, "b_cut=True is not accepted: expected a number or None")):
        assert f"warning: {run / 'config.json'}: {words}" in err, err


def test_report_leaves_out_a_run_of_a_step_or_steps_beyond_an_int64_and_reads_steps_exactly(
        tmp_path, capsys):
    """steps 10^30 in config.json with a step of 10^25 in evals.csv ended the whole report in an
    OverflowError (exit 1, a diverged run's code), and a step of 2^53 + 1 was read as 2^53: such a
    run is left out with a warning naming the file, and a step is read exactly."""
    root = tmp_path / "runs"
    exact = write_run(root, "exact", "parking", "ds", 0, {2**53 + 1: 5.0}, steps=2**63 - 1)
    huge = write_run(root, "huge", "parking", "ds", 1, {10**25: 6.0}, steps=10**30)
    beyond = {}
    for seed, step in enumerate(("1e25", str(2**63 + 1)), 2):
        run = write_run(root, f"beyond{seed}", "parking", "ds", seed, {step: 6.0},
                        steps=2**63 - 1)
        beyond[run / "evals.csv"] = f"step={step!r}: expected at most the run's steps={2**63 - 1}"
    text = report(root, tmp_path / "out", n_boot=200)
    assert parse(table(text, "Table II")["DS"]["Parking"])[::3] == (5.0, f"n=1, {2**53 + 1}")
    assert load_runs(exact)[0]["evals"]["step"].tolist() == [2**53 + 1]
    err = capsys.readouterr().err
    for path, words in ((huge / "config.json",
                         f"steps={10**30} is not accepted: expected at most 2^63 - 1 steps"),
                        *beyond.items()):
        assert f"warning: {path}: {words}" in err, err


def test_report_checks_every_output_before_writing_any(tmp_path):
    """--report R --out O with O/report.md a folder was refused after O/fig4_return.png had been
    written: each output (report.md, every figure) is checked before any is written. A report
    made again in its folder replaces the last one's files."""
    root = tmp_path / "runs"
    write_run(root, "road", "countryroad", "ds", 0, {100_000: 5.0}, speed=10.0)
    for blocked in ("report.md", "fig4_return.png", "fig5_countryroad.png"):
        out = tmp_path / f"out-{blocked}"
        (out / blocked).mkdir(parents=True)
        refused(["--report", root, "--out", out, "--n-boot", "100"],
                f"out='{out}' is not accepted: expected a folder in which the report can write "
                f"{blocked} ({out / blocked} is a folder)")
        assert [p.name for p in out.iterdir()] == [blocked]
    out = tmp_path / "out"
    for _ in range(2):
        run_cli("--report", root, "--out", out, "--n-boot", "100")
    assert sorted(p.name for p in out.iterdir()) == ["fig4_return.png", "fig5_countryroad.png",
                                                     "report.md"]


# Reports made by an earlier commit's report (results/<folder>/README.md says which); today's
# adds to them (Table IV's failure rate, the probability of improvement).
HISTORY_REPORTS = {"parking-30k": "7ecbdb2"}
# Reports made of several folders (their README.md gives the command): a 200k run beside its 100k
# run and the other agents at 100k; any other report is made of its own folder alone.
REPORT_INPUTS = {f"{task}-200k": (f"{task}-100k", f"{task}-200k")
                 for task in ("parking", "countryroad")}


@pytest.mark.parametrize("folder", sorted(p.parent.name
                                          for p in (HERE / "results").glob("*/report.md")))
def test_each_committed_report_is_what_report_makes_of_the_runs_beside_it(folder, tmp_path):
    """results/<folder>/report.md is, byte for byte, what report() makes of the committed run
    folders beside it (or of REPORT_INPUTS's) with the resamples and seed its header names
    (written under tmp_path: results/ stays as it is). A report of HISTORY_REPORTS is today's less
    what it adds: its lines are in today's, in their order."""
    committed = HERE / "results" / folder / "report.md"
    n_boot, seed = map(int, re.search(r"(\d+) resamples, seed (\d+)\]",
                                      committed.read_text(encoding="utf-8")).groups())
    inputs = [HERE / "results" / name for name in REPORT_INPUTS.get(folder, (folder,))]
    made = report(inputs, tmp_path / folder, n_boot=n_boot, seed=seed)
    assert (tmp_path / folder / "report.md").read_text(encoding="utf-8") == made
    if folder in HISTORY_REPORTS:
        lines = iter(made.splitlines())  # each found after the last: from the first not found on
        missing = [line for line in committed.read_text(encoding="utf-8").splitlines()
                   if line not in lines]
        assert not missing, f"not in today's report, or out of order: {missing[0]}"
    else:
        assert made == committed.read_text(encoding="utf-8")
        assert (tmp_path / folder / "report.md").read_bytes() == committed.read_bytes()


# --- Fig. 7 ---------------------------------------------------------------------------------

def test_activation_grid_closed_form_phi(tmp_path):
    # phi = linear map with outputs (x/45, y/45, -y/45, 0.1, -10 x16, 100 x5): the five large
    # outputs lie beyond n_features = 20 and must be ignored
    phi = torch.nn.Linear(4, 25)
    with torch.no_grad():
        phi.weight.zero_()
        phi.bias.zero_()
        phi.weight[0, 0], phi.weight[1, 1], phi.weight[2, 1], phi.weight[3, 2] = (
            1.0, 1.0, -1.0, 0.1)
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
# the env contract, every env: spaces, actions, options, seeding, gymnasium's checker
# =============================================================================================

CONTRACT_ENVS = {"parking": 2, "countryroad": 3, "highway": 2}  # env: action dim


@pytest.fixture(params=list(CONTRACT_ENVS))
def any_env(request):
    return request.param, lffds.make_env(request.param)


def test_env_spaces_and_object_table(any_env):
    name, env = any_env
    obs, info = env.reset(seed=0)
    assert env.action_space == gymnasium.spaces.Box(-1, 1, (CONTRACT_ENVS[name],), np.float32)
    n_slots, n_state, n_features = ENV_SHAPES[name]
    assert env.observation_space["state"].shape == (n_state,)
    assert env.observation_space["objects"].shape == (n_slots, 1 + n_features)
    rng = np.random.default_rng(0)
    for _ in range(30):
        assert obs in env.observation_space and set(obs) == {"state", "objects"}
        assert obs["state"].dtype == obs["objects"].dtype == np.float32
        presence = obs["objects"][:, 0]
        k = int(presence.sum())
        assert set(np.unique(presence)) <= {0.0, 1.0} and k > 0
        # present rows first
        assert np.all(presence[:k] == 1.0) and np.all(obs["objects"][k:] == 0.0)
        obs, reward, terminated, truncated, info = env.step(
            rng.uniform(-1, 1, CONTRACT_ENVS[name]))
        assert np.isfinite(reward) and isinstance(info["failure"], bool)
        if terminated or truncated:
            obs, _ = env.reset()


def test_env_refuses_bad_actions_and_clips_out_of_range(any_env):
    name, env = any_env
    dim = CONTRACT_ENVS[name]
    env.reset(seed=0)
    for bad in ([0.0] * (dim + 1), [[0.0] * dim], [0.0] * (dim - 1),
                [math.nan] + [0.0] * (dim - 1), [0.0] * (dim - 1) + [math.inf]):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    wide, edge = lffds.make_env(name), lffds.make_env(name)
    wide.reset(seed=4)
    edge.reset(seed=4)
    for _ in range(5):
        a = wide.step(np.array([5.0, -7.0, 3.0][:dim]))
        b = edge.step(np.array([1.0, -1.0, 1.0][:dim], np.float32))
        assert a[0]["objects"].tobytes() == b[0]["objects"].tobytes() and a[1] == b[1]


def test_env_refuses_reset_options_and_unknown_keywords(any_env):
    name, env = any_env
    env.reset(seed=0, options=None)
    with pytest.raises(ValueError, match="accepts no options"):
        env.reset(seed=0, options={"start": 1})
    with pytest.raises((TypeError, ValueError), match="no_such_keyword"):
        lffds.make_env(name, no_such_keyword=1)


def test_env_same_seed_same_episode_bit_for_bit(any_env):
    name, _ = any_env

    def run(seed):
        env = lffds.make_env(name)
        env.reset(seed=99)  # a different history before the seeded reset must not matter
        obs, _ = env.reset(seed=seed)
        trace = [obs["state"].tobytes() + obs["objects"].tobytes()]
        for action in np.random.default_rng(7).uniform(-1, 1, (60, CONTRACT_ENVS[name])):
            obs, reward, terminated, truncated, info = env.step(action)
            trace.append((obs["state"].tobytes(), obs["objects"].tobytes(), reward, terminated,
                          truncated, repr(sorted(info.items()))))
            if terminated or truncated:
                trace.append(env.reset()[0]["objects"].tobytes())
        return trace

    first = run(123)
    assert run(123) == first and run(124)[0] != first[0]


def test_env_passes_gymnasium_checker_without_warnings(any_env):
    name, env = any_env
    ids = {"parking": "lffds/Parking-v0", "countryroad": "lffds/CountryRoad-v0"}
    if name in ids:  # made through gymnasium, so the checker finds the env's spec
        env = gymnasium.make(ids[name]).unwrapped
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    # Highway keeps Box(-inf, inf) (HighwayEnv's docstring): only the checker's infinite-bound
    # notes remain.
    assert [str(w.message) for w in caught
            if name != "highway" or "infinity" not in str(w.message)] == []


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


def highway_alone(env):
    """Remove all traffic: the ego is the only vehicle left."""
    env.sim.road.vehicles = [env.vehicle]


def highway_kinematics(env, see_behind=False):
    """The plain form of the observation: highway-env's own Kinematics with the original's
    configuration, then the original wrapper's zeroing of the rows at |x| >= 1 (LFF-DS c112213,
    Wrappers/), as (state, objects)."""
    from highway_env.envs.common.observation import KinematicObservation

    config = {key: value for key, value in HIGHWAY_CONFIG["observation"].items() if key != "type"}
    table = KinematicObservation(env.sim, see_behind=see_behind, **config).observe()
    assert table.shape == (100, 6) and table[0, 0] == 1.0
    table[1:][np.abs(table[1:, 1]) >= 1.0] = 0.0
    return table[0, 1:], table[1:]


def test_highway_spaces_and_layout():
    env = make_highway_env()
    assert env.observation_space == gymnasium.spaces.Dict({
        "state": gymnasium.spaces.Box(-np.inf, np.inf, (5,), np.float32),
        "objects": gymnasium.spaces.Box(-np.inf, np.inf, (99, 6), np.float32),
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
    # The first observation shows the speed the ego drives at, 15 m/s, not highway-env's 25 m/s
    # start (README).
    np.testing.assert_allclose(obs["state"], [1.0, ego.position[1] / 20,
                                              15 * math.cos(ego.heading) / 30,
                                              15 * math.sin(ego.heading) / 15, ego.heading],
                               rtol=1e-6, atol=1e-7)
    assert obs["state"][2] == 0.5


def test_highway_observation_is_highway_envs_kinematics():
    """The oracle: on seeded episodes of random actions, ours equals highway-env's own Kinematics
    with the original's configuration after the original's zeroing of the far rows (LFF-DS c112213,
    Wrappers/), to float32 precision."""
    env, checked, seen_far = make_highway_env(), 0, 0
    for seed in (0, 1, 2):
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        for _ in range(50):
            state, objects = highway_kinematics(env)
            np.testing.assert_allclose(obs["state"], state, rtol=2**-23, atol=2**-24)
            np.testing.assert_allclose(obs["objects"], objects, rtol=2**-23, atol=2**-24)
            assert obs["objects"].shape == objects.shape == (99, 6)
            ego = env.vehicle
            seen_far += sum(abs(v.position[0] - ego.position[0]) >= 80
                            for v in env.sim.road.vehicles)
            checked += 1
            obs, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 2) * [1.0, 0.3])
            if terminated or truncated:
                obs, _ = env.reset()
    assert checked == 150 and seen_far > 0  # the zeroing was exercised


@pytest.mark.parametrize("see_behind", [False, True])
def test_highway_objects_amid_traffic_and_see_behind(see_behind):
    env = make_highway_env(see_behind=see_behind)
    env.reset(seed=5)
    for _ in range(3):
        env.step([0.2, 0.05])
    ego = env.vehicle
    xs = sorted(v.position[0] for v in env.sim.road.vehicles if v is not ego)
    ego.position[0] = xs[len(xs) // 2] + 2.5  # amid traffic, so vehicles lie behind too
    obs = env._observe()
    state, objects = highway_kinematics(env, see_behind=see_behind)  # Kinematics' own see_behind
    np.testing.assert_allclose(obs["state"], state, rtol=2**-23, atol=2**-24)
    np.testing.assert_allclose(obs["objects"], objects, rtol=2**-23, atol=2**-24)

    rows = obs["objects"][obs["objects"][:, 0] == 1.0, 1:].astype(np.float64)
    ex, ey = ego.position
    evx, evy = ego.velocity
    expected = [(v.position[0] - ex, v.position[1] - ey, v.velocity[0] - evx,
                 v.velocity[1] - evy, v.heading)
                for v in env.sim.road.vehicles if v is not ego and abs(v.position[0] - ex) < 80
                and (see_behind or v.position[0] - ex > -2 * ego.LENGTH)]
    # absolute lane distance, nearest first
    expected = sorted(expected, key=lambda row: abs(row[0]))
    expected = np.column_stack([np.clip(np.array(expected)[:, :4] / RANGES, -1, 1),
                                np.array(expected)[:, 4]])
    np.testing.assert_allclose(rows, expected, rtol=1e-6, atol=1e-7)
    assert ((rows[:, 0] < 0).any() and (rows[:, 0] > 0).any()
            and np.all(np.diff(np.abs(rows[:, 0])) >= 0))
    # unseen without see_behind: over two car lengths behind
    assert see_behind == (rows[:, 0].min() < -10 / 80)


def test_highway_clipping_range_cut_order_and_overflow():
    env = make_highway_env(see_behind=True)
    env.reset(seed=0)
    assert env.observation_space["objects"].shape == (99, 6)
    highway_alone(env)
    ego = env.vehicle
    ego.heading = 0.1  # rad
    ex, ey = ego.position
    # (10, 8) is nearer than (11, 0) by lane distance, farther by Euclidean distance.
    for dx, dy, speed, heading in [(11.0, 0.0, 15.0, 0.0), (10.0, 8.0, 15.0, -0.2),
                                   (79.5, 24.0, 60.0, 0.0), (-79.5, 0.0, 15.0, 0.0),
                                   (80.0, 0.0, 15.0, 0.0), (-81.0, 0.0, 15.0, 0.0),
                                   (-300.0, 0.0, 15.0, 0.0)]:
        highway_place(env, ex + dx, ey + dy, speed=speed, heading=heading)
    obs = env._observe()
    evx, evy = 15 * math.cos(0.1), 15 * math.sin(0.1)  # m/s
    np.testing.assert_allclose(obs["state"], [1.0, ey / 20, evx / 30, evy / 15, 0.1], rtol=1e-6)
    np.testing.assert_allclose(obs["objects"][:5], [
        [1, 10 / 80, 8 / 20, (15 * math.cos(-0.2) - evx) / 30, (15 * math.sin(-0.2) - evy) / 15,
         -0.2],
        [1, 11 / 80, 0, (15 - evx) / 30, -evy / 15, 0],
        # dy 24 m, dv_x 45 m/s clipped to 1; a tie keeps the simulator's order
        [1, 79.5 / 80, 1, 1, -evy / 15, 0],
        [1, -79.5 / 80, 0, (15 - evx) / 30, -evy / 15, 0],
        [0, 0, 0, 0, 0, 0]], rtol=1e-6, atol=1e-7)  # |dx| of 80 m and beyond: no row
    for i in range(96):
        highway_place(env, ex + 20 + 0.5 * i, ey + 4.0)
    with pytest.warns(UserWarning, match="keeping the nearest"):
        objects = env._observe()["objects"]
    # 100 seen, the last by lane distance cut: the one at -79.5 m, after its tie at +79.5 m
    assert (objects[:, 0].sum() == 99 and objects[-1, 1] == pytest.approx(79.5 / 80)
            and np.all(objects[:, 1] > 0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env._observe()


def highway_rectangle(center, heading, length, width):
    """Corners of a length x width rectangle (m) about center, rotated by heading (rad)."""
    c, s = math.cos(heading), math.sin(heading)
    return [(center[0] + c * u - s * v, center[1] + s * u + c * v)
            for u in (-length / 2, length / 2) for v in (-width / 2, width / 2)]


def highway_rectangles_overlap(a, b):
    """Separating axes: two rectangles overlap (touching included) unless an edge normal of either
    separates them."""
    for corners in (a, b):
        for (x1, y1), (x2, y2) in ((corners[0], corners[1]), (corners[0], corners[2])):
            normal = (y1 - y2, x2 - x1)
            pa, pb = ([normal[0] * x + normal[1] * y for x, y in r] for r in (a, b))
            if max(pa) < min(pb) or max(pb) < min(pa):
                return False
    return True


def highway_dangerously_close(env):
    """The original wrapper's definition (LFF-DS c112213, Wrappers/), read plainly: the 7 m x 2.4 m
    zone about the ego overlaps a road vehicle's rectangle, vehicles beyond (diagonals / 2 + ego
    speed x 0.1 s) skipped."""
    ego = env.vehicle
    zone = highway_rectangle(ego.position, ego.heading, 7.0, 2.4)
    return any(math.dist(v.position, ego.position)
               <= (ego.diagonal + v.diagonal) / 2 + ego.speed * 0.1
               and highway_rectangles_overlap(
                   zone, highway_rectangle(v.position, v.heading, v.LENGTH, v.WIDTH))
               for v in env.sim.road.vehicles if v is not ego)


@pytest.mark.parametrize("speed, dx, dy, heading, close", [
    # same lane
    (15.0, 6.9, 0.0, 0.0, False), (15.0, 5.9, 0.0, 0.0, True), (15.0, 5.0, 0.0, 0.0, True),
    # at rest: the pre-check
    (0.0, 6.9, 0.0, 0.0, False), (0.0, 5.9, 0.0, 0.0, False), (0.0, 5.0, 0.0, 0.0, True),
    (15.0, 0.0, 4.0, 0.0, False),  # side by side in adjacent lanes: 1.2 m + 1 m < 4 m
    (15.0, 0.0, 4.0, math.pi / 2, True),  # the zone turns with the ego's heading
])
def test_highway_dangerously_close_worked_figures(speed, dx, dy, heading, close):
    """Worked figures of the original wrapper's definition, built from highway-env's own Vehicle on
    the real road."""
    env = make_highway_env()
    env.reset(seed=0)
    highway_alone(env)
    ego = env.vehicle
    ego.position, ego.heading, ego.speed = np.array([500.0, 4.0]), heading, speed
    highway_place(env, 500.0 + dx, 4.0 + dy, speed=speed)
    assert env._is_close() is close and highway_dangerously_close(env) is close


def test_highway_close_counts_road_vehicles_only():
    from highway_env.vehicle.objects import Obstacle

    env = make_highway_env()
    env.reset(seed=0)
    highway_alone(env)
    ego = env.vehicle
    # 2 m long: its rear 0.5 m inside the zone
    obstacle = Obstacle(env.sim.road, ego.position + [4.0, 0.0])
    env.sim.road.objects.append(obstacle)
    assert env._is_close() is False
    env.sim.road.vehicles.append(obstacle)  # the same rectangle as a road vehicle is close
    assert env._is_close() is True


@pytest.mark.parametrize("reward", ["original", "eq6"])
def test_highway_close_penalty_once_a_step(reward):
    env = make_highway_env(reward=reward)
    env.reset(seed=0)
    highway_alone(env)
    ego = env.vehicle
    ego.heading = 0.0
    # one ahead, one behind, both as fast as the ego: close after the step too
    for dx in (5.9, -5.9):
        highway_place(env, ego.position[0] + dx, ego.position[1], speed=15.0)
    _, r, terminated, _, info = env.step([0.0, 0.0])
    assert info["close"] and not terminated and ego.speed == 15.0
    assert r == (0.4 * 15 / 30 if reward == "eq6"
                 else pytest.approx(0.2 * (15 - 5) / 25 - 0.2, abs=1e-12))


def test_highway_original_reward_is_highway_envs_minus_the_close_penalty():
    """Seeded episodes, the ego tailgating: the reward is highway-env's own minus 0.2 exactly on
    the close steps that do not fail, the close steps read by highway_dangerously_close."""
    def tailgate(obs):  # accelerate towards 6 m behind the vehicle ahead in the ego's lane
        rows = obs["objects"][obs["objects"][:, 0] == 1.0]
        ahead = rows[(np.abs(rows[:, 2] * 20) < 2.0) & (rows[:, 1] > 0)]
        if len(ahead) == 0:
            return [1.0, 0.0]
        d, dv = ahead[ahead[:, 1].argmin(), [1, 3]] * [80, 30]  # m, m/s
        return [float(np.clip(0.6 * (d - 6.0) + dv, -1, 1)), 0.0]

    env, closes = make_highway_env(), []
    for seed, steps in ((2, 110), (1, 40)):  # close from step 91 on; close, then a crash
        obs, _ = env.reset(seed=seed)
        for _ in range(steps):
            obs, reward, terminated, truncated, info = env.step(tailgate(obs))
            close = highway_dangerously_close(env)
            assert info["close"] is close
            sim_reward = env.sim._reward(None)  # highway-env's, of the state after the step
            assert sim_reward == highway_original_reward(env)
            assert reward == sim_reward - (0.2 if close and not terminated else 0.0)
            closes.append((close, terminated))
            if terminated or truncated:
                break
    assert (closes.count((True, False)) >= 15 and closes.count((False, False)) > 100
            and closes[-1] == (True, True))


def test_highway_reward_is_eq6_of_forward_speed():
    env = make_highway_env(reward="eq6")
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
    env = make_highway_env(reward="eq6")
    env.reset(seed=1)
    highway_alone(env)
    env.vehicle.speed = -6.0
    _, reward, terminated, _, info = env.step([0.0, 0.0])
    assert not terminated
    assert (reward == pytest.approx(0.4 * -6.0 / 30, abs=1e-12)
            and info["speed"] == pytest.approx(-6.0))


def highway_original_reward(env):
    """highway-env's reward with the original's settings, written out (HIGHWAY_ORIGINAL_REWARD)."""
    ego = env.vehicle
    speed_term = min(max((ego.speed * math.cos(ego.heading) - 5.0) / 25.0, 0.0), 1.0)
    return (-1.0 * ego.crashed + 0.2 * speed_term) * ego.on_road


def test_highway_original_reward_is_highway_envs_with_the_original_settings():
    env = make_highway_env()
    env.reset(seed=11)
    rng = np.random.default_rng(0)
    for _ in range(8):
        _, reward, terminated, _, info = env.step(rng.uniform(-1, 1, 2) * [1.0, 0.3])
        assert (not info["close"]
                and reward == pytest.approx(highway_original_reward(env), abs=1e-12))
        assert 0.0 <= reward <= 0.2 or terminated
        if terminated:
            break
    env.vehicle.speed = 3.0  # below 5 m/s the speed term is 0
    assert env.step([0.0, 0.0])[1] == 0.0


@pytest.mark.parametrize("reward", ["original", "eq6"])
def test_highway_crash_terminates_and_costs_one(reward):
    env = make_highway_env(reward=reward)
    env.reset(seed=2)
    ego = env.vehicle
    highway_place(env, ego.position[0] + 1.0, ego.position[1], speed=15.0)
    _, r, terminated, truncated, info = env.step([1.0, 0.0])
    assert terminated and not truncated
    assert info["failure"] and info["crashed"] and not info["offroad"]
    assert info["close"]  # but a failing step pays no closeness penalty
    assert r == (-1.0 if reward == "eq6" else pytest.approx(-1.0 + 0.2 * (ego.speed - 5) / 25))


@pytest.mark.parametrize("reward", ["original", "eq6"])
def test_highway_leaving_the_road_terminates(reward):
    env = make_highway_env(initial_lane_id=0, reward=reward)
    env.reset(seed=4)
    highway_alone(env)
    for step in range(60):
        _, r, terminated, _, info = env.step([0.0, -1.0])  # steer towards y < 0, off lane 0
        y = env.vehicle.position[1]  # m; lane 0 is centred on y = 0 m and 4 m wide
        if terminated:
            break
        assert y >= -2.0 and r > 0
    assert terminated and y < -2.0 and step > 2
    assert info["failure"] and info["offroad"] and not info["crashed"]
    assert r == (-1.0 if reward == "eq6" else 0.0)  # the original: no reward off the road


def test_highway_action_mapping():
    env = make_highway_env()
    expected = {(1.0, 0.0): (3.0, 0.0), (-1.0, 0.0): (-6.0, 0.0),
                (0.5, -0.5): (1.5, -math.pi / 40),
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
    with pytest.raises(ValueError, match=r"lane_count=3: .*lanes_count"):
        HighwayEnv(lane_count=3)
    with pytest.raises(ValueError, match="collision_reward"):
        HighwayEnv(collision_reward=-5)
    with pytest.raises(ValueError, match="observation"):
        HighwayEnv(observation={"type": "Kinematics"})
    with pytest.raises(ValueError, match="ContinuousAction"):
        HighwayEnv(action={"type": "DiscreteMetaAction"})
    with pytest.raises(ValueError, match="render_mode"):
        HighwayEnv(render_mode="ascii")
    with pytest.raises(ValueError, match="reward='eq7'.*original, eq6"):
        HighwayEnv(reward="eq7")
    with pytest.raises(ValueError, match="reset accepts no options"):
        env.reset(options={"seed": 1})


def test_highway_refuses_values_it_cannot_run_by_name(tmp_path):
    for key, value in (("vehicles_count", -5), ("duration", 1e9), ("lanes_count", 0),
                       ("policy_frequency", 0),
                       ("vehicles_count", "many"), ("duration", True), ("vehicles_count", 2.5),
                       ("policy_frequency", 20), ("initial_lane_id", 4), ("vehicles_density", 0)):
        with pytest.raises(ValueError, match=f"^{key}={value!r}: expected "):
            HighwayEnv(**{key: value})
    refused(["--env", "highway", "--extractor", "ds", "--env-kw", "policy_frequency=0", "--out",
             tmp_path / "run"],
            "policy_frequency=0: expected an integer from 1 to 1000")
    assert not (tmp_path / "run").exists()  # refused before the run folder is written
    HighwayEnv(policy_frequency=5, simulation_frequency=5, duration=20, initial_lane_id=3)


def test_highway_vehicle_types_come_from_highway_envs_own_and_a_file_imports_no_module(
        tmp_path, monkeypatch):
    """highway-env imports other_vehicles_type by name: an actor file (or --env-kw) naming any
    module ran its code; now only highway-env's own IDM vehicle classes are accepted, anything else
    refused before the simulator is made."""
    marker = tmp_path / "imported"
    (tmp_path / "lffds_probe_module.py").write_text(f"open({str(marker)!r}, 'w').close()\n"
                                                    "class X: pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))  # importable, not imported
    assert importlib.util.find_spec("lffds_probe_module") is not None
    cfg = lffds.Config(env="highway", env_kw=("other_vehicles_type=lffds_probe_module.X",))
    actor = tmp_path / "actor.pt"
    lffds.save_atomic({"config": lffds.config_dict(cfg), "step": 0, "action_dim": 2, "actor": {}},
                      str(actor), "lffds-actor")
    refused(["--eval", actor],
            "other_vehicles_type='lffds_probe_module.X' is not accepted: expected one of "
            "highway_env.vehicle.behavior.IDMVehicle, highway_env.vehicle.behavior.LinearVehicle")
    for value in ("lffds_probe_module.X", "nomod.X", "5", "this.X"):
        refused(["--env", "highway", "--env-kw", f"other_vehicles_type={value}", "--out",
                 tmp_path / "run"],
                "other_vehicles_type=",
                "is not accepted: expected one of highway_env.vehicle.behavior.")
    assert ("lffds_probe_module" not in sys.modules and not marker.exists()
            and not (tmp_path / "run").exists())
    refused(["--env", "highway", "--env-kw", "action=abc", "--out", tmp_path / "run"],
            "action='abc' is not accepted: expected a JSON object of ContinuousAction settings")
    env = HighwayEnv(other_vehicles_type="highway_env.vehicle.behavior.AggressiveVehicle",
                     vehicles_count=5)
    env.reset(seed=0)
    assert ({type(v).__name__ for v in env.sim.road.vehicles if v is not env.vehicle}
            == {"AggressiveVehicle"})


def test_highway_step_before_reset_raises_as_the_cone_envs_do():
    for env in (make_highway_env(), parking.ParkingEnv(), countryroad.CountryRoadEnv()):
        with pytest.raises(RuntimeError, match=r"step\(\) called before reset\(\)"):
            env.step(np.zeros(env.action_space.shape, np.float32))


def test_highway_truncates_at_duration():
    env = make_highway_env(duration=1, vehicles_count=5)  # 1 s at 10 Hz: 10 steps
    env.reset(seed=0)
    # the original's rows, whatever vehicles_count
    assert env.observation_space["objects"].shape == (99, 6)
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
    with pytest.warns(UserWarning, match="without a render_mode"):
        assert make_highway_env(vehicles_count=2).render() is None


def highway_own_sim(env):
    """highway-env's own `highway-v0`, made with the configuration the adapter makes its simulator
    with."""
    from highway_env.envs.highway_env import HighwayEnv as HighwaySim

    return HighwaySim(config=dict(env.config, observation=lffds.HIGHWAY_NULL_OBSERVATION))


def highway_side_by_side(env, own, seed, policy, steps, polygon_tests, scene=lambda road: None):
    """Resets the adapter and highway-env's own sim with the seed (its ego at 15 m/s, as HighwayEnv
    sets it), lets `scene(road)` add the same objects to both roads, then steps both with the
    policy's actions, mapped for highway-env as HighwayEnv maps them, until the episode ends or
    `steps`. After every step: every road vehicle's position, heading and speed equal to 1e-9, its
    lane, target lane (MOBIL's decision), crash and hit flags exactly, the objects' flags too, and
    the same polygon tests (`_is_colliding` past its pre-check) in the same order. Yields the step.
    """
    env.reset(seed=seed)
    own.reset(seed=seed)
    own.vehicle.speed = HighwayEnv.INITIAL_SPEED
    scene(env.sim.road)
    scene(own.road)
    rng = np.random.default_rng(seed)
    for step in range(steps):
        action = policy(rng)
        accel, steer = np.clip(action, -1.0, 1.0).tolist()
        polygon_tests.clear()
        _, _, terminated, truncated, _ = env.step(action)
        ours = list(polygon_tests)
        polygon_tests.clear()
        _, _, own_terminated, own_truncated, _ = own.step(
            np.array([accel * HighwayEnv.POSITIVE_ACCEL_SCALE if accel > 0 else accel, steer]))
        assert (terminated, truncated) == (own_terminated, own_truncated)
        roads = env.sim.road, own.road
        np.testing.assert_allclose(*[[(*v.position, v.heading, v.speed) for v in road.vehicles]
                                     for road in roads],
                                   rtol=0, atol=1e-9)
        ours_flags, own_flags = ([(v.lane_index, getattr(v, "target_lane_index", None), v.crashed,
                                   v.hit)
                                  for v in road.vehicles + road.objects] for road in roads)
        assert ours_flags == own_flags
        assert len(ours) == len(polygon_tests)
        if ours:
            np.testing.assert_allclose(ours, polygon_tests, rtol=0, atol=1e-9)
        yield step
        if terminated or truncated:
            break


@pytest.fixture
def polygon_tests(monkeypatch):
    """The polygon pairs `RoadObject._is_colliding` tests past its centre-distance pre-check, as
    (10, 2) m arrays."""
    from highway_env import utils
    from highway_env.vehicle import objects

    tests = []

    def recorded(a, b, displacement_a, displacement_b):
        tests.append(np.concatenate([a, b]))
        return utils.are_polygons_intersecting(a, b, displacement_a, displacement_b)

    monkeypatch.setattr(objects, "utils",
                        types.SimpleNamespace(are_polygons_intersecting=recorded))
    return tests


def test_highway_simulation_is_highway_envs_own_step_for_step(polygon_tests):
    """The oracle of the fast simulator: 8 seeded episodes of the adapter and highway-env's own
    highway-v0 side by side, equal after every step (highway_side_by_side): 4 at full throttle into
    the traffic ahead, up to the crash, and 4 of 25 steps of random actions. Lane changes, IDM
    braking beyond its comfortable -5 m/s^2 and crashes, of the ego and among the traffic, all
    occur."""
    from highway_env.vehicle.behavior import IDMVehicle

    env = make_highway_env()
    own = highway_own_sim(env)
    assert type(env.sim.road).__name__ == "FastRoad" and type(own.road).__name__ == "Road"
    steps = lane_changes = hard_brakes = polygons = ego_crashes = traffic_crashes = 0
    for seed in range(8):
        throttle = seed < 4
        policy = ((lambda rng: np.array([1.0, 0.0])) if throttle
                  else (lambda rng: rng.uniform(-1, 1, 2)))
        lanes = None
        for _ in highway_side_by_side(env, own, seed, policy, 50 if throttle else 25,
                                      polygon_tests):
            traffic = own.road.vehicles[1:]
            if lanes is not None:
                lane_changes += sum(v.lane_index != lane for v, lane in zip(traffic, lanes))
            lanes = [v.lane_index for v in traffic]
            hard_brakes += sum(not v.crashed
                               and v.action["acceleration"] < IDMVehicle.COMFORT_ACC_MIN
                               for v in traffic)
            polygons += len(polygon_tests)
            steps += 1
        ego_crashes += own.vehicle.crashed
        traffic_crashes += sum(v.crashed for v in own.road.vehicles[1:])
    assert steps > 200 and lane_changes > 20 and hard_brakes > 1000 and polygons > 1000
    assert ego_crashes >= 4 and traffic_crashes > ego_crashes


def test_highway_simulation_with_road_objects_is_highway_envs_own(polygon_tests):
    """In both roads an Obstacle 60 m ahead of the ego, amid the traffic, a Landmark on it and one
    12 m ahead (not solid: hit, never crashed; never a neighbour): still highway-env's own, step
    for step, until the ego crashes, in 4 seeded episodes; in some of them a vehicle runs into the
    obstacle and vehicles run over both Landmarks. (Which ones depends on the CPU: numpy's
    OpenBLAS rounds its dot products by the kernel it picks, and highway-env's traffic follows;
    seeds 0 and 1 have all of it with both the Haswell and the SkylakeX kernel, seed 3 only with
    Haswell's.)"""
    from highway_env.vehicle.objects import Landmark, Obstacle

    def scene(road):
        ego = road.vehicles[0]
        road.objects += [Landmark(road, ego.position + [60.0, 0.0]),
                         Obstacle(road, ego.position + [60.0, 0.0]),
                         Landmark(road, ego.position + [12.0, 0.0])]

    env = make_highway_env()
    own = highway_own_sim(env)
    all_of_it = 0
    for seed in range(4):
        list(highway_side_by_side(env, own, seed, lambda rng: np.array([1.0, 0.0]), 40,
                                  polygon_tests, scene))
        landmark, obstacle, landmark_12_m = own.road.objects
        assert own.vehicle.crashed and not (landmark.crashed or landmark_12_m.crashed)
        all_of_it += obstacle.crashed and landmark.hit and landmark_12_m.hit
    assert all_of_it >= 1


def test_highway_neighbours_are_highway_envs_on_ties_lanes_and_objects():
    """FastRoad.neighbour_vehicles within `tabled`, against highway-env's own
    Road.neighbour_vehicles, for every vehicle and the Obstacle, on every lane and its own:
    vehicles at equal lane coordinates (the loop keeps the last ahead, the first behind), at the
    querying vehicle's own (ahead of it), on the edges of the 1 m margin, an Obstacle and a
    Landmark (never a neighbour)."""
    from highway_env.road.road import Road
    from highway_env.vehicle.objects import Landmark, Obstacle

    env = make_highway_env()
    env.reset(seed=1)
    highway_alone(env)
    road, ego = env.sim.road, env.vehicle
    x, y = ego.position
    a, b, c = (highway_place(env, x + 15.0, y + dy) for dy in (0.5, -0.5, 0.0))
    d, _ = (highway_place(env, x - 15.0, y + dy) for dy in (0.0, 0.7))
    # the margin: on within |lateral| <= 3 m
    f, _ = (highway_place(env, x, y + dy) for dy in (3.0, -3.5))
    j = highway_place(env, x + 10.0, y)
    highway_place(env, x + 4.0, y + 3.0 + 1e-9)  # off the ego's lane, on the next
    highway_place(env, x - 4.0, y + 4.0)
    # on the lane from 5 m before its start to 5 m after its end
    far = [highway_place(env, end_x, y)
           for end_x in (9995.0, 10003.0, 10004.0, 10005.0, 0.0, -5.0)]
    obstacle = Obstacle(road, [x + 25.0, y])
    road.objects += [obstacle, Landmark(road, [x + 20.0, y])]
    lanes = [None] + road.network.all_side_lanes(ego.lane_index)
    queries = [(v, lane) for v in road.vehicles + [obstacle] for lane in lanes]
    with road.tabled():
        fast = [road.neighbour_vehicles(v, lane) for v, lane in queries]
    assert fast == [Road.neighbour_vehicles(road, v, lane) for v, lane in queries]
    with road.tabled():
        assert road.neighbour_vehicles(ego) == (f, d) and road.neighbour_vehicles(j) == (c, ego)
        assert (road.neighbour_vehicles(c) == (b, j)
                and road.neighbour_vehicles(obstacle) == (far[0], a))


def test_highway_closest_lane_is_highway_envs_on_ties_ends_and_headings():
    """FastNetwork.get_closest_lane_index against highway-env's own
    RoadNetwork.get_closest_lane_index on highway-v0's lanes: on and a rounding away from the
    midlines between lanes (a tie: the first lane), beyond either end, with and without headings;
    just above a midline, a heading of 3 rad rounds the two distances into a tie."""
    from highway_env.road.road import RoadNetwork

    env = make_highway_env()
    env.reset(seed=0)
    network = env.sim.road.network
    ys = [y for mid in (2.0, 6.0, 10.0)
          for y in (np.nextafter(mid, 0.0), mid, np.nextafter(mid, 20.0))]
    points = [(np.array([x, y]), heading) for x in (-7.0, 0.0, 500.0, 10003.0)
              for y in ys + [-2.5, 14.5]
              for heading in (None, 0.0, 0.3, -1.0, 3.0, 7.0)]
    fast = [network.get_closest_lane_index(position, heading) for position, heading in points]
    assert fast == [RoadNetwork.get_closest_lane_index(network, position, heading)
                    for position, heading in points]
    above = np.array([500.0, np.nextafter(2.0, 20.0)])
    assert (network.get_closest_lane_index(above) == ("0", "1", 1)
            and network.get_closest_lane_index(above, 3.0) == ("0", "1", 0))


def test_highway_fast_paths_step_aside_off_highway_v0s_lanes():
    """On lanes not along world x, the fast road and network give highway-env's own neighbours and
    closest lanes, and with connected lanes on, its neighbours across the end of a road segment:
    their loops, not the fast paths."""
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle

    env = make_highway_env()
    env.reset(seed=0)
    fast_road, fast_network = type(env.sim.road), type(env.sim.road.network)
    network = RoadNetwork.straight_road_network(4, angle=0.3)
    network.__class__ = fast_network
    road = fast_road(network=network, np_random=np.random.default_rng(0))
    for _ in range(30):
        road.vehicles.append(IDMVehicle.create_random(road, spacing=0.3))
    assert [network.get_closest_lane_index(v.position, v.heading) for v in road.vehicles] == \
        [RoadNetwork.get_closest_lane_index(network, v.position, v.heading) for v in road.vehicles]
    queries = [(v, lane) for v in road.vehicles
               for lane in network.all_side_lanes(road.vehicles[0].lane_index)]
    expected = [Road.neighbour_vehicles(road, v, lane) for v, lane in queries]
    assert sum(front is not None and rear is not None for front, rear in expected) > 20
    with road.tabled():
        assert [road.neighbour_vehicles(v, lane) for v, lane in queries] == expected

    network = RoadNetwork.straight_road_network(2, length=100.0,
                                                nodes_str=("0", "1"))  # then a second segment
    RoadNetwork.straight_road_network(2, start=100.0, length=100.0, nodes_str=("1", "2"),
                                      net=network)
    network.__class__ = fast_network
    road = fast_road(network=network, neighbour_vehicles_connected_lanes=True)
    road.vehicles += [Vehicle(road, [95.0, 0.0]), Vehicle(road, [110.0, 0.0]),
                      Vehicle(road, [102.0, 4.0])]
    expected = [Road.neighbour_vehicles(road, v) for v in road.vehicles]
    # 10 m into the next segment, beyond the first's 5 m
    assert expected[0] == (road.vehicles[1], None)
    with road.tabled():
        assert [road.neighbour_vehicles(v) for v in road.vehicles] == expected

# =============================================================================================
# parking.py
# =============================================================================================

PARKING_CSV = HERE / "tests" / "data" / "kinematic_paper_reference.csv"  # CarEnv 1a3a083's output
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


def _reference_rows():
    """The CSV's rows grouped by manoeuvre, in file order."""
    with open(PARKING_CSV) as f:
        rows = list(csv.DictReader(f))
    groups = {}
    for r in rows:
        groups.setdefault(r["maneuver"], []).append(r)
    return groups


def _ego(env):
    """Ego-frame positions (m) of the env's remaining cones, in array order."""
    car = env.car
    c, s = math.cos(car.yaw), math.sin(car.yaw)
    d = env.cones - (car.x, car.y)
    return np.c_[c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]]


# The CSV prints 12 significant digits; a faithful model matches to ~4e-15.
CSV_TOL = dict(rel=1e-10, abs=1e-11)


# ---------------------------------------------------------------- car model


def test_car_replays_the_paper_era_reference_manoeuvres():
    groups = _reference_rows()
    assert set(groups) == {"forward_full", "reverse_full", "reverse_full_lock",
                           "forward_then_brake",
                           "slalom", "steer_sweep_reverse", "dead_zone_coast", "episode_seed0",
                           "episode_seed1_hit"}
    compared = 0
    for name, rows in groups.items():
        if name.startswith("episode"):
            continue
        car = _fresh_car()
        for r in rows[1:]:
            steer_cmd, accel_cmd = float(r["steer_cmd"]), float(r["accel_cmd"])
            assert steer_cmd * math.pi / 6 == pytest.approx(float(r["steer_target_rad"]),
                                                            **CSV_TOL)
            car.step(steer_cmd, accel_cmd)
            for key, value in (("x_m", car.x), ("y_m", car.y), ("yaw_rad", car.yaw),
                               ("speed_mps", car.speed), ("steer_rad", car.steer),
                               ("steer_avg_rad", car.steer_avg), ("obs_speed", car.speed / 10),
                               ("obs_steer", car.steer)):
                assert value == pytest.approx(float(r[key]), **CSV_TOL), (name, r["t_s"], key)
                compared += 1
    assert compared == 8 * (708 - 152 - 9 - 7)


@pytest.mark.parametrize("name, seed", [("episode_seed0", 0), ("episode_seed1_hit", 1)])
def test_env_replays_the_paper_era_reference_episodes(name, seed):
    rows = _reference_rows()[name]
    env = parking.ParkingEnv()
    obs, _ = env.reset(seed=seed)
    car = env.car
    done = False
    for i, r in enumerate(rows):
        if i > 0:
            assert not done
            # float64, as the CSV's run
            obs, reward, terminated, truncated, info = env.step(
                np.array([float(r["steer_cmd"]), float(r["accel_cmd"])]))
            assert reward == pytest.approx(float(r["reward"]), **CSV_TOL), (name, r["t_s"])
            assert (terminated, truncated) == (r["terminated"] == "1",
                                               r["truncated"] == "1"), r["t_s"]
            assert info["failure"] is terminated
            assert car.steer_avg == pytest.approx(float(r["steer_avg_rad"]), **CSV_TOL)
            done = terminated or truncated
        for key, value in (("x_m", car.x), ("y_m", car.y), ("yaw_rad", car.yaw),
                           ("speed_mps", car.speed), ("steer_rad", car.steer)):
            assert value == pytest.approx(float(r[key]), **CSV_TOL), (name, r["t_s"], key)
        expected_state = [float(r["obs_speed"]), float(r["obs_steer"])]
        # float32 of it
        np.testing.assert_allclose(obs["state"], expected_state, rtol=6e-8, atol=1e-30)
        assert int(obs["objects"][:, 0].sum()) == int(r["n_cones_seen"]), (name, r["t_s"])
    assert done
    assert env.bay_start == {0: -7.0, 1: -11.0}[seed]


@pytest.mark.parametrize("normalise_state", [False, True])
def test_parking_speed_stays_within_its_observation_bound_for_any_car(normalise_state):
    """The observed speed's bound was ceil(top speed) / 10 m/s: a light car (20 kg) passed it in
    its first steps of full throttle from rest (5.0 against 2.3), out of the observation space.
    Now the bound holds for every car, and the defaults' stays 1.9 (1 normalised)."""
    cars = ({}, {"mass": 20.0}, {"mass": 100.0, "dt": 0.5}, {"power": 2e5}, {"mass": 5e4},
            {"mass": 300.0, "power": 1e5, "dt": 0.3})
    for kw in cars:
        env = parking.ParkingEnv(normalise_state=normalise_state, **kw)
        bound, scale = env.observation_space["state"].high[0], env._state_scale[0]
        if not kw:
            assert bound == np.float32(1.0 if normalise_state else 1.9)
        car, fastest = env.car, 0.0
        for command in [1.0] * 600 + [-1.0] * 300 + [-1.0] * 600:  # on, braking, reversing
            car.step(0.0, command)
            fastest = max(fastest, abs(car.speed))
        assert np.float32(fastest / scale) <= bound, (kw, fastest, bound)
        if kw == {"mass": 20.0}:  # the old bound, ceil(top speed) / 10, fails
            assert fastest > math.ceil(car.top_speed()) + 2


def test_parking_figures_follow_closed_forms_and_the_originals_run():
    """The Parking car's figures, each from a closed form or the original code's run
    (kinematic_paper_reference.csv); the full-lock circle (4.3267 m) is
    test_constant_steer_drives_the_closed_form_circle's."""
    # top speed 18.745212 m/s (18.745 in the docs): the real root of drag v^3 + roll v - P = 0,
    # by Cardano's formula
    roll, drag, power = 4 * 0.013 * 800 * 9.81, 1.25 / 2 * 3.0, 20e3  # N, N/(m/s)^2, W
    p, q = roll / drag, -power / drag
    root = math.sqrt(q * q / 4 + p ** 3 / 27)
    v_top = np.cbrt(-q / 2 + root) + np.cbrt(-q / 2 - root)  # m/s
    assert _fresh_car().top_speed() == pytest.approx(v_top, rel=1e-12)
    # 6.6495 m/s after 1 s of full throttle from rest, as the original's car
    car = _fresh_car()
    for _ in range(10):
        car.step(0.0, 1.0)
    want = [r for r in _reference_rows()["forward_full"] if float(r["t_s"]) == 1.0]
    assert car.speed == pytest.approx(float(want[0]["speed_mps"]), **CSV_TOL)
    # Standing still through evaluation episode 0: 151 steps (15 s of 0.1 s on the original's
    # float clock), truncated, each rewarded c r_pose (eq. (8), (9)) of the start pose, which the
    # original drew (the reference episode of seed 0, whose bay is G = -7 m): 0.830621
    start = _reference_rows()["episode_seed0"][0]
    x, y, yaw = (float(start[k]) for k in ("x_m", "y_m", "yaw_rad"))
    u, v = -7.0 + 8.0 / 2, 2.5 + 1.48 / 2  # m: mid-bay, half the car's width inside the kerb
    r_pose = (max(0.0, 1 - abs(x - u) / 20.0) * max(0.0, 1 - abs(y - v) / 5.0)
              * max(0.0, math.cos(yaw)))
    env = parking.ParkingEnv()
    env.reset(seed=0)
    assert env.bay_start == -7.0
    total, steps, done = 0.0, 0, False
    while not done:
        _, reward, terminated, truncated, _ = env.step(ZERO)
        total, steps, done = total + reward, steps + 1, terminated or truncated
    assert (steps, terminated, truncated) == (151, False, True)
    assert total == pytest.approx(151 * 0.05 * r_pose, rel=1e-9)
    # Seed 1 reversing at full left lock (the original's episode_seed1_hit, whose counts of cones
    # seen these are): at step 8 the car's box reaches the near-kerb cone (5, 2.5), the one cone
    # removed.
    env.reset(seed=1)
    assert int(env.step(np.array([1.0, -1.0]))[0]["objects"][:, 0].sum()) == 52
    for step in range(2, 9):
        obs, reward, terminated, truncated, info = env.step(np.array([1.0, -1.0]))
        assert terminated is (step == 8) and not truncated
        if step == 7:
            assert int(obs["objects"][:, 0].sum()) == 56
    assert reward == -1.0 and info["failure"] is True
    assert int(obs["objects"][:, 0].sum()) == 55 and len(env.cones) == 55
    gone = [c for c in parking.build_cones(env.bay_start).tolist() if c not in env.cones.tolist()]
    assert gone == [[5.0, 2.5]]
    ex, ey = _ego(types.SimpleNamespace(car=env.car, cones=np.array(gone)))[0]  # m
    # nearer than its radius to the 3.81 m x 1.48 m box
    assert math.hypot(max(abs(ex) - 3.81 / 2, 0.0), max(abs(ey) - 1.48 / 2, 0.0)) < 0.3


@pytest.mark.parametrize("delta", [0.3, -0.45, math.pi / 6])  # pi/6, full lock: R = 4.3267 m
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
    car.step(0.0, 0.05)  # the dead zone's edge acts: 0.0625 m/s after one step
    assert car.speed == pytest.approx(0.0625, rel=1e-12)


def test_steering_is_rate_limited_to_pi_6_and_the_pose_uses_the_mean_angle():
    rate = math.pi / 30  # rad per step: 60 deg/s x 0.1 s
    car = _fresh_car()
    car.step(1.0, -1.0)  # reverse_full_lock, t = 0.1
    assert (car.steer, car.steer_avg) == pytest.approx((rate, rate / 2), rel=1e-12)
    assert (car.x, car.y, car.yaw) == pytest.approx(
        (-0.0624785534242, -0.00163718111889, -0.00136431759908), rel=1e-10)
    angles, means = [car.steer], [car.steer_avg]
    for _ in range(6):
        car.step(1.0, 0.0)
        angles.append(car.steer)
        means.append(car.steer_avg)
    assert angles == pytest.approx([k * rate for k in (1, 2, 3, 4, 5, 5, 5)], rel=1e-12)
    assert angles[4] == math.pi / 6 and angles[6] == math.pi / 6  # full lock at 0.5 s, exactly
    assert means == pytest.approx([(k - 0.5) * rate for k in (1, 2, 3, 4, 5)] + [5 * rate] * 2,
                                  rel=1e-12)
    car.step(-0.5, 0.0)  # target -pi/12: rate limited, the wheel turns the whole step
    assert (car.steer, car.steer_avg) == pytest.approx((4 * rate, 4.5 * rate), rel=1e-12)
    car = _fresh_car()
    car.step(0.1, 0.0)  # target pi/60, reached after half a step, then held: mean 3/4 of it
    assert (car.steer, car.steer_avg) == pytest.approx((math.pi / 60, 0.75 * math.pi / 60),
                                                       rel=1e-12)
    small = _fresh_car(steer_max=0.3, steer_rate=1.0)
    for _ in range(5):
        small.step(1.0, 0.0)
    assert small.steer == 0.3


# ---------------------------------------------------------------- scene, reward, episode end


def test_cones_follow_the_original_array_order():
    for g in parking.BAY_STARTS:
        cones = parking.build_cones(g)
        n_before, n_after = int((g + 25) / 2 + 1), int((17 - g) / 2 + 1)
        assert len(cones) == 26 + n_before + 1 + 5 + 1 + n_after == 56
        expected = ([(x, -2.5) for x in range(-25, 26, 2)]
                    + [(x, 2.5) for x in np.arange(-25, g + 1, 2)]
                    + [(g, 3.5)] + [(g + 2 * k, 4.5) for k in range(5)] + [(g + 8, 3.5)]
                    + [(x, 2.5) for x in np.arange(g + 8, 26, 2)])
        assert cones.tolist() == [list(map(float, p)) for p in expected]
    env = parking.ParkingEnv()
    env.reset(seed=0)
    cones = env.cones
    # G = -7: the original's cone array (CarEnv 1a3a083, ParallelParkingProblem.py:116-120)
    assert env.bay_start == -7.0
    assert (np.all(cones[0:26, 1] == -2.5) and cones[0].tolist() == [-25, -2.5]
            and cones[25].tolist() == [25, -2.5])
    assert np.all(cones[26:36, 1] == 2.5) and cones[35].tolist() == [-7, 2.5]
    assert cones[36].tolist() == [-7, 3.5] and cones[42].tolist() == [1, 3.5]
    assert cones[37:42].tolist() == [[-7, 4.5], [-5, 4.5], [-3, 4.5], [-1, 4.5], [1, 4.5]]
    assert (cones[43].tolist() == [1, 2.5] and cones[55].tolist() == [25, 2.5]
            and np.all(cones[43:, 1] == 2.5))


def test_start_draws_g_then_x_yaw_y_like_the_original():
    bays = set()
    for seed in range(30):
        env = parking.ParkingEnv()
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)  # the original's env.seed(seed)
        g = parking.BAY_STARTS[int(rng.integers(5, 10)) - 5]  # 2 integers(5, 10) - 25
        u1, u2, u3 = rng.random(3)
        car = env.car
        assert env.bay_start == g == 2 * (int(np.random.default_rng(seed).integers(5, 10))) - 25
        assert (car.x, car.yaw, car.y) == pytest.approx((8 + u1, (u2 - 0.5) * math.radians(20),
                                                         u3 - 0.5),
                                                        rel=1e-15, abs=1e-16)
        # The note's check: the paper-era y is the yaw / 20 deg of the former x, y, yaw order.
        old = np.random.default_rng(seed)
        old.integers(5)
        old.uniform(8, 9), old.uniform(-0.5, 0.5)
        assert car.y == pytest.approx(old.uniform(-math.radians(10), math.radians(10))
                                      / math.radians(20), abs=1e-15)
        assert env.target == pytest.approx((g + 4, 2.5 + 1.48 / 2, 0.0))
        assert car.speed == 0.0 and car.steer == 0.0
        bays.add(g)
    assert bays == set(parking.BAY_STARTS)


def test_r_pose_pure_function_matches_eq_9():
    u, v = -7.0, 3.24
    assert parking.r_pose(u, v, 0.0, u, v, 0.0, 20.0, 5.0) == 1.0
    assert parking.r_pose(u + 4, v, 0.0, u, v, 0.0, 40.0, 5.0) == pytest.approx(0.9)
    assert parking.r_pose(u - 4, v, 0.0, u, v, 0.0, 20.0, 5.0) == pytest.approx(0.8)
    assert parking.r_pose(u, v + 1, 0.0, u, v, 0.0, 20.0, 5.0) == pytest.approx(0.8)
    assert parking.r_pose(u, v, math.radians(60), u, v, 0.0, 20.0, 5.0) == pytest.approx(0.5)
    assert parking.r_pose(u, v, math.radians(-120), u, v, 0.0, 20.0, 5.0) == 0.0
    assert parking.r_pose(u + 21, v, 0.0, u, v, 0.0, 20.0, 5.0) == 0.0
    assert parking.r_pose(u, v - 6, 0.0, u, v, 0.0, 20.0, 5.0) == 0.0
    assert parking.r_pose(u + 2, v - 0.5, math.radians(45), u, v, 0.0, 20.0, 5.0) == pytest.approx(
        0.9 * 0.9 * math.sqrt(0.5))


@pytest.mark.parametrize("offset, keywords, expected_r_pose", [
    ((0.0, 0.0, 0.0), {}, 1.0),                            # on target
    ((0.0, -1.0, 0.0), {}, 0.8),                           # 1 m short of the back wall
    ((4.0, -3.24, 0.0), {}, 0.8 * (1 - 3.24 / 5)),         # on the street centre, 4 m ahead
    ((4.0, -3.24, 0.0), {"x_max": 40.0}, 0.9 * (1 - 3.24 / 5)),  # the paper's text's x_max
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
    assert hit(np.array([hl + 0.29, hl + 0.31]), np.zeros(2), r, hl, hw).tolist() == [True, False]


@pytest.mark.parametrize("x, y, yaw, hit_cones", [
    (0.0, -1.5, 0.0, [(-1, -2.5), (1, -2.5)]),  # far-kerb cones 0.26 m from the car's right side
    (0.0, -1.4, 0.0, []),                       # 0.36 m: clear
    (1.0, -0.3, math.pi / 2, [(1, -2.5)]),      # facing +y: cone (1, -2.5) 0.295 m behind the rear
    (1.0, -0.2, math.pi / 2, []),               # 0.395 m behind: clear
    (0.0, -0.3, math.pi / 2, []),               # between two cones, each beyond a rear corner
])
def test_cone_hit_terminates_with_reward_minus_1_and_removes_the_cone(x, y, yaw, hit_cones):
    env = _parked_env(x, y, yaw)
    obs, reward, terminated, truncated, info = env.step(ZERO)
    hits = bool(hit_cones)
    assert terminated is hits and info["failure"] is hits and truncated is False
    assert reward == (-1.0 if hits else pytest.approx(0.05 * info["r_pose"], abs=1e-12))
    assert len(env.cones) == 56 - len(hit_cones)
    for cone in hit_cones:  # gone from the scene and from this step's observation
        assert not np.any(np.all(env.cones == cone, axis=1))
    ego = _ego(env)
    assert int(obs["objects"][:, 0].sum()) == int(np.all(np.abs(ego) < 30.0, axis=1).sum())
    assert len(parking.ParkingEnv()._scenes[env.bay_start]) == 56  # the scene itself is kept


@pytest.mark.parametrize("x, speed, leaves", [(24.9, 2.0, True), (24.0, 2.0, False),
                                               (-24.9, -2.0, True), (-24.0, -2.0, False)])
def test_leaving_the_street_terminates(x, speed, leaves):
    env = _parked_env(x, 0.0, 0.0, speed=speed)
    _, reward, terminated, truncated, info = env.step(ZERO)
    assert (abs(env.car.x) > 25.0) is leaves
    assert terminated is leaves and info["failure"] is leaves and truncated is False
    assert reward == (-1.0 if leaves else pytest.approx(0.05 * info["r_pose"], abs=1e-12))


def test_truncation_at_step_151_by_the_float_clock():
    clock = 0.0
    for _ in range(150):
        clock += 0.1
    # the original's running float sum of time (CarEnv 1a3a083, Env.py:209-210)
    assert clock < 15.0 and clock + 0.1 >= 15.0  # 14.999999999999963, then 15.09...
    env = parking.ParkingEnv()
    env.reset(seed=0)
    assert env.max_steps == parking.episode_steps(15.0, 0.1) == 151
    for step in range(1, 152):
        _, reward, terminated, truncated, _ = env.step(ZERO)
        assert not terminated and truncated is (step == 151)
    assert reward > 0.0  # the 151st step is rewarded
    text = parking.ParkingEnv(max_time=14.95)  # the paper's text: 15 s = 150 steps
    text.reset(seed=0)
    assert [text.step(ZERO)[3] for _ in range(150)] == [False] * 149 + [True]
    assert parking.episode_steps(1.0, 0.1) == 11  # ten 0.1 s sum to 0.9999999999999999 s
    with pytest.raises(ValueError, match="dt"):
        parking.ParkingEnv(dt=1e-4)  # 150,000 steps


def test_a_failing_last_step_is_not_truncated():
    env = parking.ParkingEnv()
    env.reset(seed=0)
    for _ in range(150):
        env.step(ZERO)
    car = env.car
    car.x, car.y, car.yaw = 0.0, -1.5, 0.0  # onto the far kerb's cones
    _, reward, terminated, truncated, info = env.step(ZERO)
    assert (reward, terminated, truncated, info["failure"]) == (-1.0, True, False, True)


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


def test_objects_are_the_seen_cones_in_array_order_then_zero_rows():
    env = parking.ParkingEnv()
    obs, _ = env.reset(seed=0)
    ego = _ego(env)
    # seed 0's start sees these 52, in the original's cone-array order (CarEnv 1a3a083,
    # SensorConeMap.py:50-64)
    index = list(range(2, 26)) + list(range(28, 56))
    assert obs["objects"][:52, 1:3] == pytest.approx(ego[index] / 30.0, abs=1e-7)
    assert np.all(obs["objects"][52:] == 0.0)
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
        # steer in rad
        assert obs["state"] == pytest.approx([car.speed / 10.0, car.steer], rel=1e-6)
        objects = obs["objects"]
        assert objects.shape == (100, 5) and objects.dtype == np.float32
        assert set(np.unique(objects[:, 0])) <= {0.0, 1.0}
        ego = _ego(env)
        seen = np.all(np.abs(ego) < 30.0, axis=1)
        n = int(seen.sum())
        assert np.all(objects[:n, 0] == 1.0) and np.all(objects[n:] == 0.0)
        assert np.all(objects[:n, 3] == 1.0) and np.all(objects[:n, 4] == 0.0)
        assert objects[:n, 1:3] == pytest.approx(ego[seen] / 30.0, abs=1e-6)
        assert np.all(np.abs(objects[:, 1:3]) <= 1.0)


def test_the_sensor_box_is_strict():
    env = _parked_env(-5.0, 0.0, 0.0)  # the cones at x = 25 m lie exactly 30 m ahead
    obs, *_ = env.step(ZERO)
    assert int(obs["objects"][:, 0].sum()) == 54
    assert np.max(obs["objects"][:, 1]) == pytest.approx(28 / 30)
    env = _parked_env(-4.9, 0.0, 0.0)
    obs, *_ = env.step(ZERO)
    assert int(obs["objects"][:, 0].sum()) == 56
    assert np.max(obs["objects"][:, 1]) == pytest.approx(29.9 / 30)


def test_state_bounds_and_the_texts_normalised_state():
    env = parking.ParkingEnv()
    space = env.observation_space["state"]
    assert (space.high.tolist() == pytest.approx([1.9, math.pi / 6])
            and np.all(space.low == -space.high))
    text = parking.ParkingEnv(normalise_state=True)
    assert text.observation_space["state"].high.tolist() == [1.0, 1.0]
    text.reset(seed=3)
    for _ in range(8):
        obs, *_ = text.step(np.array([1.0, 1.0]))
    car = text.car
    assert obs["state"] == pytest.approx([car.speed / 18.745212, car.steer / (math.pi / 6)],
                                         rel=1e-6)
    assert obs in text.observation_space


def test_more_cones_than_rows_keeps_the_nearest_in_array_order_and_warns_once():
    env = parking.ParkingEnv(n_objects=10)
    with pytest.warns(UserWarning, match="n_objects=10"):
        obs, _ = env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for _ in range(3):
            obs, *_ = env.step(ZERO)
    ego = _ego(env)
    nearest = np.sort(np.argsort(np.hypot(*ego.T), kind="stable")[:10])
    assert obs["objects"].shape == (10, 5) and np.all(obs["objects"][:, 0] == 1.0)
    assert obs["objects"][:, 1:3] == pytest.approx(ego[nearest] / 30.0, abs=1e-7)


# ---------------------------------------------------------------- API


def test_registration_keywords_and_their_validation():
    assert parking.ENV_ID == "lffds/Parking-v0"
    env = gymnasium.make("lffds/Parking-v0", x_max=40.0)
    assert isinstance(env.unwrapped, parking.ParkingEnv) and env.unwrapped.x_max == 40.0
    env.reset(seed=0)
    car = env.unwrapped.car
    assert all(isinstance(getattr(car, name), float)
               for name in ("x", "y", "yaw", "steer", "speed"))
    env.close()
    with pytest.raises(TypeError, match="x_maxx"):
        parking.ParkingEnv(x_maxx=20.0)
    for keyword, value in [("dt", -0.1), ("max_time", 0.0), ("y_max", float("nan")), ("c", -1.0),
                           ("n_objects", 0), ("steer_rate", "fast"), ("normalise_state", "yes"),
                           ("steer_max", 2.0), ("mass", True)]:
        with pytest.raises(ValueError, match=f"{keyword}="):
            parking.ParkingEnv(**{keyword: value})
    with pytest.raises(ValueError, match="render_mode"):
        parking.ParkingEnv(render_mode="ascii")
    doc = parking.ParkingEnv.__doc__
    assert re.findall(r"## (.+)", doc) == ["Description", "Action Space", "Observation Space",
                                           "Rewards", "Starting State", "Episode End", "Arguments"]
    for name in inspect.signature(parking.ParkingEnv.__init__).parameters:
        if name != "self":
            assert name in doc, f"keyword {name} is not documented"


def test_a_reward_weight_whose_return_overflows_float32_is_refused_at_start(tmp_path,
                                                                            finished_run):
    """c=1e308 wrote inf returns and nan std into evals.csv and trained on: refused before the env
    is made."""
    with pytest.raises(ValueError, match=r"^c=1e\+308: expected at most 2.25e\+36, so that a "
                                         r"return of up to c x 151 "):
        parking.ParkingEnv(c=1e308)
    with pytest.raises(ValueError, match="c x 1001 steps"):
        parking.ParkingEnv(c=1e36, max_time=100.0, dt=0.1)
    assert parking.ParkingEnv(c=2e36).c == 2e36
    refused([*MINI, "--steps", "5", "--env-kw", "c=1e308", "--out", tmp_path / "run"],
            "c=1e+308: expected at most")
    refused(["--eval", finished_run / "agent.pt", "--env-kw", "c=1e308"],
            "c=1e+308: expected at most")
    assert not (tmp_path / "run").exists()


def test_a_car_whose_physics_cannot_stay_finite_is_refused_or_stops_at_that_step():
    """Through gymnasium, power=1e300 observed an infinite speed, and mass=1e-300 ended in `math
    domain error` (issue 57). A car whose speed bound, top speed + dt x power / (2 m/s x mass),
    is beyond float32 once observed is refused by name; one whose pose leaves the finite numbers
    (here a wheelbase of 5e-324 m turns it by more than 1e308 rad in one step) raises at that
    step, naming the keywords behind it, before anything non-finite is returned."""
    for keywords in ({"power": 1e300}, {"mass": 1e-300},
                     {"power": 1e300, "normalise_state": True}):
        (name, value), *_ = keywords.items()
        with pytest.raises(ValueError, match=re.escape(f"{name}={value!r}") + ".*: expected a car "
                           "whose speed stays a float32 number"):
            gymnasium.make("lffds/Parking-v0", **keywords)
    env = parking.ParkingEnv(power=1e40)  # accepted: the car leaves the street at once
    env.reset(seed=0)
    for _ in range(20):  # full throttle, stepping on after the end
        obs, reward, *_ = env.step(np.ones(2, np.float32))
        assert np.isfinite(obs["state"]).all() and math.isfinite(reward)
    env = gymnasium.make("lffds/Parking-v0", wheelbase=5e-324)
    env.reset(seed=0)
    with pytest.raises(FloatingPointError, match=r"^ParkingEnv: .* step 1 .*wheelbase=5e-324"):
        env.step(np.ones(2, np.float32))


def test_bad_actions_raise_and_out_of_range_is_clipped():
    env = parking.ParkingEnv()
    env.reset(seed=0)
    for bad in ([0.0, 0.0, 0.0], [[0.0, 0.0]], 0.5, ["a", "b"]):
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
    assert (a["objects"].tobytes() == b["objects"].tobytes()
            and a["state"].tobytes() == b["state"].tobytes())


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

SIMPLE_CSV = HERE / "tests" / "data" / "simple_reference.csv"  # from the original CarEnv 1a3a083
ROAD_F_Z = 700 * 9.81 / 2  # N, normal load per axle of the paper-era car


def _road_reference_runs():
    runs = {}
    with open(SIMPLE_CSV) as f:
        for row in csv.DictReader(f):
            runs.setdefault(row["maneuver"], []).append({k: (v if k == "maneuver" else float(v))
                                                         for k, v in row.items()})
    return runs


def _road_stadium(straight, radius, spacing=1.0):
    """A closed stadium (counter-clockwise) whose first straight runs along +x from the origin, (n,
    2) m."""
    points = []
    for u in np.arange(0.0, 2 * straight + 2 * math.pi * radius, spacing):
        if u < straight:
            points.append((u, 0.0))
        elif u < straight + math.pi * radius:
            phi = (u - straight) / radius
            points.append((straight + radius * math.sin(phi), radius - radius * math.cos(phi)))
        elif u < 2 * straight + math.pi * radius:
            points.append((2 * straight + math.pi * radius - u, 2 * radius))
        else:
            phi = (u - 2 * straight - math.pi * radius) / radius
            points.append((-radius * math.sin(phi), radius + radius * math.cos(phi)))
    return np.array(points)


def _road_straight():
    """A Track whose first 600 m run straight along +x from the origin."""
    return countryroad.Track(_road_stadium(600.0, 50.0, spacing=2.0))


def _road_env(track, monkeypatch, **keywords):
    """An env reset onto the given Track instead of a random one."""
    monkeypatch.setattr(countryroad, "make_track", lambda rng: track)
    env = CountryRoadEnv(**keywords)
    return env, env.reset(seed=0)[0]


def _road_body_velocity(car):
    c, s = math.cos(car.yaw), math.sin(car.yaw)
    return c * car.vx_world + s * car.vy_world, c * car.vy_world - s * car.vx_world


def _road_place_cone(env, k, ex, ey):
    """Move cone k to (ex, ey) m in the car's frame."""
    car = env.car
    c, s = math.cos(car.yaw), math.sin(car.yaw)
    env.track.cones[k] = (car.x + c * ex - s * ey, car.y + s * ex + c * ey)


ROAD_RELEASED = [0.0, -1.0, -1.0]  # both pedals released: a car at rest stays exactly at rest


# --------------------------------------------------------------------------------------------
# the car: SimpleModel against the original's reference manoeuvres
# --------------------------------------------------------------------------------------------

def test_road_replays_simple_reference_through_env_step(monkeypatch):
    """All eight manoeuvres of simple_reference.csv, each from rest at the origin facing +x,
    through env.step: pose, velocities, yaw rate, steering and the state observation (with its
    one-sub-step lag) to 1e-6 relative."""
    runs = _road_reference_runs()
    assert sorted(runs) == sorted(["launch", "throttle_coast_brake", "circle_half_lock",
                                   "step_steer",
                                   "power_in_turn", "steer_sweep", "brake_in_turn", "zero_action"])
    for name, rows in runs.items():
        env, observation = _road_env(_road_straight(), monkeypatch)
        assert np.all(observation["state"] == 0.0)  # the original observes zeros at reset
        env.car.reset(0.0, 0.0, 0.0)  # the reference's start: at the origin facing +x
        for row in rows[1:]:
            action = [row["a_steer"], row["a_throttle"], row["a_brake"]]
            pedals = countryroad.interpret(action)
            want = [row["steer_target_rad"], row["throttle_pedal"], row["brake_pedal"]]
            assert pedals == pytest.approx(want, rel=1e-6, abs=1e-9), (name, row["t_s"])
            observation = env.step(action)[0]
            car = env.car
            got = [car.x, car.y, car.yaw, *_road_body_velocity(car), car.yaw_rate, car.steer,
                   *observation["state"]]
            want = [row[k] for k in ("x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps", "yaw_rate_radps",
                                     "steer_rad", "obs_vx", "obs_vy", "obs_yaw_rate", "obs_steer")]
            assert got == pytest.approx(want, rel=1e-6, abs=1e-9), (name, row["t_s"])
        assert car.speed == pytest.approx(rows[-1]["vx_mps"], rel=1e-6, abs=1e-9)


def test_road_top_speed_normaliser_and_terminal_speed():
    assert countryroad.TOP_SPEED == pytest.approx((60e3 / 0.90625) ** (1 / 3), rel=1e-15)
    assert countryroad.TOP_SPEED == pytest.approx(40.4546, abs=5e-5)
    # terminal speed: P / v = drag v^2 + rolling resistance of both axles, by bisection
    lo, hi = 30.0, 40.4546
    for _ in range(60):
        v = (lo + hi) / 2
        lo, hi = ((v, hi) if 60e3 / v > 0.90625 * v * v + 2 * 0.01 * ROAD_F_Z * math.tanh(5 * v)
                  else (lo, v))
    # the terminal speed at full throttle, drag and rolling resistance (CarEnv 1a3a083,
    # SimpleModel.py:90-106)
    assert round(v, 2) == 39.83
    car = countryroad.SimpleModel()
    for _ in range(1200):  # 120 s of full throttle
        car.step(*countryroad.interpret([0.0, 1.0, -1.0]))
    assert car.speed == pytest.approx(v, abs=1e-3) and car.speed < countryroad.TOP_SPEED


def _road_creep_speed():
    """m/s, the zero action's steady speed: both pedals half-way, the front tyre asked for 15 kN
    (half of 60 kW below 2 m/s) spins, passing its floor 0.35 F_z forward, which balances both
    axles' brakes (half of 7,500 N, fading as tanh(5 u)) on the rear tyre, its rolling resistance
    and drag; by bisection."""
    lo, hi = 0.0, 1.0
    for _ in range(60):
        u = (lo + hi) / 2
        lo, hi = ((u, hi) if 0.35 * ROAD_F_Z > (0.25 * 7500 + 0.01 * ROAD_F_Z) * math.tanh(5 * u)
                  + 0.90625 * u * u else (lo, u))
    return u


def test_road_launch_brake_and_creep_follow_the_originals_run():
    """The car's launch, brake and creep figures as the original's car ran them
    (simple_reference.csv's launch, throttle_coast_brake and zero_action, a row each 0.1 s), and
    the creep as the balance of forces _road_creep_speed solves."""
    runs = _road_reference_runs()
    at = lambda name, t: next(r for r in runs[name] if abs(r["t_s"] - t) < 1e-9)
    full = countryroad.interpret([0.0, 1.0, -1.0])
    car = countryroad.SimpleModel()
    speeds = []
    for _ in range(20):
        car.step(*full)
        speeds.append(car.speed)
    # 1.671 and 3.330 m/s after 1 and 2 s
    assert (speeds[9], speeds[19]) == pytest.approx(
        (at("launch", 1.0)["vx_mps"], at("launch", 2.0)["vx_mps"]), rel=1e-6)
    # throttle 8 s, coast 2 s, then full brake: 21.2 m/s, at rest by 12.2 s, 22.2 m later
    for _ in range(60):
        car.step(*full)
    for _ in range(20):
        car.step(*countryroad.interpret([0.0, -1.0, -1.0]))
    assert car.speed == pytest.approx(at("throttle_coast_brake", 10.0)["vx_mps"], rel=1e-6)
    x_brake, speeds = car.x, []
    for _ in range(25):
        car.step(*countryroad.interpret([0.0, -1.0, 1.0]))
        speeds.append(car.speed)
    braking = [r for r in runs["throttle_coast_brake"] if r["t_s"] > 10.05]
    stop = next(i for i, r in enumerate(braking) if r["vx_mps"] < 1e-3)  # the original at rest
    assert braking[stop]["t_s"] == pytest.approx(12.2)
    assert speeds[stop - 1] > 0.05 and speeds[stop] < 1e-3
    # never reverses
    assert min(speeds) >= 0.0 and car.x - x_brake == pytest.approx(
        braking[-1]["x_m"] - at("throttle_coast_brake", 10.0)["x_m"], abs=1e-6)
    # the zero action presses both pedals half-way: the car creeps at 0.148 m/s, above the idle
    # threshold
    car = countryroad.SimpleModel()
    for _ in range(100):
        car.step(*countryroad.interpret([0.0, 0.0, 0.0]))
    assert car.speed == pytest.approx(at("zero_action", 10.0)["vx_mps"], rel=1e-6)
    assert car.speed == pytest.approx(_road_creep_speed(), rel=1e-9)


def test_road_car_at_rest_stays_at_rest():
    for action in ([0.0, -1.0, -1.0], [0.0, -1.0, 1.0], [0.0, -0.95, 0.3]):
        car = countryroad.SimpleModel()
        car.reset(3.0, -2.0, 1.0)
        for _ in range(100):
            car.step(*countryroad.interpret(action))
        assert ((car.x, car.y, car.yaw, car.vx_world, car.vy_world, car.yaw_rate, car.steer)
                == (3.0, -2.0, 1.0, 0, 0, 0, 0))


def test_road_random_driving_stays_finite_and_inside_the_observation_bounds():
    """20,000 steps of random actions, each held 0.5 s so that slides and spins develop, the car
    put back at a random speed every 20 s: the state stays finite and inside the declared box."""
    rng = np.random.default_rng(7)
    car, worst_v, worst_w = countryroad.SimpleModel(), 0.0, 0.0
    for k in range(20_000):
        if k % 200 == 0:
            car.reset(car.x, car.y, car.yaw, speed=rng.uniform(0.0, 40.0))
        if k % 5 == 0:
            pedals = countryroad.interpret(rng.uniform(-1.0, 1.0, 3).tolist())
        car.step(*pedals)
        state = [car.x, car.y, car.yaw, car.vx_world, car.vy_world, car.yaw_rate, car.seen_vx,
                 car.seen_vy]
        assert all(map(math.isfinite, state)), k
        worst_v, worst_w = (max(worst_v, abs(car.seen_vx), abs(car.seen_vy)),
                            max(worst_w, abs(car.yaw_rate)))
    assert (worst_v < countryroad.VELOCITY_BOUND * countryroad.TOP_SPEED
            and worst_w < countryroad.YAW_RATE_BOUND)
    assert worst_w > 1.0  # it did slide and spin


def test_road_combined_force_curve_g():
    g = countryroad.grip
    # continuous with the identity
    assert g(0.7 * ROAD_F_Z) == pytest.approx(0.7 * ROAD_F_Z, rel=1e-12)
    h = 1e-3 * ROAD_F_Z
    assert ((g(0.7 * ROAD_F_Z + h) - g(0.7 * ROAD_F_Z - h)) / (2 * h)
            == pytest.approx(1.0, rel=1e-9))  # slope 1
    n = np.linspace(0.7, 5.0, 4301) * ROAD_F_Z
    values = np.array([g(x) for x in n])
    assert (values.max() == pytest.approx(1.1 * ROAD_F_Z, rel=1e-12)
            and n[values.argmax()] == pytest.approx(1.5 * ROAD_F_Z))
    floor = n >= (1.5 + math.sqrt(1.2)) * ROAD_F_Z  # 2.595 F_z
    assert np.all(values[floor] == 0.35 * ROAD_F_Z) and np.all(values[~floor] > 0.35 * ROAD_F_Z)
    # below 0.7 F_z a tyre passes its demand; lateral demand alone saturates at 0.875 F_z
    assert countryroad.tyre(0.3 * ROAD_F_Z, 20.0, 0.0, 5.0) == pytest.approx(
        (0.3 * ROAD_F_Z - 0.01 * ROAD_F_Z, 0.0), rel=1e-9)
    # rolling resistance 0 at U = 0, alpha past 0.35 rad
    fx, fy = countryroad.tyre(0.0, 0.0, 20.0, 6.0)
    assert fx == 0.0 and fy == pytest.approx(-(1.1 - 0.6 ** 2 / 1.6) * ROAD_F_Z, rel=1e-6)


def test_road_steering_rate_and_pedal_mapping():
    car = countryroad.SimpleModel()
    car.step(math.pi / 6, 0.0, 0.0)
    assert car.steer == pytest.approx(10 * 0.01 * math.radians(60), rel=1e-12)  # 60 deg/s
    for _ in range(5):
        car.step(math.pi / 6, 0.0, 0.0)
    assert car.steer == math.pi / 6
    interpret = countryroad.interpret
    # the zero action: both pedals half-way
    assert interpret([3.0, 0.0, 0.0]) == (math.pi / 6, 0.5, 0.5)
    assert interpret([-1.0, 0.9, -0.9]) == (-math.pi / 6, 1.0, 0.0)  # dead zones beyond +-0.9
    assert interpret([0.5, 0.45, -0.45]) == pytest.approx((math.pi / 12, 0.75, 0.25), rel=1e-12)


# --------------------------------------------------------------------------------------------
# track
# --------------------------------------------------------------------------------------------

def _road_crossing(loop):
    """Any two non-adjacent segments of the closed polyline that properly cross (brute force)."""
    a, b = loop, np.roll(loop, -1, 0)

    def orient(p, q, r):
        return np.sign((q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1])
                       - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0]))

    ai, bi, aj, bj = a[:, None], b[:, None], a[None], b[None]
    cross = ((orient(ai, bi, aj) * orient(ai, bi, bj) < 0)
             & (orient(aj, bj, ai) * orient(aj, bj, bi) < 0))
    i, j = np.indices(cross.shape)
    return bool(np.any(cross & (abs(i - j) > 1) & (abs(i - j) < len(loop) - 1)))


def _road_distance_side(points, track):
    """Distance (m) of each point to the centre line and its side (+1 left of the driving
    direction)."""
    p = points[:, None] - track.centre[None]
    t = np.clip((p * track.tangent[None]).sum(-1), 0.0, track.seg_length[None])
    q = p - t[..., None] * track.tangent[None]
    dist = np.sqrt((q ** 2).sum(-1))
    k = dist.argmin(1)
    (tx, ty), (px, py) = track.tangent[k].T, p[np.arange(len(points)), k].T
    side = np.sign(tx * py - ty * px)
    return dist.min(1), side


def test_road_tracks_run_counter_clockwise_with_type_2_cones_on_the_left():
    lengths, counts = [], []
    for seed in range(25):
        track = countryroad.make_track(np.random.default_rng(seed))
        c = track.centre
        area = 0.5 * np.sum(c[:, 0] * np.roll(c[:, 1], -1) - np.roll(c[:, 0], -1) * c[:, 1])
        assert area > 0, seed  # counter-clockwise along the driving direction, on every track
        assert not _road_crossing(c), seed
        # the road band does not overlap itself: stretches apart along the road by more than
        # a U-turn of radius 4 m are at least 8 m apart (up to the 1 m resampling)
        d = np.hypot(c[:, 0, None] - c[:, 0], c[:, 1, None] - c[:, 1])
        along = np.abs(track.s[:, None] - track.s)
        along = np.minimum(along, track.length - along)
        assert d[along > math.pi * 4.0 + 2.0].min() > 8.0 - 1.0, seed
        dist, side = _road_distance_side(track.cones, track)
        assert (np.all(side[track.cone_type == 2] > 0)
                and np.all(side[track.cone_type == 1] < 0)), seed
        assert np.all(track.cone_type[:-1] <= track.cone_type[1:])  # right edge first, then left
        assert (3.3 < dist.min() and dist.max() < 3.7
                and np.mean(np.abs(dist - 3.5) < 0.02) > 0.9), seed
        for kind in (1, 2):  # consecutive cones 5 m apart; the loop's last gap what is left
            gaps = np.linalg.norm(np.diff(track.cones[track.cone_type == kind], axis=0), axis=1)
            assert np.allclose(gaps, 5.0, rtol=1e-9), seed
        lengths.append(track.length)
        counts.append(len(track.cones))
    # note: 388-601, 500
    assert 380 < min(lengths) and max(lengths) < 610 and 470 < np.median(lengths) < 520
    assert 150 <= min(counts) and max(counts) <= 245  # note: 155-241


def test_road_cone_rows_skip_the_folds_of_corners_tighter_than_35_m():
    """A 60 m square with 1 m corner radii: the inner offset curve folds at every corner; the
    cones follow the road's edge around it instead (a buffer ring's behaviour)."""
    corners, points = [(59.0, 1.0), (59.0, 59.0), (1.0, 59.0), (1.0, 1.0)], []
    for k, (cx, cy) in enumerate(corners):  # counter-clockwise: a quarter circle, then a straight
        a = (k - 1) * math.pi / 2
        points += [(cx + math.cos(a + t), cy + math.sin(a + t))
                   for t in np.arange(0.0, math.pi / 2, 0.25)]
        end, heading = (np.array([cx + math.cos(a + math.pi / 2),
                                  cy + math.sin(a + math.pi / 2)]), a + math.pi)
        points += [tuple(end + s * np.array([math.cos(heading), math.sin(heading)]))
                   for s in np.arange(0.0, 58.0)]
    track = countryroad.Track(np.array(points))
    dist, side = _road_distance_side(track.cones, track)
    assert 3.4 < dist.min() and dist.max() < 3.5 + 1e-9
    assert np.all(side[track.cone_type == 2] > 0) and np.all(side[track.cone_type == 1] < 0)


def test_road_track_start_and_generator_steps():
    env = CountryRoadEnv()
    for seed in range(5):
        env.reset(seed=seed)
        track, car = env.track, env.car
        assert (car.x, car.y) == tuple(track.centre[0]) and car.speed == 0.0 and car.steer == 0.0
        # facing along the closing segment, into the start: the original's
        # -(centerline[1] - centerline[0])
        assert car.yaw == math.atan2(*(track.centre[0] - track.centre[-1])[::-1])
        assert abs(math.remainder(car.yaw - math.atan2(*track.tangent[0][::-1]),
                                  2 * math.pi)) < 0.5
    # push_apart moves a pair closer than 15 m by the whole deficit each: 30 - d apart
    pair = countryroad.push_apart(np.array([[0.0, 0.0], [10.0, 0.0]]))
    assert pair[:, 1].tolist() == [0.0, 0.0] and pair[1, 0] - pair[0, 0] == pytest.approx(20.0)
    # the hull: clockwise from the lowest point, every point on or right of every edge
    points = np.random.default_rng(3).uniform(0, 150, (18, 2))
    hull = countryroad.convex_hull(points)
    assert hull[0].tolist() == points[points[:, 1].argmin()].tolist()
    edge, rel = np.roll(hull, -1, 0) - hull, points[None] - hull[:, None]
    assert np.all(edge[:, None, 0] * rel[..., 1] - edge[:, None, 1] * rel[..., 0] <= 1e-9)
    # the spline: 20 samples per segment from P_i-1 to P_i, both ends
    control = countryroad.make_non_convex(hull, np.random.default_rng(0))
    line = countryroad.catmull_rom(control)
    assert line.shape == (20 * len(control), 2) and len(control) == 2 * len(hull)
    assert np.allclose(line[::20], np.roll(control, 1, 0)) and np.allclose(line[19::20], control)
    # band test on known shapes: a circle passes, a figure eight and a 6 m hairpin do not
    theta = np.linspace(0, 2 * np.pi, 300, endpoint=False) + 0.01
    assert not countryroad.band_overlaps(np.stack([50 * np.cos(theta), 50 * np.sin(theta)], 1))
    assert countryroad.band_overlaps(np.stack([50 * np.sin(theta), 25 * np.sin(2 * theta)], 1))
    # two straights gap m apart, U-turns of radius gap / 2
    for gap, overlaps in ((6.0, True), (9.0, False)):
        assert countryroad.band_overlaps(_road_stadium(100.0, gap / 2, 0.5)) == overlaps
    # the same seed, the same track
    a, b = (countryroad.make_track(np.random.default_rng(7)) for _ in range(2))
    assert np.array_equal(a.centre, b.centre) and np.array_equal(a.cones, b.cones)


# --------------------------------------------------------------------------------------------
# observation
# --------------------------------------------------------------------------------------------

def test_road_objects_are_the_cones_in_the_strict_box_in_array_order():
    env = CountryRoadEnv()
    env.reset(seed=4)
    rng = np.random.default_rng(0)
    for step in range(60):
        observation, _, terminated, truncated, _ = env.step(
            rng.uniform([-0.3, 0.5, -1.0], [0.3, 1.0, -0.9]))
        if terminated or truncated:
            break
        assert env.observation_space.contains(observation)
        car, track, objects = env.car, env.track, observation["objects"]
        c, s = math.cos(car.yaw), math.sin(car.yaw)
        rel = track.cones - (car.x, car.y)
        ex, ey = rel[:, 0] * c + rel[:, 1] * s, rel[:, 1] * c - rel[:, 0] * s
        seen = np.flatnonzero(env.cone_alive & (ex > -15) & (ex < 60) & (ey > -35) & (ey < 35))
        k = len(seen)
        assert 10 <= k <= 100 and np.all(objects[:k, 0] == 1.0) and np.all(objects[k:] == 0.0)
        assert (np.allclose(objects[:k, 1], ex[seen] / 60, atol=1e-6)
                and np.allclose(objects[:k, 2], ey[seen] / 60, atol=1e-6))
        # right edge
        assert np.array_equal(objects[:k, 3], (track.cone_type[seen] == 1).astype(np.float32))
        # left edge
        assert np.array_equal(objects[:k, 4], (track.cone_type[seen] == 2).astype(np.float32))
    assert step >= 20  # checked on at least 20 steps


def test_road_box_edges_are_strict_and_columns_follow_left_first(monkeypatch):
    for left_first in (False, True):
        env, _ = _road_env(_road_straight(), monkeypatch, left_first=left_first)
        # on the straight, far from every cone the test does not move
        env.car.reset(500.0, 0.0, 0.0)
        inside = [(59.999, 0.0), (-14.999, 10.0), (30.0, 34.999), (30.0, -34.999)]
        outside = [(60.0, 0.0), (-15.0, 10.0), (30.0, 35.0), (30.0, -35.0)]
        far = np.flatnonzero(np.abs(env.track.cones[:, 0] - 500.0) > 200)
        for k, (ex, ey) in zip(far, inside + outside):
            _road_place_cone(env, k, ex, ey)
        objects = env.step(ROAD_RELEASED)[0]["objects"]
        seen = objects[objects[:, 0] == 1.0]
        got = {(round(x * 60, 3), round(y * 60, 3)) for x, y in seen[:, 1:3].tolist()}
        assert set(inside) <= got and not set(outside) & got
        left = env.track.cone_type[far[0]] == 2  # the first moved cone's edge, in its row
        row = seen[np.argmin(np.abs(seen[:, 1] * 60 - 59.999))]
        assert row[3:].tolist() == ([1.0, 0.0] if left == left_first else [0.0, 1.0])


def test_road_more_cones_than_rows_keeps_the_first_in_array_order_and_warns_once():
    env = CountryRoadEnv(n_objects=8)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        observation, _ = env.reset(seed=2)
        env.step(ROAD_RELEASED)
    assert len([w for w in caught if "n_objects=8" in str(w.message)]) == 1
    car, objects = env.car, observation["objects"]
    c, s = math.cos(car.yaw), math.sin(car.yaw)
    rel = env.track.cones - (car.x, car.y)
    ex, ey = rel[:, 0] * c + rel[:, 1] * s, rel[:, 1] * c - rel[:, 0] * s
    first = np.flatnonzero((ex > -15) & (ex < 60) & (np.abs(ey) < 35))[:8]
    assert objects.shape == (8, 5) and np.allclose(objects[:, 1] * 60, ex[first], atol=1e-4)


def test_road_yaw_rate_scale_divides_the_yaw_rate_and_its_bound():
    raw, scaled = CountryRoadEnv(), CountryRoadEnv(yaw_rate_scale=2.0)
    for env in (raw, scaled):
        env.reset(seed=1)
        for _ in range(15):
            state = env.step([1.0, 0.5, -1.0])[0]["state"]
    assert state[2] == pytest.approx(scaled.car.yaw_rate / 2.0, rel=1e-6) and abs(state[2]) > 0.1
    assert raw.observation_space["state"].high[2] == pytest.approx(2 * math.pi)
    assert scaled.observation_space["state"].high[2] == pytest.approx(math.pi)
    assert (raw.observation_space["objects"].high[0].tolist()
            == pytest.approx([1.0, 1.0, 35 / 60, 1.0, 1.0]))
    assert (raw.observation_space["objects"].low[0].tolist()
            == pytest.approx([0.0, -0.25, -35 / 60, 0.0, 0.0]))


# --------------------------------------------------------------------------------------------
# reward, cones, termination, truncation
# --------------------------------------------------------------------------------------------

def test_road_reward_is_001_of_the_speed_along_the_track(monkeypatch):
    env, _ = _road_env(_road_straight(), monkeypatch)
    env.car.reset(100.0, 0.0, 0.0, speed=20.0)
    for _ in range(10):
        _, reward, terminated, truncated, info = env.step([0.0, -1.0, -1.0])
        assert not (terminated or truncated) and info["speed"] == env.car.vx_world  # along +x
        assert reward == pytest.approx(0.01 * env.car.vx_world, rel=1e-12)
    assert set(info) == {"failure", "speed", "cones_hit", "progress"} and info["failure"] is False
    # the arc from the start, the origin
    assert info["progress"] == pytest.approx(env.car.x, rel=1e-9)
    env.car.reset(300.0, 0.0, math.pi / 2, speed=3.0)  # across the road: no speed along it
    _, reward, _, _, info = env.step([0.0, -1.0, -1.0])
    assert abs(info["speed"]) < 1e-12 and abs(reward) < 1e-12


def test_road_the_track_direction_is_the_chord_over_the_next_half_metre(monkeypatch):
    # m, a circle (counter-clockwise): the chord turns 0.25 m / radius from the tangent
    radius = 5.0
    theta = np.arange(0.0, 2 * math.pi, 0.05 / radius)
    env, _ = _road_env(countryroad.Track(np.stack([radius * np.cos(theta),
                                                   radius * np.sin(theta)], 1)), monkeypatch)
    env.car.reset(radius * math.cos(1.0), radius * math.sin(1.0), 1.0 + math.pi / 2, speed=3.0)
    _, reward, terminated, _, info = env.step(ROAD_RELEASED)
    car = env.car
    # the closest point's angle; the chord's direction is phi + pi/2 + 0.25 / radius
    phi = math.atan2(car.y, car.x)
    direction = phi + math.pi / 2 + 0.25 / radius
    v_f = car.vx_world * math.cos(direction) + car.vy_world * math.sin(direction)
    assert (not terminated and info["speed"] == pytest.approx(v_f, rel=1e-4)
            and reward == pytest.approx(0.01 * v_f, rel=1e-4))
    assert info["speed"] < 0.999 * math.hypot(car.vx_world, car.vy_world)  # not the tangent


def test_road_a_hit_cone_costs_02_once_and_leaves_the_observation(monkeypatch):
    env, _ = _road_env(_road_straight(), monkeypatch)
    env.car.reset(500.0, 0.0, 0.0)
    far = np.flatnonzero(np.abs(env.track.cones[:, 0] - 500.0) > 200)
    # within 0.3 m of the box
    hit = [(1.905 + 0.29, 0.0), (1.905 + 0.2, 0.74 + 0.2), (-1.0, -0.74 - 0.29)]
    miss = [(1.905 + 0.31, 0.0), (1.905 + 0.22, 0.74 + 0.22), (-1.0, -0.74 - 0.31)]
    for k, (ex, ey) in zip(far, hit + miss):
        _road_place_cone(env, k, ex, ey)
    observation, reward, terminated, _, info = env.step(ROAD_RELEASED)
    assert (reward == pytest.approx(-0.2 * 3, abs=1e-12) and info["cones_hit"] == 3
            and not terminated)
    assert not env.cone_alive[far[:3]].any() and env.cone_alive[far[3:6]].all()
    xy = {(round(x * 60, 2), round(y * 60, 2)) for x, y in observation["objects"][:, 1:3].tolist()}
    assert not {(round(x, 2), round(y, 2)) for x, y in hit} & xy
    assert {(round(x, 2), round(y, 2)) for x, y in miss} <= xy
    for _ in range(3):
        _, reward, _, _, info = env.step(ROAD_RELEASED)
        assert reward == 0.0 and info["cones_hit"] == 3


def test_road_leaving_the_road_gives_exactly_minus_one_and_terminates(monkeypatch):
    for offset, fails in ((3.99, False), (4.01, True), (-4.01, True)):
        env, _ = _road_env(_road_straight(), monkeypatch)
        env.car.reset(500.0, offset, 0.0)
        _, reward, terminated, truncated, info = env.step(ROAD_RELEASED)
        assert terminated == fails == info["failure"] and not truncated
        assert reward == (-1.0 if fails else pytest.approx(-0.2 * info["cones_hit"]))
    # on random tracks, straight full throttle leaves the road, ending in exactly -1
    env = CountryRoadEnv()
    env.reset(seed=1)
    rewards = []
    for _ in range(600):
        _, reward, terminated, truncated, info = env.step([0.0, 1.0, -1.0])
        rewards.append(reward)
        if terminated or truncated:
            break
    assert (terminated and not truncated and rewards[-1] == -1.0 and min(rewards[:-1]) > -1.0
            and info["failure"])


def test_road_released_pedals_truncate_on_the_51st_idle_step_with_return_0():
    env = CountryRoadEnv()
    for seed in range(3):
        env.reset(seed=seed)
        for step in range(1, 52):
            _, reward, terminated, truncated, _ = env.step(ROAD_RELEASED)
            assert reward == 0.0 and not terminated and truncated == (step == 51)
    env = CountryRoadEnv(idle_time=None)
    env.reset(seed=0)
    assert not any(any(env.step(ROAD_RELEASED)[2:4]) for _ in range(200))


def test_road_idle_counts_consecutive_slow_steps():
    env = CountryRoadEnv()
    env.reset(seed=5)
    actions = [ROAD_RELEASED] * 30 + [[0.0, 1.0, -1.0]] * 3 + [[0.0, -1.0, 1.0]] * 200
    idle_run = 0
    for step, action in enumerate(actions, 1):
        x0, y0 = env.car.x, env.car.y
        _, _, terminated, truncated, _ = env.step(action)
        idle_run = idle_run + 1 if math.hypot(env.car.x - x0, env.car.y - y0) / 0.1 < 0.1 else 0
        assert not terminated and truncated == (idle_run == 51), step
        if truncated:
            break
    assert truncated and step > 51  # the moving steps reset the count


def test_road_zero_action_lasts_600_steps_with_return_089(monkeypatch):
    """The zero action creeps along the road for the whole minute: 600 steps of 0.01 x the speed
    along the road, the original car's speeds of its first 10 s (zero_action in
    simple_reference.csv) then 50 s at their steady creep speed, 0.8877 on a straight road; on a
    random one the road bends away from the car's heading, which only lowers the speed along it
    (by 0.2 % at seed 0)."""
    creep = [row["vx_mps"] for row in _road_reference_runs()["zero_action"][1:]]  # 0.1-10 s
    assert creep[-1] == creep[-2] == pytest.approx(_road_creep_speed(), rel=1e-9)  # steady
    expected = 0.01 * (sum(creep) + (600 - len(creep)) * creep[-1])
    returns = []
    # the random road first: _road_env replaces make_track for the rest of the test
    for make in (CountryRoadEnv, lambda: _road_env(_road_straight(), monkeypatch)[0]):
        env = make()
        env.reset(seed=0)
        total = 0.0
        for step in range(1, 601):
            _, reward, terminated, truncated, _ = env.step([0.0, 0.0, 0.0])
            total += reward
            assert not terminated and truncated == (step == 600)
        returns.append(total)
    random_road, straight = returns
    assert straight == pytest.approx(expected, rel=1e-5)
    assert 0.99 * expected < random_road < expected
    env = CountryRoadEnv(time_limit=3.0, idle_time=None)
    env.reset(seed=0)
    assert [any(env.step(ROAD_RELEASED)[2:4]) for _ in range(30)] == [False] * 29 + [True]


# --------------------------------------------------------------------------------------------
# API
# --------------------------------------------------------------------------------------------

def test_road_bad_actions_raise_and_out_of_range_is_clipped():
    env = CountryRoadEnv()
    env.reset(seed=0)
    for bad in ([0.0, 1.0], np.zeros((1, 3)), [0.0, float("nan"), 0.0], [float("inf"), 0.0, 0.0],
                ["a", 0, 0]):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    a, b, c = CountryRoadEnv(), CountryRoadEnv(), CountryRoadEnv()
    for env in (a, b, c):
        env.reset(seed=5)
    for _ in range(20):  # beyond [-1, 1] clips; +-0.9 is already the dead zone's full pedal
        first, second, third = (a.step([7.0, 3.0, -9.0]), b.step([1.0, 1.0, -1.0]),
                                c.step([1.0, 0.9, -0.9]))
        assert np.array_equal(first[0]["state"], second[0]["state"]) and first[1] == second[1]
        assert np.array_equal(third[0]["state"], second[0]["state"])


def test_road_keywords_and_reset_options_are_validated():
    with pytest.raises(TypeError, match="road_widht"):
        CountryRoadEnv(road_widht=6.0)
    for name, value in (("dt", 0.0), ("dt", float("nan")), ("time_limit", True),
                        ("idle_time", "5"), ("idle_speed", -0.1), ("n_objects", 0),
                        ("n_objects", 2.5), ("yaw_rate_scale", 0.0),
                        ("left_first", "yes"), ("render_mode", "ascii")):
        with pytest.raises(ValueError, match=name):
            CountryRoadEnv(**{name: value})
    with pytest.raises(ValueError, match="100000"):
        CountryRoadEnv(dt=1e-4)  # 600,000 steps
    CountryRoadEnv(dt=0.2, time_limit=20000.0)  # exactly 100,000 steps is accepted
    env = CountryRoadEnv()
    for options in ({"track": None}, [], 0, ""):  # anything but None or {}, as Parking
        with pytest.raises(ValueError, match="accepts no options"):
            env.reset(options=options)
    env.reset(options={})
    env.reset(options=None)


def test_road_keywords_whose_physics_cannot_stay_finite_are_refused_or_stop_at_that_step():
    """Through gymnasium, dt=1e6 and yaw_rate_scale=1e-300 returned NaN and inf observations and
    rewards (issue 57). A yaw_rate_scale whose bound 2 pi / yaw_rate_scale is beyond float32 is
    refused by name; a dt too long for the car's explicit Euler sub-steps raises at the first
    step whose state leaves float32, naming dt, before anything non-finite is returned."""
    with pytest.raises(ValueError, match=r"^yaw_rate_scale=1e-300: expected at least 1.8"):
        gymnasium.make("lffds/CountryRoad-v0", yaw_rate_scale=1e-300)
    assert np.isfinite(CountryRoadEnv(yaw_rate_scale=1e-37).observation_space["state"].high).all()
    env = gymnasium.make("lffds/CountryRoad-v0", dt=1e6)
    env.reset(seed=0)
    with pytest.raises(FloatingPointError, match=r"^CountryRoadEnv: .* dt=1000000.0 s"):
        env.step(np.zeros(3, np.float32))


def test_road_registration_and_the_car():
    env = gymnasium.make("lffds/CountryRoad-v0")
    env.reset(seed=0)
    env.step([0.3, 1.0, -1.0])
    car = env.unwrapped.car
    assert isinstance(car, countryroad.SimpleModel)
    for name in ("x", "y", "yaw", "steer", "speed", "yaw_rate", "vx_world", "vy_world", "seen_vx",
                 "seen_vy"):
        assert isinstance(getattr(car, name), float), name
    assert car.speed == pytest.approx(_road_body_velocity(car)[0]) and car.speed > 0
    doc = CountryRoadEnv.__doc__
    sections = ["Description", "Action Space", "Observation Space", "Rewards", "Starting State",
                "Episode End", "Arguments"]
    assert [line.strip()[3:] for line in doc.splitlines()
            if line.strip().startswith("## ")] == sections


def test_road_render_rgb_array_and_human():
    env = CountryRoadEnv(render_mode="rgb_array")
    env.reset(seed=3)
    for _ in range(5):
        env.step([0.0, 1.0, -1.0])
    frame = env.render()
    assert frame.shape == (600, 600, 3) and frame.dtype == np.uint8
    colours = {tuple(c) for c in frame.reshape(-1, 3)[::5]}
    # road, grass, both cone types
    assert {(95, 95, 100), (70, 125, 60), (40, 90, 255), (255, 210, 0)} <= colours
    # the car, in the middle
    assert (200, 30, 30) in {tuple(c) for c in frame[295:305, 295:305].reshape(-1, 3)}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert CountryRoadEnv().render() is None
    assert "render_mode" in str(caught[0].message)
    # "human": at the reset and every step the window (SDL's dummy driver here) shows the frame
    # "rgb_array" renders of that state; close() shuts it
    import pygame
    human, shown = CountryRoadEnv(render_mode="human"), CountryRoadEnv(render_mode="rgb_array")
    human.reset(seed=0)
    shown.reset(seed=0)
    window = pygame.display.get_surface()
    assert window.get_size() == (600, 600)
    assert pygame.display.get_caption()[0] == "lffds Country Road"
    pixels = lambda: np.transpose(pygame.surfarray.array3d(window), (1, 0, 2))
    seen, frames = [pixels()], [shown.render()]
    for _ in range(3):
        human.step([0.3, 1.0, -1.0])
        shown.step([0.3, 1.0, -1.0])
        seen.append(pixels())
        frames.append(shown.render())
    assert [np.array_equal(a, b) for a, b in zip(seen, frames)] == [True] * 4
    assert not np.array_equal(frames[0], frames[-1])  # the text (speed) changed at least
    assert human.render() is None
    human.close()
    assert not pygame.display.get_init()


def test_road_keyboard_play_loop(monkeypatch, capsys):
    """play() steps the env, rendered to a window, with the keys held: left and right steer +1 and
    -1, up presses the throttle, down the brake (a pedal released: -1). An episode's end prints
    its return, progress and cones hit and starts another; Esc quits, as does max_steps, and the
    window closes."""
    import pygame
    held = [{pygame.K_UP}, {pygame.K_LEFT, pygame.K_DOWN}, {pygame.K_RIGHT, pygame.K_UP,
                                                           pygame.K_DOWN}]
    passes = []  # the events play() took in each pass of its loop

    def events():
        passes.append([pygame.event.Event(pygame.KEYDOWN, key=pygame.K_ESCAPE)]
                      if len(passes) == len(held) and escape else [])
        return passes[-1]

    class Keys:  # pygame.key.get_pressed()'s, indexed by key
        def __getitem__(self, key):
            return int(key in held[len(passes) - 1])

    steps, resets = [], []
    real_step, real_reset = CountryRoadEnv.step, CountryRoadEnv.reset

    def step(self, action):  # the second step ends the episode
        observation, reward, terminated, truncated, info = real_step(self, action)
        steps.append((list(action), reward, info))
        return observation, reward, terminated, len(steps) == 2, info

    def reset(self, **kwargs):
        resets.append(self.render_mode)
        return real_reset(self, **kwargs)

    monkeypatch.setattr(pygame.event, "get", events)
    monkeypatch.setattr(pygame.key, "get_pressed", Keys)
    monkeypatch.setattr(CountryRoadEnv, "step", step)
    monkeypatch.setattr(CountryRoadEnv, "reset", reset)
    escape = True
    countryroad.play(max_steps=10)
    assert [action for action, _, _ in steps] == [[0, 1, -1], [1, -1, 1], [-1, 1, 1]]
    assert len(passes) == 4 and resets == ["human", "human"]  # the start, the episode's end
    (_, first, _), (_, second, info), _ = steps
    assert capsys.readouterr().out == (f"return {first + second:.2f}, {info['progress']:.0f} m, "
                                       f"{info['cones_hit']} cones hit\n")
    assert not pygame.display.get_init()
    passes.clear()
    escape = False
    countryroad.play(max_steps=2)
    assert len(passes) == 2 and len(steps) == 5 and not pygame.display.get_init()


@pytest.mark.slow
def test_road_command_line_bench_and_tracks(monkeypatch, capsys):
    """bench() counts the steps the env took and the episodes that ended, times them apart from
    its 50 make_track calls, and the command line prints its figures and their rate."""
    ends = []  # per env step: whether it ended an episode
    real_step = CountryRoadEnv.step

    def step(self, action):
        result = real_step(self, action)
        ends.append(any(result[2:4]))
        return result

    monkeypatch.setattr(CountryRoadEnv, "step", step)
    start = time.perf_counter()
    steps, episodes, wall, track_ms = countryroad.bench(seconds=0.2)
    elapsed = time.perf_counter() - start  # s
    assert (steps, episodes) == (len(ends), sum(ends)) and episodes > 0
    # the steps' time and the tracks' (the mean ms of 50) lie within the call, one after the other
    assert 0.2 <= wall and 0 < wall + 50 * track_ms / 1000 <= elapsed
    monkeypatch.setattr(countryroad, "bench", lambda seconds, seed: (12_345, 6, 2.5, 3.14))
    countryroad.main(["--bench", "--seconds", "0.2"])
    assert capsys.readouterr().out == ("12345 steps, 6 episodes in 2.50 s; make_track 3.1 ms\n"
                                       "bench: steps_per_s=4938\n")
    result = subprocess.run([sys.executable, countryroad.__file__, "--bench", "--seconds", "0.2"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    figures, rate = result.stdout.strip().splitlines()[-2:]
    steps, wall = re.fullmatch(r"(\d+) steps, \d+ episodes in ([\d.]+) s; make_track [\d.]+ ms",
                               figures).groups()
    # the rate of the unrounded wall time, within the 0.005 s to which it is printed
    assert abs(int(re.fullmatch(r"bench: steps_per_s=(\d+)", rate)[1]) - int(steps) / float(wall)
               ) <= int(steps) / float(wall) ** 2 * 0.005 + 0.5
    with tempfile.TemporaryDirectory() as folder:
        out = os.path.join(folder, "tracks.png")
        with contextlib.redirect_stdout(io.StringIO()):
            countryroad.main(["--tracks", "4", "--out", out])
        with open(out, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
