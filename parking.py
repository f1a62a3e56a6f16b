"""Parking: the paper's reverse parallel-parking task (Sec. IV-C, eq. (8)-(9)) as a gymnasium env.

A car starts on a street past a parking bay marked by traffic cones and must reverse into it; the
agent sees the cones as a set of objects in its own frame. The defaults are the code behind the
paper's tables (CarEnv 1a3a083): `reset(seed=i)` is the original's evaluation episode i. numpy and
gymnasium only (pygame only to render). Importing this file registers ``lffds/Parking-v0``.

    python parking.py            # park it yourself with the arrow keys (Esc quits)
    python parking.py --bench    # random actions, prints "bench: steps_per_s=N" last
"""

import argparse
import math
import numbers
import time
import warnings

import gymnasium
import numpy as np

ENV_ID = "lffds/Parking-v0"

# Scene (world frame, m): x along the street, y across it, right-handed.
STREET_END = 25.0  # m, the street spans x in [-STREET_END, STREET_END]
FAR_KERB_Y, NEAR_KERB_Y = -2.5, 2.5  # m, the bay opens off the near kerb
BAY_LENGTH, BAY_DEPTH = 8.0, 2.0  # m, the back wall is at NEAR_KERB_Y + BAY_DEPTH
BAY_STARTS = (-15.0, -13.0, -11.0, -9.0, -7.0)  # m, the bay's start G is drawn from these
CONE_SPACING, CONE_RADIUS = 2.0, 0.3  # m
CAR_LENGTH, CAR_WIDTH = 3.81, 1.48  # m, collision box centred on the car's reference point
START_X = 8.0  # m, the car starts at x = START_X + U(0, 1)
START_YAW_SPAN = math.radians(20.0)  # rad, yaw = (U(0, 1) - 0.5) x START_YAW_SPAN
SPEED_SCALE = 10.0  # m/s, the original observes speed / SPEED_SCALE
MAX_STEPS = 100_000  # longest episode the env agrees to run
FLOAT32_MAX = float(np.finfo(np.float32).max)  # the observations' type, and the returns' in agents


def r_pose(x, y, yaw, u, v, kappa, x_max, y_max):
    """Pose reward of eq. (9) of the car pose (x, y, yaw) for the target pose (u, v, kappa); m,
    rad. 1 on the target, 0 far from it or facing 90 deg or more away from the target heading."""
    return (max(0.0, x_max - abs(x - u)) / x_max * max(0.0, y_max - abs(y - v)) / y_max
            * max(0.0, math.cos(yaw - kappa)))  # eq. (9), in the original's arithmetic


def circle_hits_box(px, py, radius, half_length, half_width):
    """Whether circles at (px, py) (box frame, m; scalars or arrays) of `radius` (m) overlap the
    box [-half_length, half_length] x [-half_width, half_width] (m): the box's nearest point is
    nearer."""
    ex, ey = np.maximum(np.abs(px) - half_length, 0.0), np.maximum(np.abs(py) - half_width, 0.0)
    return ex * ex + ey * ey < radius * radius


def build_cones(bay_start):
    """World positions (m), shape (56, 2), of the cones for a bay starting at x = bay_start, in the
    original's order: far kerb, near kerb before the bay, side wall, back wall, side wall, near
    kerb."""
    def row(x0, x1, y):
        return [(x0 + i * CONE_SPACING, y)
                for i in range(int(round((x1 - x0) / CONE_SPACING)) + 1)]

    g, side_y = bay_start, NEAR_KERB_Y + BAY_DEPTH / 2
    cones = (row(-STREET_END, STREET_END, FAR_KERB_Y) + row(-STREET_END, g, NEAR_KERB_Y)
             + [(g, side_y)]
             + row(g, g + BAY_LENGTH, NEAR_KERB_Y + BAY_DEPTH) + [(g + BAY_LENGTH, side_y)]
             + row(g + BAY_LENGTH, STREET_END, NEAR_KERB_Y))
    return np.array(cones, dtype=np.float64)


