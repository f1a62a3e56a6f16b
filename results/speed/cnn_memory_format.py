"""The CNN's update in three memory formats, in one process, alternating blocks of 3 updates
(process time, medians): the grid as lffds builds it (channels last), the same grid made NCHW,
and the model's weights made channels_last too. Stop other work first.

    python results/speed/cnn_memory_format.py parking 8
"""
import statistics as st
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import lffds  # noqa: E402

torch.set_num_threads(1)
env_name = sys.argv[1]
cfg = lffds.Config(env=env_name, extractor="cnn").resolved()
env = lffds.make_env(env_name)
A = env.action_space.shape[0]
buf = lffds.ReplayBuffer(5000, env.observation_space, A, seed=0)
rng = np.random.default_rng(0)
obs, _ = env.reset(seed=0)
for _ in range(2000):
    a = rng.uniform(-1, 1, A).astype(np.float32)
    nobs, r, te, tr, _ = env.step(a)
    buf.add(obs, a, r, te, nobs, te or tr)
    obs = env.reset()[0] if te or tr else nobs
orig_grid = lffds.CNNExtractor.grid


def grid_nchw(self, objects):
    return orig_grid(self, objects).contiguous()


variants = {}
for name in ("now", "nchw", "cl_weights"):
    torch.manual_seed(0)
    ag = lffds.make_sac(cfg, env.observation_space, A)
    if name == "cl_weights":
        ag = ag.to(memory_format=torch.channels_last)
    variants[name] = ag


def run(name, n):
    lffds.CNNExtractor.grid = grid_nchw if name == "nchw" else orig_grid
    ag = variants[name]
    t = time.process_time()
    for _ in range(n):
        ag.update(buf.sample(cfg.batch_size, "cpu"))
    return (time.process_time() - t) / n


for name in variants:  # warm-up
    run(name, 2)
times = {k: [] for k in variants}
for block in range(int(sys.argv[2])):
    for name in variants:
        times[name].append(run(name, 3))
for k, v in times.items():
    print(env_name, k, f"{1e3 * st.median(v):.1f} ms/update",
          f"x{st.median(times['now']) / st.median(v):.3f} against now")
