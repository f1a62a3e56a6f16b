"""How fast each part of an agent moves under SAC's updates, measured inside training from a run's
checkpoints (issue 53, part 1: why Parking SIREN+DS seed 0 diverged between 30k and 40k steps).

    python results/siren_updates.py CHECKPOINT.pt [more] [--updates 300] [--layers]
    python results/siren_updates.py --median-q CHECKPOINT.pt [more] [--append RUN/median_q.csv]
    python results/siren_updates.py --verdict results/parking-50k

Each checkpoint must hold its replay buffer (a run with --save-buffer). From it the agent, its
optimisers, its buffer and its RNG go on exactly as the run would have gone on, but with no new
environment steps: `--updates` more SAC updates (lffds.SAC.update), each on a batch sampled from
the checkpoint's buffer as training samples it. Before the first update and after each one, the
script evaluates the agent on one fixed probe batch of `--probe` transitions of that buffer
(drawn with `--seed`, the same for every update) and records

- Q: min_j Q_j(s, a) of the critic at the probe's stored (s, a);
- the critic's and the actor's summed phi (eq. (3)'s sum over the present objects of phi(x_i),
  before rho) and their rho outputs;
- the actor's deterministic action tanh(mean);
- each weight matrix of the actor and critic.

Per update, the relative change of a tensor f is ||f_t - f_(t-1)|| / ||f_(t-1)|| (Frobenius);
the table gives its median over the updates, and the change over all of them, ||f_N - f_0|| /
||f_0||. With --layers, a table per checkpoint of every weight matrix's median relative change per
update, fastest first.

--median-q prints, per checkpoint, the median and maximum over its buffer's observations of
min_j Q_j(s, a) at a ~ pi(. | s) (4,096 of them drawn with --seed, all when fewer), and the entropy
temperature alpha: issue 53's collapse criterion is a median above 100 (healthy runs: about 0.5).
With --append, each checkpoint's row also goes to that CSV (step,median_q,max_q,alpha), the file
`campaign.sh collect` copies beside the run's evals.csv; `campaign.sh watch`, which `start` runs
beside each SIREN+DS run, calls it so on the first checkpoint past each 10k as it is written. (A
run trained on a GPU by results/device.py saves no buffer, so it has no such rows: its
evaluations alone judge it.)

--verdict applies issue 53's rule to the runs in the folders given (each run's evals.csv and, where
measured, its median_q.csv): a run has collapsed when an evaluation after 20k steps fails in more
than 90 % of its episodes or its critic's median Q exceeds 100 at a checkpoint. A reading of SIREN
(its siren_omega) holds when it has runs and none of them collapsed at any step; the default is
the reading that holds, omega_0 30 (SIREN's own) when both do, and none when neither does (then
part 1's measurement chooses, and both readings' runs are reported). It prints each run's
evaluations, its median Q at each checkpoint and its verdict, then the decision.

Run from the repository root; the checkpoint's own settings build its agent with this checkout's
lffds.py (a run of an earlier commit loads if its modules are the same).
"""
import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import lffds  # noqa: E402  (the checkout's, beside this folder)


def restore(path):
    """(cfg, agent, buffer, step) of a checkpoint with its buffer, its RNG state as the run's."""
    state = lffds.load_file(path, ("lffds-checkpoint",))
    if "data" not in state["buffer"]:
        raise SystemExit(f"{path}: its replay buffer was not saved (a run without --save-buffer)")
    if not state["step"]:
        raise SystemExit(f"{path}: the checkpoint of step 0, whose buffer is empty")
    cfg = lffds.config_from_dict(state["config"], path).resolved()
    env = lffds.make_env(cfg.env)
    agent = lffds.make_sac(cfg, env.observation_space, state["action_dim"])
    lffds.load_weights(agent, state["model"], path)
    for name, opt in agent.optimizers().items():
        opt.load_state_dict(state["optimizers"][name])
    buffer = lffds.ReplayBuffer(cfg.buffer_size, env.observation_space, state["action_dim"])
    buffer.load_state_dict(state["buffer"])
    torch.set_rng_state(state["rng"]["torch"])
    env.close()
    return cfg, agent, buffer, state["step"]