def episode_steps(max_time, dt):
    """Steps in a full episode. The original adds dt to a float clock and truncates once it
    reaches max_time: 15 s of 0.1 s steps take 151 steps (150 of them sum to
    14.99999999999996 s)."""
    clock, steps = 0.0, 0
    while clock < max_time:
        clock, steps = clock + dt, steps + 1
    return steps


class Car:
    """Kinematic bicycle with rate-limited steering and an engine/brake/drag longitudinal model.
    State (world frame): `x`, `y` (m) of the reference point at the wheelbase centre, `yaw` (rad,
    not wrapped), `steer` (rad, positive left), `speed` (m/s, signed along the heading); set them
    to place the car. `steer_avg` (rad): the last step's mean angle. ParkingEnv's keywords set it
    up."""

    ROLL_COEFF, N_WHEELS, GRAVITY = 0.013, 4, 9.81  # rolling resistance per wheel; m/s^2
    AIR_DENSITY, DRAG_AREA = 1.25, 3.0  # kg/m^3; m^2, drag coefficient x frontal area
    MIN_ENGINE_SPEED = 2.0  # m/s, the engine force P / |v| is capped at P / MIN_ENGINE_SPEED
    DEAD_ZONE = 0.05  # |accel command| below this gives no engine or brake force

    def __init__(self, *, wheelbase, steer_max, steer_rate, mass, power, brake_force, dt):
        self.wheelbase, self.steer_max, self.steer_rate = (
            wheelbase, steer_max, steer_rate)  # m, rad, rad/s
        self.mass, self.power, self.brake_force, self.dt = (
            mass, power, brake_force, dt)  # kg, W, N, s
        self.roll_force = self.N_WHEELS * self.ROLL_COEFF * mass * self.GRAVITY  # N
        self.drag_coeff = 0.5 * self.AIR_DENSITY * self.DRAG_AREA  # N / (m/s)^2
        self.x = self.y = self.yaw = self.steer = self.steer_avg = self.speed = 0.0

    def step(self, steer_cmd, accel_cmd):
        """Advance dt under commands in [-1, 1] (target angle / steer_max; full brake or reverse to
        full throttle), in the original's order: steering, speed, pose."""
        # The wheel turns toward its target at the rate limit and then holds, so the mean angle
        # over the step (the original's SteeringController.py:56-65) drives the pose update.
        dt, old = self.dt, self.steer
        max_change = self.steer_rate * dt
        new = min(max(steer_cmd * self.steer_max, old - max_change), old + max_change)
        tau = abs(new - old) / self.steer_rate / dt  # fraction of the step spent turning
        delta = (new + old) / 2 * tau + new * (1 - tau)  # rad

        v = self.speed
        a = 0.0 if abs(accel_cmd) < self.DEAD_ZONE else accel_cmd
        if a * v < 0.0:  # the command opposes the motion: brake
            force = a * self.brake_force
        else:  # engine, forward or reverse, constant power above MIN_ENGINE_SPEED
            force = a * self.power / max(abs(v), self.MIN_ENGINE_SPEED)
        # none at rest
        force -= (self.roll_force + self.drag_coeff * v * v) * ((v > 0.0) - (v < 0.0))
        v_new = v + force / self.mass * dt
        if v * v_new < 0.0:  # brakes and resistance stop the car, they never push it back
            v_new = 0.0

        v_mean = 0.5 * (v + v_new)  # m/s
        tan_delta = math.tan(delta)
        beta = math.atan(0.5 * tan_delta)  # rad, slip angle of the wheelbase centre
        heading = self.yaw + beta
        self.x += v_mean * math.cos(heading) * dt
        self.y += v_mean * math.sin(heading) * dt
        self.yaw += v_mean * math.cos(beta) * tan_delta / self.wheelbase * dt
        self.steer, self.steer_avg, self.speed = new, delta, v_new

    def top_speed(self):
        """Speed (m/s) at which full engine force P / v balances rolling resistance and drag."""
        roots = np.roots([self.drag_coeff, 0.0, self.roll_force, -self.power])  # one real root
        return float(roots[np.argmin(np.abs(roots.imag))].real)


