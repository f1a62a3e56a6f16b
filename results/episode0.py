"""One evaluation episode of a run's agent, replayed as its evaluation ran it, with the car's state
along the way: the look at an agent that the results READMEs describe ("its evaluation episode 0:
...").

    python results/episode0.py results/highway-100k/highway-flat-s2/agent.pt
    python results/episode0.py AGENT [--episode I] [--every N] [--wave]

It runs lffds.evaluate itself, its envs wrapped to record each step: by default on one env, which
replays the evaluation's episode from the commit on whose batch keeps its EVAL_WAVE rows (4ba6b9d:
lffds.evaluate's docstring); with --wave on the evaluation's whole first wave of envs, as training
evaluated, which replays it at every commit (Parking's LFF-DS and DS runs, at 8033e5c, need it; on
Highway it takes minutes). It prints every N-th step (default 5) and the last: the time, the car's
pose and speed, the action, the return so far and the task's own info (Parking: the pose error and
r_pose of eq. (9); Country Road: progress and cones hit; Highway: lane, collision, off the road).
Then how the episode ended and, on Highway, the vehicles within 15 m of the ego at the end. Episode
I is the evaluations' episode I (seed eval_seed + I). Where the agent's folder holds an evals.csv
row of the agent's step, the replayed return is checked against that row's return of episode I.

It imports the lffds.py of the working directory: run it in a checkout of the run's commit (its
config.json's "commit"; the campaign's worktree ~/lffds-campaign/code-COMMIT), so that the code is
the one that trained and evaluated it; on another commit the printed check says whether the return
still matches.
"""
import argparse
import csv
import math
import os
import sys

import gymnasium
import numpy as np

sys.path.insert(0, os.getcwd())  # the working directory's lffds, not this file's checkout's
import lffds  # noqa: E402


class Recorder(gymnasium.Wrapper):
    """Keeps each step's action, reward and info; changes nothing of the env."""

    def reset(self, **kwargs):
        self.steps = []
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps.append((np.array(action, dtype=float), float(reward), dict(info),
                           self.state(), terminated, truncated))
        return obs, reward, terminated, truncated, info

    def state(self):
        """The car's state after the step, as words."""
        env = self.env.unwrapped
        if hasattr(env, "car"):  # parking, countryroad: interfaces' x, y, yaw, steer, speed
            car = env.car
            return (f"x {car.x:+7.2f} y {car.y:+7.2f} m  yaw {math.degrees(car.yaw):+7.1f} deg  "
                    f"steer {math.degrees(car.steer):+5.1f} deg  v {car.speed:+5.2f} m/s")
        ego = env.vehicle  # highway: highway-env's ego vehicle
        return (f"x {ego.position[0]:7.1f} y {ego.position[1]:+6.2f} m  lane {ego.lane_index[2]}  "
                f"heading {math.degrees(ego.heading):+5.1f} deg  v {ego.speed:5.2f} m/s")


def task_info(info):
    """The task's own info keys of a step, as words (interfaces: step() info keys)."""
    words = []
    if "pose_error" in info:
        words.append("dx {:+.2f} m dy {:+.2f} m dyaw {:+.1f} deg".format(*info["pose_error"])
                     + f" r_pose {info['r_pose']:.3f}")
    if "progress" in info:
        words.append(f"progress {info['progress']:.1f} m cones {info['cones_hit']}")
    if "crashed" in info:
        words += [k for k in ("crashed", "offroad", "close") if info[k]]
    return "  ".join(words)