def fixed_transitions(buffer, n, seed):
    """n of the buffer's stored transitions (all when fewer), drawn without replacement with
    `seed`: the same for every update and every run of the script."""
    valid = np.flatnonzero(buffer.valid[:buffer.filled])
    return np.random.default_rng(seed).choice(valid, min(n, valid.size), replace=False)


def summed_phi(extractor, objects):
    """(B, D): eq. (3)'s sum over each sample's present objects of phi(x_i), as DeepSets.forward
    computes it before rho."""
    sample, slot = objects[..., 0].nonzero(as_tuple=True)
    phi_x = extractor.phi(objects[sample, slot, 1:])
    return phi_x.new_zeros(len(objects), phi_x.shape[1]).index_add_(0, sample, phi_x)


@torch.no_grad()
def probe(agent, obs, action):
    """The tracked outputs on the probe batch (name -> tensor)."""
    out = {"Q": agent.critic(obs, action).amin(0)}
    for name, net in (("critic", agent.critic), ("actor", agent.actor)):
        pooled = summed_phi(net.extractor, obs["objects"])
        out[f"{name} summed phi"] = pooled
        out[f"{name} rho"] = net.extractor.rho(pooled)
    out["actor action"] = agent.actor(obs, deterministic=True)[0]
    return out


def weights(agent):
    """Every weight matrix of the actor and the critic (name -> a copy)."""
    return {f"{net} {name}": p.detach().clone()
            for net in ("actor", "critic") for name, p in getattr(agent, net).named_parameters()
            if p.dim() > 1}


def relative(new, old):
    return float((new - old).norm() / old.norm().clamp_min(1e-12))


def measure(path, updates, n_probe, seed):
    cfg, agent, buffer, step = restore(path)
    idx = fixed_transitions(buffer, n_probe, seed)
    obs, action, *_ = buffer.get(idx)
    obs, action = lffds.to_torch(obs, "cpu"), lffds.to_torch(action, "cpu")
    first = last = probe(agent, obs, action)
    w_first = w_last = weights(agent)
    per_update = {k: [] for k in (*first, *w_first)}
    alpha = []
    for _ in range(updates):
        losses = agent.update(buffer.sample(cfg.batch_size, "cpu"))
        alpha.append(float(losses["alpha"]))
        now, w_now = probe(agent, obs, action), weights(agent)
        for k in now:
            per_update[k].append(relative(now[k], last[k]))
        for k in w_now:
            per_update[k].append(relative(w_now[k], w_last[k]))
        last, w_last = now, w_now
    total = {k: relative(last[k], first[k]) for k in last}
    total.update({k: relative(w_last[k], w_first[k]) for k in w_last})
    return {"path": path, "cfg": cfg, "step": step, "first": first, "last": last,
            "median": {k: float(np.median(v)) for k, v in per_update.items()}, "total": total,
            "alpha": (alpha[0], alpha[-1])}


