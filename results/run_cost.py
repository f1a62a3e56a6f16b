"""What a campaign run cost on its core, split into training and evaluation, read from its run
folder's log.txt (which stays in $HOME/lffds-campaign; results/ keeps a copy).

    python results/run_cost.py ~/lffds-campaign/highway-lffds-s0 [more run folders]

A run at a commit from 8ef47fd on logs each evaluation's seconds ("evaluation at step N: n
episodes in S s"); those are taken as they are, and its rate lines' R is not needed (from the
commit after 14cacb4 on, R is the rate since the line before). Older runs print only their rate
lines, one a minute: "step A/N | R steps/s" with R = (A - S) / (seconds since the segment started
at step S). So the time at a line is (A - S) / R; a gap that holds an evaluation (the loop
evaluates at the top of step E, after the line of step E) lasts its training steps at the rate of
the gaps beside it, plus the evaluation. R's rounding to 0.1 bounds each such figure, and the
script prints the bound. The last evaluation is followed by no line: its seconds are the time from
log.txt's last write (the last rate line) to evals.csv's (its row), less the training steps
between them, so they hold only in the run's own folder (config.json's "out") while its files are
untouched since the run ended; in a copy (results/ keeps one) that evaluation is left untimed.
"""
import csv
import json
import os
import re
import statistics
import sys

LINE = re.compile(r"^step ([\d,]+)/([\d,]+) \| (?:([\d.]+) steps/s|starting)")
START = re.compile(r"^training \S+ on \S+ for [\d,]+ steps on \S+?"
                   r"(?:, resumed at step ([\d,]+))?;")
LOGGED = re.compile(r"^evaluation at step ([\d,]+): [\d,]+ episodes? in ([\d.]+) s")


def number(text):
    return int(text.replace(",", ""))


def segments(log):
    """The log's runs of the process, each a list of (step, rate or None) from its start."""
    out = []
    for line in log:
        if m := START.match(line):
            out.append([(number(m[1] or "0"), None)])
        elif (m := LINE.match(line)) and out and m[3]:
            out[-1].append((number(m[1]), float(m[3])))
    return out


def cost(folder):
    """{"train_rate": steps/s, "evals": {step: (seconds, +- bound)}, "steps": N} of one run."""
    cfg = json.load(open(os.path.join(folder, "config.json")))
    every, total = cfg["eval_every"], cfg["steps"]
    log = open(os.path.join(folder, "log.txt"), encoding="utf-8").read().splitlines()
    evals = {number(m[1]): (float(m[2]), 0.0) for m in map(LOGGED.match, log) if m}
    steps_trained = seconds_trained = 0.0
    for seg in segments(log):
        s0 = seg[0][0]

        def seconds(step, rate):
            """(least, most) seconds since s0 at a line, rate rounded to 0.1 as printed."""
            if rate is None:
                return 0.0, 0.0
            return (step - s0) / (rate + 0.05), (step - s0) / (rate - 0.05)

        # each gap between lines: (evaluation step or None, steps, seconds, +- bound)
        gaps = []
        for (a, ra), (b, rb) in zip(seg, seg[1:]):
            due = [e for e in range(a - a % every, b, every) if a <= e < b and e > 0]
            (a_lo, a_hi), (b_lo, b_hi) = seconds(a, ra), seconds(b, rb)
            if due:
                gaps.append((due[-1], b - a, (b_lo + b_hi - a_lo - a_hi) / 2,
                             (b_hi - a_lo - (b_lo - a_hi)) / 2))
            else:
                gaps.append((None, b - a, 60.0, 0.0))  # lines a minute apart
        for i, (step, steps, t, bound) in enumerate(gaps):
            if step is None:
                steps_trained, seconds_trained = steps_trained + steps, seconds_trained + t
                continue
            # the training rate of the minutes beside it
            near = [g[1] / g[2] for g in gaps[max(i - 2, 0):i + 3] if g[0] is None]
            train = steps / statistics.mean(near) if near else 0.0
            steps_trained, seconds_trained = steps_trained + steps, seconds_trained + train
            if step not in evals or evals[step][1]:  # the latest of an evaluation made twice
                evals[step] = (t - train, bound)
        # the last segment's (the one the run ended in): its last line and last minutes' rates
        last, last_rates = seg[-1][0], [g[1] / g[2] for g in gaps[-3:] if g[0] is None]
    rate = steps_trained / seconds_trained
    finished = total not in evals and os.path.exists(os.path.join(folder, "agent.pt"))
    own = os.path.realpath(cfg["out"]) == os.path.realpath(folder)  # else its file times are not
    if finished and own:
        end = os.path.getmtime(os.path.join(folder, "evals.csv"))
        seconds = end - os.path.getmtime(os.path.join(folder, "log.txt"))
        # the steps after the last line, at the rates of its last minutes (their spread the bound)
        left = [(total - last) / r for r in last_rates or [rate]]
        evals[total] = (seconds - statistics.mean(left), (max(left) - min(left)) / 2)
    with open(os.path.join(folder, "evals.csv"), newline="") as f:
        kept = {int(row["step"]) for row in csv.DictReader(f)}
    return {"train_rate": rate, "steps": total, "untimed": finished and not own,
            "evals": {s: v for s, v in sorted(evals.items()) if s in kept and v}}


def main(folders):
    for folder in folders:
        c = cost(folder)
        train_h = c["steps"] / c["train_rate"] / 3600
        eval_h = sum(s for s, _ in c["evals"].values()) / 3600
        bound_h = sum(b for _, b in c["evals"].values()) / 3600
        print(f"{os.path.basename(os.path.normpath(folder))}: training {c['train_rate']:.1f} "
              f"steps/s, {train_h:.2f} h per {c['steps']:,} steps; evaluations "
              f"{eval_h:.2f} h +- {bound_h:.2f} ({len(c['evals'])} of them); together "
              f"{train_h + eval_h:.2f} h")
        for step, (seconds, bound) in c["evals"].items():
            print(f"  evaluation at {step:,}: {seconds / 60:.1f} min +- {bound / 60:.1f}")
        if c["untimed"]:
            print(f"  evaluation at {c['steps']:,}: not timed (not in the totals): log.txt has no "
                  "line for it and this folder is a copy, not config.json's out, so its file "
                  "times are not the run's")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