class ParkingEnv(gymnasium.Env):
    """Reverse parallel parking between traffic cones (the paper's Parking, Section IV-C).

    ## Description
    A street along x in [-25, 25] m between kerbs of cones at y = -2.5 m and +2.5 m; behind the
    near kerb a bay, 8 m long and 2 m deep, from x = G, with side-wall cones at (G, 3.5) and
    (G + 8, 3.5) and a back wall at y = 4.5 m: 56 cones of radius 0.3 m, 2 m apart. The car starts
    past the bay and must reverse into it, to the target pose (u, v, kappa) = (G + 4 m, 2.5 m + car
    width / 2 = 3.24 m, 0 rad). The car (`env.unwrapped.car`, see `Car`): kinematic bicycle,
    wheelbase 2.4 m, 3.81 m x 1.48 m collision box centred on the reference point at the wheelbase
    centre, steering at 60 deg/s up to pi/6 (the pose update takes the mean angle of the step),
    20 kW engine, 12 kN brakes, 800 kg, top speed 18.745 m/s; 10 Hz, one physics step per action.
    The defaults are the code behind the paper's tables (CarEnv 1a3a083); one keyword each gives
    the paper's text instead: x_max=40.0, normalise_state=True, max_time=14.95 (150 steps).

    ## Action Space
    `Box(-1, 1, (2,), float32)`: (steer, accel). steer x steer_max is the target steering angle,
    positive left; accel: full brake or reverse (-1) to full throttle (+1), dead zone
    |accel| < 0.05. Values outside [-1, 1] are clipped; a wrong shape or a non-finite value raises
    ValueError.

    ## Observation Space
    `Dict(state=Box((2,)), objects=Box((n_objects, 5)))`, float32, end-of-step values.

    | key     | index  | meaning                                            | range         |
    |---------|--------|----------------------------------------------------|---------------|
    | state   | 0      | speed (m/s, signed) / 10 m/s                       | [-1.9, 1.9]   |
    | state   | 1      | steering angle, rad                                | [-pi/6, pi/6] |
    | objects | i, 0   | presence, exactly 1.0 or 0.0                       | {0, 1}        |
    | objects | i, 1   | cone x (m) in the ego frame / obs_range            | (-1, 1)       |
    | objects | i, 2   | cone y (m) in the ego frame / obs_range            | (-1, 1)       |
    | objects | i, 3-4 | is_left, is_right: 1 and 0 for every cone          | {1}, {0}      |

    normalise_state=True: state = (speed / top speed, steering angle / steer_max), in [-1, 1].
    The speed ranges are the defaults' car's; another car's bound is its ceil(top speed) / 10 m/s
    (1 normalised) where a step cannot carry it past its top speed, else top speed + dt x power /
    (2 m/s x mass), the most one step from below can add (the observation space says which).
    Ego frame: origin at the reference point, x forward, y left. Rows: the cones whose ego x and y
    both lie strictly inside (-obs_range, obs_range), in the cone array's order (far kerb, near
    kerb before the bay, side wall at G, back wall, side wall at G + 8, near kerb after), then zero
    rows. With more seen cones than rows, the nearest are kept (in array order), with one warning.

    ## Rewards
    eq. (8): r = -1[failure] + c r_pose, with eq. (9):
    r_pose = max(0, 1 - |x - u| / x_max) max(0, 1 - |y - v| / y_max) max(0, cos(yaw - kappa)).
    A failing step gives exactly -1. A full episode's return is below 151 x 0.05 = 7.55.

    ## Starting State
    G uniform over {-15, -13, -11, -9, -7} m, then in this order x = 8 + U(0, 1) m,
    yaw = U(-10, 10) deg, y = U(-0.5, 0.5) m; at rest, steering straight.

    ## Episode End
    Terminated (info["failure"] True, truncated False) when a cone overlaps the collision box at
    the end of a step (the cone is removed at once: it is missing from that step's observation) or
    the reference point leaves x in [-25 m, 25 m]. Truncated once the summed step time reaches
    max_time: 151 steps for 15 s, the last one rewarded. Stepping on after the end keeps
    simulating. info: `failure`, `pose_error` (dx m, dy m, dyaw deg in [-180, 180], in the target's
    frame), `r_pose`.

    ## Arguments
    `ParkingEnv(render_mode=None, **keywords)` or `gymnasium.make("lffds/Parking-v0", ...)`.
    An unknown keyword raises TypeError naming it, a bad value ValueError; `reset` takes no
    options. ValueError too for a car whose speed, at most top speed + dt x power / (2 m/s x
    mass), is beyond float32 once observed (power=1e300, mass=1e-300); a step whose pose is not
    finite (a wheelbase of 1e-320 m) raises FloatingPointError naming the keywords behind it.

    | keyword               | default         | meaning                                          |
    |-----------------------|-----------------|--------------------------------------------------|
    | render_mode           | None            | "rgb_array" (H x W x 3 uint8 top view), "human"  |
    | x_max, y_max          | 20.0 m, 5.0 m   | scales of eq. (9); the paper's text: x_max 40.0  |
    | c                     | 0.05            | weight of r_pose in eq. (8); c x steps < 3.4e38  |
    | max_time, dt          | 15.0 s, 0.1 s   | truncation time (14.95: the text's 150 steps);   |
    |                       |                 | control and physics step                         |
    | steer_rate, steer_max | 60 deg/s, pi/6  | steering rate (rad/s) and angle (rad) limits     |
    | wheelbase, mass       | 2.4 m, 800.0 kg | the car                                          |
    | power, brake_force    | 20e3 W, 12e3 N  | engine power, full brake force                   |
    | obs_range, n_objects  | 30.0 m, 100     | half side of the ego box where cones are seen;   |
    |                       |                 | rows of the objects observation                  |
    | normalise_state       | False           | True: the text's state, entries / their maximum  |
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    # render scale; m, world box shown
    PIXELS_PER_M, VIEW_X, VIEW_Y = 16.0, (-27.0, 27.0), (-5.0, 7.5)

    def __init__(self, render_mode=None, *, x_max=20.0, y_max=5.0, c=0.05, max_time=15.0, dt=0.1,
                 steer_rate=math.radians(60.0), steer_max=math.pi / 6, wheelbase=2.4, mass=800.0,
                 power=20e3, brake_force=12e3, obs_range=30.0, n_objects=100,
                 normalise_state=False):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}: expected None or one of "
                             f"{self.metadata['render_modes']}")
        for name, value in dict(x_max=x_max, y_max=y_max, max_time=max_time, dt=dt,
                                steer_rate=steer_rate, steer_max=steer_max, wheelbase=wheelbase,
                                mass=mass, power=power, brake_force=brake_force,
                                obs_range=obs_range, c=c).items():
            if not (isinstance(value, numbers.Real) and not isinstance(value, bool)
                    and math.isfinite(value) and (value > 0 or name == "c" and value == 0)):
                raise ValueError(f"{name}={value!r}: expected a finite number > 0"
                                 + " or 0" * (name == "c"))
        if (isinstance(n_objects, bool) or not isinstance(n_objects, numbers.Integral)
                or n_objects < 1):
            raise ValueError(f"n_objects={n_objects!r}: expected an integer >= 1")
        if not isinstance(normalise_state, bool):
            raise ValueError(f"normalise_state={normalise_state!r}: expected True or False")
        if steer_max >= math.pi / 2:
            raise ValueError(f"steer_max={steer_max!r}: expected below pi/2 rad")
        if max_time / dt > MAX_STEPS or episode_steps(max_time, dt) > MAX_STEPS:
            raise ValueError(f"dt={dt!r}: expected at most {MAX_STEPS} steps in "
                             f"max_time={max_time!r} s")
        steps = episode_steps(max_time, dt)
        if c * steps > FLOAT32_MAX:  # a return stays a float32 number, as agents store them
            raise ValueError(f"c={c!r}: expected at most {FLOAT32_MAX / steps:.3g}, so that a "
                             f"return of up to c x {steps} steps stays below float32's 3.4e38")

        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": 1.0 / dt}
        self.x_max, self.y_max, self.c, self.max_time, self.dt = map(
            float, (x_max, y_max, c, max_time, dt))
        self.max_steps = episode_steps(self.max_time, self.dt)
        self.obs_range, self.n_objects = float(obs_range), int(n_objects)
        self.car = car = Car(wheelbase=float(wheelbase), steer_max=float(steer_max),
                             steer_rate=float(steer_rate), mass=float(mass), power=float(power),
                             brake_force=float(brake_force), dt=float(dt))
        # A step adds at most dt x power / (2 m/s x mass) to the speed (the engine force is capped
        # at power / MIN_ENGINE_SPEED) and above the top speed only takes speed away: |speed|
        # stays below their sum, which, observed, must be a float32 number.
        top_speed = car.top_speed()  # m/s
        speed_bound = top_speed + car.dt * car.power / (Car.MIN_ENGINE_SPEED * car.mass)  # m/s
        speed_scale = top_speed if normalise_state else SPEED_SCALE  # m/s
        if not speed_bound / speed_scale < FLOAT32_MAX:
            raise ValueError(f"power={power!r}, mass={mass!r}, dt={dt!r}: expected a car whose "
                             "speed stays a float32 number once observed (at most top speed + dt "
                             f"x power / (2 m/s x mass) = {speed_bound:.3g} m/s, divided by "
                             f"{speed_scale:.3g} m/s)")
        # Where v + dt a(v) at full throttle rises with v up to the top speed (dt (P / (2 m/s)^2 +
        # 2 drag x top speed) <= mass) and the first step from rest, dt P / (2 m/s x mass), stays
        # below it, as for the defaults, no step passes the top speed; else only speed_bound holds
        rises = car.dt * (car.power / Car.MIN_ENGINE_SPEED ** 2
                          + 2 * car.drag_coeff * top_speed) <= car.mass
        from_rest = car.dt * car.power / (Car.MIN_ENGINE_SPEED * car.mass)  # m/s
        reach = top_speed if rises and from_rest <= top_speed else speed_bound  # m/s
        if normalise_state:
            # the text: "normalized by division with the maximum observable values"
            self._state_scale = (top_speed, car.steer_max)
            bound = np.array((max(1.0, reach / top_speed), 1.0), np.float32)
        else:  # the original: speed / 10 m/s (up to 1.87), steering in rad; finite, true bounds
            self._state_scale = (SPEED_SCALE, 1.0)
            bound = np.array((math.ceil(reach) / SPEED_SCALE, car.steer_max), np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gymnasium.spaces.Dict({
            "state": gymnasium.spaces.Box(-bound, bound, dtype=np.float32),
            "objects": gymnasium.spaces.Box(-1.0, 1.0, (self.n_objects, 5), np.float32)})

        self._scenes = {g: build_cones(g) for g in BAY_STARTS}  # built once; reset picks one
        self._cone_rows = np.zeros((len(self._scenes[BAY_STARTS[0]]), 5), np.float32)
        self._cone_rows[:, (0, 3)] = 1.0  # presence 1, is_left 1, is_right 0; _observe fills x, y
        # m, nearer cones may touch
        self._hit_range = math.hypot(CAR_LENGTH / 2, CAR_WIDTH / 2) + CONE_RADIUS
        self._warned_full, self._steps, self._last_reward = False, 0, 0.0
        self._window = self._clock = self._font = None
        # G m; (56, 2) world m; (u m, v m, kappa rad)
        self.bay_start = self.cones = self.target = None
        self._cones_complex = None  # the same cones as x + iy

    def reset(self, *, seed=None, options=None):
        if not (options is None or options == {}):
            raise ValueError("ParkingEnv.reset accepts no options")
        super().reset(seed=seed)
        rng = self.np_random  # = numpy.random.default_rng(seed), as the original's env.seed(seed)
        self.bay_start = BAY_STARTS[int(rng.integers(len(BAY_STARTS)))]
        self.cones = self._scenes[self.bay_start]
        self._cones_complex = self.cones[:, 0] + 1j * self.cones[:, 1]
        self.target = (self.bay_start + BAY_LENGTH / 2, NEAR_KERB_Y + CAR_WIDTH / 2, 0.0)
        car = self.car
        car.x = START_X + rng.random()  # the original's order of draws: x, yaw, y
        car.yaw = (rng.random() - 0.5) * START_YAW_SPAN
        car.y = rng.random() - 0.5
        car.speed = car.steer = car.steer_avg = 0.0
        self._steps, self._last_reward = 0, 0.0
        obs, _ = self._observe()
        if self.render_mode == "human":
            self.render()
        return obs, self._info(False)

    def step(self, action):
        if self.cones is None:
            raise RuntimeError("ParkingEnv.step() called before reset()")
        car = self.car
        car.step(*self._check_action(action))
        # A wheelbase or dt far out of range turns or moves the car past the finite numbers: stop
        # at that step, before NaN or inf reach the observation, the reward or math.cos (the
        # speed cannot: __init__ bounds it). A sum is inf or NaN when any of its terms is.
        if not math.isfinite(car.x + car.y + car.yaw):
            raise FloatingPointError(
                f"ParkingEnv: the car's pose is not finite after step {self._steps + 1} (x "
                f"{car.x:.3g} m, y {car.y:.3g} m, yaw {car.yaw:.3g} rad): likely wheelbase="
                f"{car.wheelbase!r} m, steer_max={car.steer_max!r} rad or dt={self.dt!r} s out "
                "of range")
        obs, hit = self._observe()
        failure = hit or not (-STREET_END <= self.car.x <= STREET_END)
        info = self._info(failure)
        reward = -1.0 if failure else self.c * info["r_pose"]  # eq. (8): a failing step is -1
        self._steps, self._last_reward = self._steps + 1, reward
        # the original checks failure first
        truncated = not failure and self._steps >= self.max_steps
        if self.render_mode == "human":
            self.render()
        return obs, reward, failure, truncated, info

    def _check_action(self, action):
        a = np.asarray(action)
        if a.shape != (2,) or a.dtype.kind not in "biuf":
            raise ValueError(f"action={action!r}: expected two numbers (steer, accel), "
                             f"shape (2,), got {a.shape}")
        steer_cmd, accel_cmd = map(float, a.tolist())
        if not (math.isfinite(steer_cmd) and math.isfinite(accel_cmd)):
            raise ValueError(f"action={action!r}: expected finite values in [-1, 1]")
        return min(max(steer_cmd, -1.0), 1.0), min(max(accel_cmd, -1.0), 1.0)

    def _observe(self):
        """Remove the cones the car touches, then observe, as the original does: (observation,
        whether a cone was hit). The cones are complex numbers: times e^{-i yaw} they are in the
        ego frame."""
        car, r = self.car, self.obs_range
        ego = ((self._cones_complex - complex(car.x, car.y))
               * complex(math.cos(car.yaw), -math.sin(car.yaw)))  # m
        dist = np.abs(ego)
        near = np.flatnonzero(dist < self._hit_range) if dist.min() < self._hit_range else ()
        touching = [i for i in near
                    if circle_hits_box(ego[i].real, ego[i].imag, CONE_RADIUS, CAR_LENGTH / 2,
                                       CAR_WIDTH / 2)]
        if touching:
            self.cones = np.delete(self.cones, touching, axis=0)
            self._cones_complex, ego, dist = (np.delete(a, touching)
                                              for a in (self._cones_complex, ego, dist))
        seen = (np.abs(ego.real) < r) & (np.abs(ego.imag) < r)  # strict, in m, as the original
        rows = self._cone_rows[:len(ego)]
        rows[:, 1:3] = ego.view(np.float64).reshape(-1, 2) / r
        rows = rows[seen]  # in array order
        if len(rows) > self.n_objects:
            rows = rows[np.sort(np.argsort(dist[seen], kind="stable")[:self.n_objects])]
            if not self._warned_full:
                self._warned_full = True
                warnings.warn(f"more cones seen than n_objects={self.n_objects}; keeping the "
                              "nearest", stacklevel=3)
        objects = np.zeros((self.n_objects, 5), np.float32)
        objects[:len(rows)] = rows
        state = np.array((car.speed / self._state_scale[0], car.steer / self._state_scale[1]),
                         np.float32)
        return {"state": state, "objects": objects}, bool(touching)

    def _info(self, failure):
        # kappa = 0: the target frame is the world's, shifted
        car, (u, v, kappa) = self.car, self.target
        return {"failure": failure,
                "r_pose": r_pose(car.x, car.y, car.yaw, u, v, kappa, self.x_max, self.y_max),
                "pose_error": (car.x - u, car.y - v,
                               math.degrees(math.remainder(car.yaw - kappa, 2 * math.pi)))}

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn('ParkingEnv.render() called without a render_mode; pass '
                                  '"rgb_array" or "human"')
            return None
        if self.cones is None:
            raise RuntimeError("ParkingEnv.render() called before reset()")
        import pygame
        surface = self._draw(pygame)
        if self.render_mode == "rgb_array":
            return np.transpose(pygame.surfarray.array3d(surface), (1, 0, 2))
        if self._window is None:
            pygame.display.init()
            pygame.display.set_caption("lffds Parking")
            self._window, self._clock = (pygame.display.set_mode(surface.get_size()),
                                         pygame.time.Clock())
        self._window.blit(surface, (0, 0))
        pygame.event.pump()
        pygame.display.flip()
        self._clock.tick(self.metadata["render_fps"])
        return None

    def _to_screen(self, x, y):
        """Pixel of the world point (x, y) m; screen y runs down, world y up."""
        return (x - self.VIEW_X[0]) * self.PIXELS_PER_M, (self.VIEW_Y[1] - y) * self.PIXELS_PER_M

    def _box(self, cx, cy, yaw, length, width):
        """Screen corners of a length x width (m) rectangle centred at (cx, cy) m, turned by
        yaw."""
        c, s, hl, hw = math.cos(yaw), math.sin(yaw), length / 2, width / 2
        return [self._to_screen(cx + c * lx - s * ly, cy + s * lx + c * ly)
                for lx, ly in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]

    def _draw(self, pygame):
        """Street, bay, cones, target pose (green outline), the car with heading line and wheels
        (the front ones at the steering angle), and a line of time, reward and pose error."""
        ppm, car, (u, v, kappa), g = self.PIXELS_PER_M, self.car, self.target, self.bay_start
        size = (round((self.VIEW_X[1] - self.VIEW_X[0]) * ppm),
                round((self.VIEW_Y[1] - self.VIEW_Y[0]) * ppm))
        surface = pygame.Surface(size)
        surface.fill((150, 160, 150))  # pavement
        for (x0, y0, x1, y1), colour in (
                ((-STREET_END, NEAR_KERB_Y, STREET_END, FAR_KERB_Y), (70, 70, 75)),
                ((g, NEAR_KERB_Y + BAY_DEPTH, g + BAY_LENGTH, NEAR_KERB_Y), (95, 95, 105))):
            (px0, py0), (px1, py1) = self._to_screen(x0, y0), self._to_screen(x1, y1)
            pygame.draw.rect(surface, colour, (px0, py0, px1 - px0, py1 - py0))  # street, bay
        pygame.draw.polygon(surface, (90, 200, 90),
                            self._box(u, v, kappa, CAR_LENGTH, CAR_WIDTH), 2)
        for cx, cy in self.cones.tolist():
            pygame.draw.circle(surface, (255, 140, 0), self._to_screen(cx, cy), CONE_RADIUS * ppm)
        pygame.draw.polygon(surface, (40, 110, 220),
                            self._box(car.x, car.y, car.yaw, CAR_LENGTH, CAR_WIDTH))
        c, s = math.cos(car.yaw), math.sin(car.yaw)
        for ax, wheel_yaw in ((car.wheelbase / 2, car.yaw + car.steer),
                              (-car.wheelbase / 2, car.yaw)):
            for side in (0.6, -0.6):  # m, half track
                wx, wy = car.x + c * ax - s * side, car.y + s * ax + c * side
                pygame.draw.polygon(surface, (20, 20, 20), self._box(wx, wy, wheel_yaw, 0.6, 0.22))
        for x, y, yaw, colour in ((u, v, kappa, (90, 200, 90)),
                                  (car.x, car.y, car.yaw, (255, 255, 255))):
            end = self._to_screen(x + math.cos(yaw) * CAR_LENGTH / 2,
                                  y + math.sin(yaw) * CAR_LENGTH / 2)
            pygame.draw.line(surface, colour, self._to_screen(x, y), end, 2)  # heading
        if self._font is None:
            pygame.font.init()
            self._font = pygame.font.Font(None, 20)
        info = self._info(False)
        text = (f"t {self._steps * self.dt:4.1f} s   reward {self._last_reward:+.3f}   "
                f"r_pose {info['r_pose']:.3f}   "
                "dx {:+.2f} m   dy {:+.2f} m   dyaw {:+.1f} deg   "
                "v {:+.1f} m/s".format(*info["pose_error"], car.speed))
        surface.blit(self._font.render(text, True, (0, 0, 0)), (6, size[1] - 18))
        return surface

    def close(self):
        if self._window is not None or self._font is not None:
            import pygame
            for module, handle in ((pygame.display, self._window), (pygame.font, self._font)):
                if handle is not None:
                    module.quit()
            self._window = self._font = None


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point=ParkingEnv)


def play():
    """Park with the arrow keys: up/down accelerate/brake-or-reverse, left/right steer; Esc
    quits."""
    import pygame
    env, episode_return = ParkingEnv(render_mode="human"), 0.0
    env.reset()
    while not any(event.type == pygame.QUIT
                  or event.type == pygame.KEYDOWN and event.key == pygame.K_ESCAPE
                  for event in pygame.event.get()):
        keys = pygame.key.get_pressed()
        action = (keys[pygame.K_LEFT] - keys[pygame.K_RIGHT],
                  keys[pygame.K_UP] - keys[pygame.K_DOWN])
        _, reward, terminated, truncated, info = env.step(action)
        episode_return += reward
        if terminated or truncated:
            print(f"return {episode_return:.3f}  failure {info['failure']}  "
                  f"r_pose {info['r_pose']:.3f}  "
                  "dx {:+.2f} m  dy {:+.2f} m  dyaw {:+.1f} deg".format(*info["pose_error"]))
            env.reset()
            episode_return = 0.0
    env.close()


def bench(seconds=5.0, seed=0):
    """(steps, wall s, CPU s of this process) of uniform random actions, resets included, for at
    least `seconds` of wall time; the actions are drawn ahead in blocks, so the figure is the
    env's."""
    env, rng, steps = ParkingEnv(), np.random.default_rng(seed), 0
    env.reset(seed=seed)
    start, start_cpu = time.perf_counter(), time.process_time()
    while time.perf_counter() - start < seconds:
        for action in rng.uniform(-1.0, 1.0, (1000, 2)).astype(np.float32):
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        steps += 1000
    return steps, time.perf_counter() - start, time.process_time() - start_cpu


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", action="store_true",
                        help="time random actions instead of playing")
    parser.add_argument("--seconds", type=float, default=5.0,
                        help="bench duration in s (default 5)")
    args = parser.parse_args(argv)
    if not args.seconds > 0:
        parser.error(f"--seconds={args.seconds!r}: expected > 0")
    if not args.bench:
        return play()
    steps, wall, cpu = bench(args.seconds)
    # CPU time shows what a loaded machine hides in the wall-clock figure.
    print(f"{steps} steps in {wall:.2f} s wall, {cpu:.2f} s CPU: "
          f"{steps / cpu:.0f} steps per CPU s")
    print(f"bench: steps_per_s={steps / wall:.0f}")


if __name__ == "__main__":
    main()