@torch.no_grad()
def median_q(path, n, seed):
    cfg, agent, buffer, step = restore(path)
    idx = fixed_transitions(buffer, n, seed)
    q = []
    for chunk in np.array_split(idx, max(1, len(idx) // 512)):
        obs = lffds.to_torch(buffer.get(chunk)[0], "cpu")
        q.append(agent.critic(obs, agent.actor(obs)[0]).amin(0))
    q = torch.cat(q)
    return step, cfg, float(q.median()), float(q.max()), float(agent.log_alpha.exp())


# issue 53's rule: collapsed when an evaluation after COLLAPSE_AFTER steps fails in more than
# COLLAPSE_FAILURE of its episodes, or the critic's median Q exceeds COLLAPSE_Q at a checkpoint
COLLAPSE_AFTER, COLLAPSE_FAILURE, COLLAPSE_Q = 20_000, 0.9, 100.0
SIRENS_OWN = 30.0  # omega_0 of every sine layer in SIREN's reference (vsitzmann/siren, modules.py)
MEDIAN_Q_HEADER = ("step", "median_q", "max_q", "alpha")


def append_row(path, row):
    """row (MEDIAN_Q_HEADER's values) at the end of the CSV `path`, its header first if new;
    nothing if the file has a row of its step (the measure is seeded: the same checkpoint measured
    again gives the same row)."""
    new = not os.path.exists(path) or os.path.getsize(path) == 0
    if not new and any(r["step"] == str(row[0])
                       for r in lffds.csv_records(path, MEDIAN_Q_HEADER)):
        return
    with open(path, "a", newline="", encoding="utf-8") as f:
        if new:
            f.write(",".join(MEDIAN_Q_HEADER) + "\n")
        f.write(",".join(map(str, row)) + "\n")


def run_verdict(run):
    """{name, omega, seed, evals: [(step, return, failure)], q: [(step, median, max)], collapsed:
    (step, why) or None, done: bool} of one SIREN+DS run of lffds.load_runs (which read its
    evals.csv), with this script's median_q.csv beside it."""
    folder = run["path"]
    if run["extractor"] != "siren":
        raise SystemExit(f"{folder}: extractor={run['extractor']!r}: expected a SIREN+DS run")
    ev = run["evals"]
    evals = list(zip(ev["step"].tolist(), ev["return_mean"].tolist(), ev["failure_rate"].tolist()))
    q_path = folder / "median_q.csv"
    q = sorted((lffds.csv_step(q_path, r["step"]), float(r["median_q"]), float(r["max_q"]))
               for r in lffds.csv_records(q_path, MEDIAN_Q_HEADER)) if q_path.exists() else []
    events = ([(step, f"{100 * failure:.0f} % of its evaluation episodes failed")
               for step, _, failure in evals if step > COLLAPSE_AFTER and failure > COLLAPSE_FAILURE]
              + [(step, f"median Q {med:.4g}") for step, med, _ in q if med > COLLAPSE_Q])
    # load_runs reads a run written before siren_omega as SIREN's own 30 in every sine layer
    return {"name": folder.name, "omega": run["config"]["siren_omega"], "seed": run["seed"],
            "evals": evals, "q": q, "collapsed": min(events) if events else None,
            "done": bool(evals) and evals[-1][0] >= run["steps"]}


def verdicts(folders, seeds=(1, 2)):
    """(Markdown lines, the chosen siren_omega or None) of the SIREN+DS runs in `folders`; a
    reading is decided once it has a collapsed run or a finished run of each of `seeds`."""
    runs = sorted(map(run_verdict, lffds.load_runs(folders)),
                  key=lambda r: (-r["omega"], r["name"]))  # today's reading first
    lines = ["| run | siren_omega | evaluations (step: return; failure rate) | median Q at its "
             "checkpoints (step: median, max) | verdict |", "|---|---|---|---|---|"]
    for r in runs:
        ev = ", ".join(f"{s // 1000}k: {ret:.2f}; {f:.2f}" for s, ret, f in r["evals"]) or "none"
        q = ", ".join(f"{s:,}: {m:.3g}, {t:.3g}" for s, m, t in r["q"]) or "not measured"
        if r["collapsed"]:
            verdict = f"collapsed at step {r['collapsed'][0]:,} ({r['collapsed'][1]})"
        elif r["done"]:
            verdict = "holds" + (" (median Q not measured)" if not r["q"] else "")
        else:
            verdict = "running, holds so far"
        lines.append(f"| {r['name']} | {r['omega']:g} | {ev} | {q} | {verdict} |")
    readings = {}
    for r in runs:
        readings.setdefault(r["omega"], []).append(r)
    state = {omega: ("collapses" if any(r["collapsed"] for r in rs)
                     else "holds" if set(seeds) <= {r["seed"] for r in rs if r["done"]}
                     else "undecided")
             for omega, rs in readings.items()}
    lines += ["", "Readings (seeds " + ", ".join(map(str, seeds)) + "): " + "; ".join(
        f"siren_omega {o:g}: {len(readings[o])} run{'s' * (len(readings[o]) > 1)}, {v}"
        for o, v in state.items()) + "."]
    holding = [o for o, v in state.items() if v == "holds"]
    if "undecided" in state.values():
        choice, text = None, ("No decision yet: a reading has neither a collapsed run nor a "
                              "finished run of each seed.")
    elif len(holding) == len(state) and SIRENS_OWN in holding:
        choice = SIRENS_OWN
        text = f"Every reading holds: the default is siren_omega {choice:g} (SIREN's own)."
    elif len(holding) == 1:
        choice = holding[0]
        text = f"Default: siren_omega {choice:g}, the reading whose runs do not collapse."
    elif not holding:
        choice, text = None, ("Neither reading holds: part 1's measurement chooses, and both "
                              "readings' runs go in Table V's row.")
    else:
        choice, text = None, "Several readings hold, none of them SIREN's own: no rule chooses."
    return lines + ["", text], choice


TRACKED = ("Q", "critic summed phi", "critic rho", "actor summed phi", "actor rho",
           "actor action")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", help="checkpoints; with --verdict, folders")
    parser.add_argument("--updates", type=int, default=300)
    parser.add_argument("--probe", type=int, default=256, help="transitions in the probe batch")
    parser.add_argument("--seed", type=int, default=0, help="of the probe batch")
    parser.add_argument("--layers", action="store_true", help="a table of every weight matrix")
    parser.add_argument("--median-q", action="store_true", help="the collapse criterion only")
    parser.add_argument("--append", metavar="CSV", help="with --median-q: also append its rows")
    parser.add_argument("--verdict", action="store_true",
                        help="issue 53's rule over the run folders given")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2],
                        help="with --verdict: the seeds each reading needs")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    for name in ("updates", "probe", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name}={getattr(args, name)}: expected a positive integer")
    if args.append and not args.median_q:
        parser.error("--append is --median-q's: expected --median-q with it")
    torch.set_num_threads(args.threads)
    if args.verdict:
        lines, _ = verdicts(args.checkpoints, args.seeds)
        print("\n".join(lines))
        return
    if args.median_q:
        print("| checkpoint | run | step | median Q | max Q | alpha |\n|---|---|---|---|---|---|")
        for path in args.checkpoints:
            step, cfg, med, top, alpha = median_q(path, 4096, args.seed)
            print(f"| {path} | {cfg.env} {cfg.extractor} s{cfg.seed} | {step:,} | {med:.4g} | "
                  f"{top:.4g} | {alpha:.3g} |")
            if args.append:
                append_row(args.append, (step, f"{med:.6g}", f"{top:.6g}", f"{alpha:.6g}"))
        return
    results = [measure(p, args.updates, args.probe, args.seed) for p in args.checkpoints]
    print(f"Median relative change per update, in % (over {args.updates} updates from the "
          f"checkpoint; in brackets: over all {args.updates}), on a probe batch of "
          f"{args.probe} transitions of its buffer:\n")
    print("| run | step | median Q before -> after | alpha before -> after | "
          + " | ".join(TRACKED) + " | fastest weight |")
    print("|---" * (5 + len(TRACKED)) + "|")
    for r in results:
        cfg, med, tot = r["cfg"], r["median"], r["total"]
        layer = max((k for k in med if k not in TRACKED), key=med.get)
        cells = [f"{100 * med[k]:.3g} ({100 * tot[k]:.3g})" for k in TRACKED]
        print(f"| {cfg.extractor} s{cfg.seed} | {r['step']:,} | "
              f"{float(r['first']['Q'].median()):.3g} -> {float(r['last']['Q'].median()):.3g} | "
              f"{r['alpha'][0]:.3g} -> {r['alpha'][1]:.3g} | " + " | ".join(cells)
              + f" | {layer}: {100 * med[layer]:.3g} |")
    if args.layers:
        for r in results:
            med, tot = r["median"], r["total"]
            print(f"\n{r['path']} (step {r['step']:,}), every weight matrix, fastest first:\n")
            print("| weight | per update, median % | over all % |\n|---|---|---|")
            for k in sorted((k for k in med if k not in TRACKED), key=med.get, reverse=True):
                print(f"| {k} | {100 * med[k]:.3g} | {100 * tot[k]:.3g} |")


if __name__ == "__main__":
    main()