def logged_return(path, step, episode):
    """The return of evaluation episode `episode` in the evals.csv beside `path` at `step`, or
    None where there is no such file or row."""
    evals = os.path.join(os.path.dirname(os.path.abspath(path)), "evals.csv")
    if not os.path.exists(evals):
        return None
    with open(evals, newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            returns = row.get("returns", "").split()
            if row.get("step") == str(step) and episode < len(returns):
                return float(returns[episode])
    return None


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("agent", help="an agent, checkpoint or actor file of lffds")
    parser.add_argument("--episode", type=int, default=0,
                        help="which evaluation episode (seed eval_seed + EPISODE) (default: 0)")
    parser.add_argument("--every", type=int, default=5,
                        help="print every EVERY-th step and the last (default: 5)")
    parser.add_argument("--wave", action="store_true",
                        help="run the evaluation's whole first wave of envs, as training did")
    args = parser.parse_args(argv)
    if args.episode < 0 or args.every < 1:
        parser.error(f"--episode {args.episode} --every {args.every}: expected an episode >= 0 "
                     "and a step interval >= 1")
    try:  # load_file and load_agent as every campaign commit has them (each verifies the file)
        step = lffds.load_file(args.agent)["step"]
        agent, cfg, env = lffds.load_agent(args.agent)
    except (ValueError, TypeError, OSError) as e:  # not a file of lffds, or not this commit's
        parser.exit(2, f"{parser.prog}: error: {e}\n")
    device = lffds.pick_device(cfg)  # and its thread count, as the run's evaluations had it
    agent.to(device)
    if args.wave:  # training's envs: as many as its largest evaluation's, EVAL_WAVE at most
        n = min(lffds.EVAL_WAVE, max(cfg.eval_episodes, cfg.final_eval_episodes))
        if args.episode >= n:
            parser.exit(2, f"{parser.prog}: error: --episode {args.episode} with --wave: expected "
                           f"one of the first wave's {n} episodes (0-{n - 1})\n")
        envs = [Recorder(env)] + [Recorder(lffds.make_env(cfg.env, **lffds.env_overrides(cfg)))
                                  for _ in range(n - 1)]
        lffds.evaluate(agent, envs, n, cfg.eval_seed, device)
        recorder = envs[args.episode]  # reset with seed eval_seed + episode
    else:
        recorder = Recorder(env)
        lffds.evaluate(agent, [recorder], 1, cfg.eval_seed + args.episode, device)
    base = recorder.unwrapped  # the env of the episode
    dt = getattr(base, "dt", None) or 1 / base.config["policy_frequency"]  # s a step
    print(f"{args.agent}: {cfg.env}/{cfg.extractor} seed {cfg.seed} at step {step:,}, "
          f"evaluation episode {args.episode} (env seed {cfg.eval_seed + args.episode})")
    total, last = 0.0, len(recorder.steps)
    for t, (action, reward, info, words, terminated, truncated) in enumerate(recorder.steps, 1):
        total += reward
        if t % args.every == 0 or t == last:
            print(f"t {t * dt:5.1f} s  {words}  action {np.array2string(action, precision=2)}  "
                  f"R {total:8.3f}  {task_info(info)}".rstrip())
    _, _, info, _, _, truncated = recorder.steps[-1]
    if info["failure"] and info.get("crashed"):
        end = "failure: collision"
    elif info["failure"] and info.get("offroad"):
        end = "failure: off the road"
    elif info["failure"]:
        end = "failure"
    else:
        end = "time limit" if truncated else "terminated"
    print(f"return {total:.4f} over {last} steps ({last * dt:.1f} s), ended by {end}")
    logged = logged_return(args.agent, step, args.episode)
    if logged is not None:  # evals.csv keeps 6 significant digits
        same = math.isclose(logged, total, rel_tol=1e-5, abs_tol=1e-5)
        print(f"evals.csv at step {step:,}: {logged:.6g}, "
              + ("the same" if same else f"NOT the same: {total - logged:+.6g}"
                 + ("" if args.wave else " (its commit may need --wave)")))
    if hasattr(base, "vehicle"):
        ego = base.vehicle
        for other in base.sim.unwrapped.road.vehicles:
            d = other.position - ego.position
            if other is not ego and abs(d[0]) < 15:
                print(f"vehicle at dx {d[0]:+5.1f} dy {d[1]:+5.2f} m, lane {other.lane_index[2]}, "
                      f"{other.speed:.1f} m/s" + (", crashed" if other.crashed else ""))
    return total


if __name__ == "__main__":
    main()
