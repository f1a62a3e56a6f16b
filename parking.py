"""Parking: the paper's reverse parallel-parking task (Section IV-C, eq. (8)-(9)) as a gymnasium env.

A car starts on a street past a parallel parking bay marked by traffic cones and must reverse into
it; the agent sees the cones as a set of objects in its own frame. numpy and gymnasium only
(pygame is imported lazily, only to render). Importing this file registers ``lffds/Parking-v0``.

    python parking.py            # park it yourself with the arrow keys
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
FAR_KERB_Y = -2.5  # m
NEAR_KERB_Y = 2.5  # m, the bay opens off this kerb
BAY_LENGTH = 8.0  # m
BAY_DEPTH = 2.0  # m, the back wall is at NEAR_KERB_Y + BAY_DEPTH
BAY_STARTS = (-15.0, -13.0, -11.0, -9.0, -7.0)  # m, the bay's start G is drawn from these
CONE_SPACING = 2.0  # m
CONE_RADIUS = 0.3  # m
CAR_LENGTH = 3.81  # m, collision box centred on the car's reference point
CAR_WIDTH = 1.48  # m
START_X = (8.0, 9.0)  # m, uniform
START_Y = (-0.5, 0.5)  # m, uniform
START_YAW = math.radians(10.0)  # rad, yaw uniform in [-START_YAW, START_YAW]
SPEED_SCALE = 10.0  # m/s, the observed speed is speed / SPEED_SCALE


def r_pose(x, y, yaw, u, v, kappa, x_max, y_max):
    """Pose reward of eq. (9) for the car pose (x, y, yaw) and target pose (u, v, kappa).

    Positions and x_max, y_max in m, angles in rad. 1 on the target, 0 far from it or facing
    away from the target heading by 90 deg or more.
    """
    return (
        max(0.0, 1.0 - abs(x - u) / x_max)
        * max(0.0, 1.0 - abs(y - v) / y_max)
        * max(0.0, math.cos(yaw - kappa))
    )  # eq. (9)


def circle_hits_box(px, py, radius, half_length, half_width):
    """Whether a circle at (px, py) (box frame, m) of `radius` (m) intersects the axis-aligned
    box [-half_length, half_length] x [-half_width, half_width] (m): the distance from the centre
    to the box's nearest point is below the radius."""
    ex = max(abs(px) - half_length, 0.0)
    ey = max(abs(py) - half_width, 0.0)
    return ex * ex + ey * ey < radius * radius


def build_cones(bay_start):
    """World positions (m) of the 56 cones for a bay starting at x = bay_start, shape (56, 2):
    far kerb, near kerb (with the bay's opening left out), bay side walls, bay back wall."""
    def row(x0, x1, y):
        n = int(round((x1 - x0) / CONE_SPACING)) + 1
        return [(x0 + i * CONE_SPACING, y) for i in range(n)]

    g, back_y = bay_start, NEAR_KERB_Y + BAY_DEPTH
    cones = (
        row(-STREET_END, STREET_END, FAR_KERB_Y)
        + row(-STREET_END, g, NEAR_KERB_Y)
        + row(g + BAY_LENGTH, STREET_END, NEAR_KERB_Y)
        + [(g, NEAR_KERB_Y + BAY_DEPTH / 2), (g + BAY_LENGTH, NEAR_KERB_Y + BAY_DEPTH / 2)]
        + row(g, g + BAY_LENGTH, back_y)
    )
    return np.array(cones, dtype=np.float64)


class Car:
    """Kinematic bicycle with rate-limited steering and an engine/brake/drag longitudinal model.

    State (world frame): `x`, `y` (m) of the reference point at the wheelbase centre, `yaw` (rad,
    counter-clockwise, not wrapped), `steer` (rad, positive turns left), `speed` (m/s, signed
    along the heading). Set them directly to place the car. Built by ParkingEnv, whose keywords
    hold the parameters.
    """

    ROLL_COEFF = 0.013  # rolling resistance coefficient per wheel
    N_WHEELS = 4
    GRAVITY = 9.81  # m/s^2
    AIR_DENSITY = 1.25  # kg/m^3
    DRAG_AREA = 3.0  # m^2, drag coefficient x frontal area
    MIN_ENGINE_SPEED = 2.0  # m/s, the engine force P / |v| is capped at P / MIN_ENGINE_SPEED
    DEAD_ZONE = 0.05  # |accel command| below this gives no engine or brake force

    def __init__(self, *, wheelbase, steer_max, steer_rate, mass, power, brake_force, dt):
        self.wheelbase = wheelbase  # m
        self.steer_max = steer_max  # rad
        self.steer_rate = steer_rate  # rad/s
        self.mass = mass  # kg
        self.power = power  # W
        self.brake_force = brake_force  # N
        self.dt = dt  # s
        self.roll_force = self.N_WHEELS * self.ROLL_COEFF * mass * self.GRAVITY  # N
        self.drag_coeff = 0.5 * self.AIR_DENSITY * self.DRAG_AREA  # N / (m/s)^2
        self.x = self.y = self.yaw = self.steer = self.speed = 0.0

    def step(self, steer_cmd, accel_cmd):
        """Advance dt under commands in [-1, 1]: steer_cmd x steer_max is the target steering
        angle, accel_cmd runs from full brake (or full reverse) to full throttle."""
        dt = self.dt
        speed_after = self.speed_after(accel_cmd)
        v = 0.5 * (self.speed + speed_after)  # m/s, mean speed over the step
        delta = self.steer  # rad, the angle at the step's start drives the step
        tan_delta = math.tan(delta)
        beta = math.atan(0.5 * tan_delta)  # rad, slip angle of the wheelbase centre
        heading = self.yaw + beta
        self.x += v * math.cos(heading) * dt
        self.y += v * math.sin(heading) * dt
        self.yaw += v * math.cos(beta) * tan_delta / self.wheelbase * dt
        self.speed = speed_after
        # The steering actuator moves toward its target at the rate limit.
        target = steer_cmd * self.steer_max
        max_change = self.steer_rate * dt
        if abs(target - delta) <= max_change:
            self.steer = target
        else:
            self.steer = delta + math.copysign(max_change, target - delta)

    def speed_after(self, accel_cmd):
        """Signed speed (m/s) after dt under accel_cmd in [-1, 1]; the state is not changed."""
        v = self.speed
        a = 0.0 if abs(accel_cmd) < self.DEAD_ZONE else accel_cmd
        if a * v < 0.0:  # the command opposes the motion: brake
            force = a * self.brake_force
        else:  # engine, forward or reverse, constant power above MIN_ENGINE_SPEED
            force = a * self.power / max(abs(v), self.MIN_ENGINE_SPEED)
        resist = self.roll_force + self.drag_coeff * v * v
        if v > 0.0:
            force -= resist
        elif v < 0.0:
            force += resist
        v_new = v + force / self.mass * self.dt
        # Brakes and resistance stop the car; they never push it back through zero.
        return 0.0 if v * v_new < 0.0 else v_new

    def top_speed(self):
        """Speed (m/s) at which full engine force P / v balances rolling resistance and drag."""
        lo, hi = self.MIN_ENGINE_SPEED, self.power / self.roll_force
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            if self.power / mid > self.roll_force + self.drag_coeff * mid * mid:
                lo = mid
            else:
                hi = mid
        return lo


class ParkingEnv(gymnasium.Env):
    """Reverse parallel parking between traffic cones (the paper's Parking, Section IV-C).

    ## Description
    A street runs along x from -25 m to +25 m between two kerbs of traffic cones at y = -2.5 m
    and y = +2.5 m. Behind the near kerb (y > 0) lies a parallel parking bay, 8 m long and 2 m
    deep, starting at x = G with G drawn from {-15, -13, -11, -9, -7} m; cones mark its side walls
    at (G, 3.5) and (G + 8, 3.5) and its back wall at y = 4.5 m every 2 m: 56 cones, radius
    0.3 m, spaced 2 m along the kerbs. The car starts past the bay and must reverse into it. Its
    target pose (u, v, kappa) = (G + 4 m, 2.5 m + car width / 2 = 3.24 m, 0 rad) is the bay's
    centre, facing +x. World frame right-handed, x along the street, yaw counter-clockwise.

    The car is a kinematic bicycle (wheelbase 2.4 m, reference point at the wheelbase centre,
    slip angle beta = atan(tan(delta) / 2)) with a 3.81 m x 1.48 m collision box centred on the
    reference point. Its steering angle moves toward the commanded angle at 60 deg/s, at most
    0.52 rad either way. The longitudinal model: engine force a x 20 kW / max(|v|, 2 m/s), in
    reverse too; brake force a x 12 kN when a opposes the motion; rolling resistance
    4 x 0.013 x m x g and drag 1.25 / 2 x 3 m^2 x v^2 against the motion; mass 800 kg; a speed
    that would change sign within a step is set to 0. Top speed about 18.7 m/s. 10 Hz, one
    physics step per action. `env.unwrapped.car` holds the state (see `Car`).

    ## Action Space
    `Box(-1, 1, (2,), float32)`. Values outside [-1, 1] are clipped; a wrong shape or a
    non-finite value raises ValueError.

    | Num | Action | Range  | Meaning                                                          |
    |-----|--------|--------|------------------------------------------------------------------|
    | 0   | steer  | -1, 1  | target steering angle / steer_max, positive left                 |
    | 1   | accel  | -1, 1  | full brake or reverse (-1) to full throttle (+1), dead zone 0.05 |

    ## Observation Space
    `Dict(state=Box((2,)), objects=Box((100, 5)))`, float32, every feature divided by its
    maximum observable value.

    | key     | index | meaning                                    | range           |
    |---------|-------|--------------------------------------------|-----------------|
    | state   | 0     | speed (m/s, signed) / 10 m/s               | [-1.9, 1.9]     |
    | state   | 1     | steering angle (rad) / steer_max           | [-1, 1]         |
    | objects | i, 0  | presence, exactly 1.0 or 0.0               | {0, 1}          |
    | objects | i, 1  | cone x (m) in the ego frame / obs_range    | (-1, 1)         |
    | objects | i, 2  | cone y (m) in the ego frame / obs_range    | (-1, 1)         |
    | objects | i, 3  | is_left, 1 for every cone (one colour)     | {0, 1}          |
    | objects | i, 4  | is_right, 0 for every cone                 | {0, 1}          |

    Ego frame: origin at the car's reference point, x forward, y to the left. A cone is seen
    when its ego x and y both lie in (-obs_range, obs_range) = (-30 m, 30 m). Rows: the seen
    cones first, nearest first (ties keep the scene's cone order, so the order is stable), then
    zero rows. If more cones are seen than there are rows, the nearest are kept and a warning
    is given once. The speed bound is ceil(top speed) / 10 m/s, 1.9 with the default car; the
    bounds are finite (not +-inf) so that gymnasium's env_checker has nothing to warn about.

    ## Rewards
    eq. (8): r = -1[failure] + c r_pose, with eq. (9):
    r_pose = max(0, 1 - |x - u| / x_max) max(0, 1 - |y - v| / y_max) max(0, cos(yaw - kappa)),
    c = 0.05, x_max = 40 m, y_max = 5 m (the original code used x_max = 20 m). A failing step
    gives exactly -1 (reference: "reward -1 for that step"), as a failure does on Country Road
    and Highway. The best return is a little below 150 x 0.05 = 7.5.

    ## Starting State
    Bay start G uniform over its five values; car at x = 8 + U(0, 1) m, y = U(-0.5, 0.5) m,
    yaw = U(-10, 10) deg, at rest, steering straight.

    ## Episode End
    Terminated (failure, info["failure"] True) when a cone's circle intersects the collision
    box or the reference point leaves x in [-25 m, 25 m]. Truncated after max_time = 15 s
    (150 steps). Stepping on after the end keeps simulating.

    ## Info
    On every reset and step: `failure` (bool), `pose_error` (dx m, dy m, dyaw deg): the car's
    pose relative to the target in the target's frame, signed, dyaw wrapped to [-180, 180];
    `r_pose` (eq. (9) of the current pose).

    ## Rendering
    Top-down, 16 px/m, world x in [-27, 27] m and y in [-5, 7.5] m (864 x 200 px): street,
    bay, cones, the target pose (green outline), the car with its heading line and wheels (the
    front ones at the steering angle), and a line of time, reward and pose error.
    "rgb_array" returns it as H x W x 3 uint8; "human" shows it in a pygame window at 1 / dt Hz.
    `reset(options=...)` takes no options.

    ## Arguments
    `ParkingEnv(render_mode=None, **keywords)` or `gymnasium.make("lffds/Parking-v0", ...)`.
    An unknown keyword raises TypeError naming it; a bad value raises ValueError.

    | keyword     | default       | meaning                                              |
    |-------------|---------------|------------------------------------------------------|
    | render_mode | None          | None, "rgb_array" (H x W x 3 uint8) or "human"       |
    | x_max       | 40.0 m        | longitudinal scale of eq. (9) (20.0 in the original) |
    | y_max       | 5.0 m         | lateral scale of eq. (9)                             |
    | c           | 0.05          | weight of r_pose in eq. (8)                          |
    | max_time    | 15.0 s        | episode length before truncation                     |
    | dt          | 0.1 s         | control and physics step                             |
    | steer_rate  | 60 deg/s      | steering rate limit in rad/s (1.0 in the original)   |
    | steer_max   | 0.52 rad      | steering angle limit                                 |
    | wheelbase   | 2.4 m         | axle distance                                        |
    | mass        | 800.0 kg      | car mass                                             |
    | power       | 20000.0 W     | engine power                                         |
    | brake_force | 12000.0 N     | full brake force                                     |
    | obs_range   | 30.0 m        | half side of the ego-frame box in which cones are seen |
    | n_objects   | 100           | rows of the objects observation                      |
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    PIXELS_PER_M = 16.0  # render scale
    VIEW_X = (-27.0, 27.0)  # m, world x shown by render
    VIEW_Y = (-5.0, 7.5)  # m, world y shown by render

    def __init__(
        self,
        render_mode=None,
        *,
        x_max=40.0,
        y_max=5.0,
        c=0.05,
        max_time=15.0,
        dt=0.1,
        steer_rate=math.radians(60.0),
        steer_max=0.52,
        wheelbase=2.4,
        mass=800.0,
        power=20e3,
        brake_force=12e3,
        obs_range=30.0,
        n_objects=100,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode={render_mode!r}: expected None or one of {self.metadata['render_modes']}"
            )
        positive = dict(x_max=x_max, y_max=y_max, max_time=max_time, dt=dt, steer_rate=steer_rate,
                        steer_max=steer_max, wheelbase=wheelbase, mass=mass, power=power,
                        brake_force=brake_force, obs_range=obs_range)
        def is_number(value):
            return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)

        for name, value in positive.items():
            if not (is_number(value) and value > 0):
                raise ValueError(f"{name}={value!r}: expected a finite number > 0")
        if not (is_number(c) and c >= 0):
            raise ValueError(f"c={c!r}: expected a finite number >= 0")
        if isinstance(n_objects, bool) or not isinstance(n_objects, numbers.Integral) or n_objects < 1:
            raise ValueError(f"n_objects={n_objects!r}: expected an integer >= 1")
        if steer_max >= math.pi / 2:
            raise ValueError(f"steer_max={steer_max!r}: expected below pi/2 rad")
        self.max_steps = int(round(max_time / dt))
        if self.max_steps < 1:
            raise ValueError(f"max_time={max_time!r}: expected at least one step of dt={dt!r}")

        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": 1.0 / dt}
        self.x_max, self.y_max, self.c = float(x_max), float(y_max), float(c)
        self.max_time, self.dt = float(max_time), float(dt)
        self.obs_range, self.n_objects = float(obs_range), int(n_objects)
        self.car = Car(wheelbase=float(wheelbase), steer_max=float(steer_max),
                       steer_rate=float(steer_rate), mass=float(mass), power=float(power),
                       brake_force=float(brake_force), dt=float(dt))

        speed_bound = math.ceil(self.car.top_speed()) / SPEED_SCALE
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gymnasium.spaces.Dict({
            "state": gymnasium.spaces.Box(
                np.array([-speed_bound, -1.0], np.float32),
                np.array([speed_bound, 1.0], np.float32), dtype=np.float32),
            "objects": gymnasium.spaces.Box(-1.0, 1.0, (self.n_objects, 5), np.float32),
        })

        # The five possible scenes are built once; reset only picks one.
        self._scenes = {g: build_cones(g) for g in BAY_STARTS}
        n_cones = len(self._scenes[BAY_STARTS[0]])
        # Constant columns of each cone's row: presence 1, is_left 1, is_right 0.
        self._cone_rows = np.zeros((n_cones, 5), np.float32)
        self._cone_rows[:, 0] = 1.0
        self._cone_rows[:, 3] = 1.0
        # A cone can touch the box only within the box's circumradius plus the cone radius
        # (in units of obs_range, like the ego-frame positions of _observe).
        self._hit_range = (math.hypot(CAR_LENGTH / 2, CAR_WIDTH / 2) + CONE_RADIUS) / self.obs_range
        self._warned_full = False
        self._steps = 0
        self._last_reward = 0.0
        self._window = self._clock = self._font = None
        self.bay_start = None
        self.cones = None  # (56, 2) world positions, m
        self._cones_complex = None  # the same as x + iy
        self.target = None  # (u m, v m, kappa rad)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        rng = self.np_random
        self.bay_start = BAY_STARTS[int(rng.integers(len(BAY_STARTS)))]
        self.cones = self._scenes[self.bay_start]
        self._cones_complex = self.cones[:, 0] + 1j * self.cones[:, 1]
        self.target = (self.bay_start + BAY_LENGTH / 2, NEAR_KERB_Y + CAR_WIDTH / 2, 0.0)
        car = self.car
        car.x = float(rng.uniform(*START_X))
        car.y = float(rng.uniform(*START_Y))
        car.yaw = float(rng.uniform(-START_YAW, START_YAW))
        car.speed = car.steer = 0.0
        self._steps = 0
        self._last_reward = 0.0
        obs, _ = self._observe()
        info = self._info(False, r_pose(car.x, car.y, car.yaw, *self.target, self.x_max, self.y_max))
        if self.render_mode == "human":
            self.render()
        return obs, info

    def step(self, action):
        if self.cones is None:
            raise RuntimeError("ParkingEnv.step() called before reset()")
        steer_cmd, accel_cmd = self._check_action(action)
        car = self.car
        car.step(steer_cmd, accel_cmd)
        obs, hit = self._observe()
        failure = hit or not (-STREET_END <= car.x <= STREET_END)
        pose_reward = r_pose(car.x, car.y, car.yaw, *self.target, self.x_max, self.y_max)
        reward = -1.0 if failure else self.c * pose_reward  # eq. (8): a failing step is -1
        self._steps += 1
        self._last_reward = reward
        if self.render_mode == "human":
            self.render()
        return obs, reward, failure, self._steps >= self.max_steps, self._info(failure, pose_reward)

    def _check_action(self, action):
        a = np.asarray(action)
        if a.shape != (2,):
            raise ValueError(f"action {action!r} has shape {a.shape}: expected (2,) = (steer, accel)")
        try:
            steer_cmd, accel_cmd = (float(value) for value in a.tolist())
        except (TypeError, ValueError):
            raise ValueError(f"action {action!r} is not numeric: expected values in [-1, 1]") from None
        if not (math.isfinite(steer_cmd) and math.isfinite(accel_cmd)):
            raise ValueError(f"action {action!r} is not finite: expected values in [-1, 1]")
        return min(max(steer_cmd, -1.0), 1.0), min(max(accel_cmd, -1.0), 1.0)

    def _observe(self):
        """Observation of the current state and whether a cone touches the car, in one numpy
        pass over the cones. Cones are complex numbers: multiplying by e^{-i yaw} / obs_range
        rotates the world into the ego frame and normalises it in one go."""
        car, r = self.car, self.obs_range
        ego = (self._cones_complex - complex(car.x, car.y)) * (
            complex(math.cos(car.yaw), -math.sin(car.yaw)) / r)  # ego frame, units of obs_range
        dist = np.abs(ego)
        order = dist.argsort(kind="stable")  # nearest first, ties in scene order
        hit = False
        if dist[order[0]] < self._hit_range:
            for i in order[:np.count_nonzero(dist < self._hit_range)].tolist():
                p = ego[i] * r  # m
                if circle_hits_box(p.real, p.imag, CONE_RADIUS, CAR_LENGTH / 2, CAR_WIDTH / 2):
                    hit = True
                    break
        seen = (np.abs(ego.real) < 1.0) & (np.abs(ego.imag) < 1.0)
        n_seen = int(np.count_nonzero(seen))
        if n_seen < len(order):
            order = order[seen[order]]
        if n_seen > self.n_objects:
            n_seen = self.n_objects
            order = order[:n_seen]
            if not self._warned_full:
                self._warned_full = True
                warnings.warn(f"ParkingEnv: more cones seen than n_objects={self.n_objects} rows; "
                              "keeping the nearest", stacklevel=3)
        rows = self._cone_rows  # constant presence and colour columns, positions filled here
        rows[:, 1:3] = ego.view(np.float64).reshape(-1, 2)
        objects = np.zeros((self.n_objects, 5), np.float32)
        objects[:n_seen] = rows[order]
        state = np.array((car.speed / SPEED_SCALE, car.steer / car.steer_max), np.float32)
        return {"state": state, "objects": objects}, hit

    def _info(self, failure, pose_reward):
        u, v, kappa = self.target
        car = self.car
        cos_k, sin_k = math.cos(kappa), math.sin(kappa)
        ex, ey = car.x - u, car.y - v
        dyaw = math.remainder(car.yaw - kappa, 2.0 * math.pi)
        pose_error = (cos_k * ex + sin_k * ey, -sin_k * ex + cos_k * ey, math.degrees(dyaw))
        return {"failure": failure, "pose_error": pose_error, "r_pose": pose_reward}

    # Rendering: none of this runs unless asked.

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("ParkingEnv.render() called without a render_mode; "
                                  'pass render_mode="rgb_array" or "human"')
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
            self._window = pygame.display.set_mode(surface.get_size())
            self._clock = pygame.time.Clock()
        self._window.blit(surface, (0, 0))
        pygame.event.pump()
        pygame.display.flip()
        self._clock.tick(self.metadata["render_fps"])
        return None

    def _to_screen(self, x, y):
        """Pixel of the world point (x, y) m; screen y runs down, world y up."""
        return ((x - self.VIEW_X[0]) * self.PIXELS_PER_M, (self.VIEW_Y[1] - y) * self.PIXELS_PER_M)

    def _box(self, cx, cy, yaw, length, width):
        """Screen corners of a length x width (m) rectangle centred at (cx, cy) m, rotated by yaw."""
        c, s = math.cos(yaw), math.sin(yaw)
        return [self._to_screen(cx + c * lx - s * ly, cy + s * lx + c * ly)
                for lx, ly in ((length / 2, width / 2), (-length / 2, width / 2),
                               (-length / 2, -width / 2), (length / 2, -width / 2))]

    def _draw(self, pygame):
        ppm = self.PIXELS_PER_M
        size = (int(round((self.VIEW_X[1] - self.VIEW_X[0]) * ppm)),
                int(round((self.VIEW_Y[1] - self.VIEW_Y[0]) * ppm)))
        surface = pygame.Surface(size)
        surface.fill((150, 160, 150))  # pavement
        x0, y0 = self._to_screen(-STREET_END, NEAR_KERB_Y)
        x1, y1 = self._to_screen(STREET_END, FAR_KERB_Y)
        pygame.draw.rect(surface, (70, 70, 75), (x0, y0, x1 - x0, y1 - y0))  # street
        g = self.bay_start
        bx0, by0 = self._to_screen(g, NEAR_KERB_Y + BAY_DEPTH)
        bx1, by1 = self._to_screen(g + BAY_LENGTH, NEAR_KERB_Y)
        pygame.draw.rect(surface, (95, 95, 105), (bx0, by0, bx1 - bx0, by1 - by0))  # bay

        u, v, kappa = self.target
        pygame.draw.polygon(surface, (90, 200, 90), self._box(u, v, kappa, CAR_LENGTH, CAR_WIDTH), 2)
        pygame.draw.line(surface, (90, 200, 90), self._to_screen(u, v),
                         self._to_screen(u + math.cos(kappa) * CAR_LENGTH / 2,
                                         v + math.sin(kappa) * CAR_LENGTH / 2), 2)
        for cx, cy in self.cones.tolist():
            pygame.draw.circle(surface, (255, 140, 0), self._to_screen(cx, cy), CONE_RADIUS * ppm)

        car = self.car
        pygame.draw.polygon(surface, (40, 110, 220), self._box(car.x, car.y, car.yaw, CAR_LENGTH, CAR_WIDTH))
        c, s = math.cos(car.yaw), math.sin(car.yaw)
        half_l, track = car.wheelbase / 2, 0.6  # m, axle offset and half track
        for ax, wheel_yaw in ((half_l, car.yaw + car.steer), (-half_l, car.yaw)):
            for side in (track, -track):
                wx, wy = car.x + c * ax - s * side, car.y + s * ax + c * side
                pygame.draw.polygon(surface, (20, 20, 20), self._box(wx, wy, wheel_yaw, 0.6, 0.22))
        pygame.draw.line(surface, (255, 255, 255), self._to_screen(car.x, car.y),
                         self._to_screen(car.x + c * CAR_LENGTH / 2, car.y + s * CAR_LENGTH / 2), 2)

        if self._font is None:
            pygame.font.init()
            self._font = pygame.font.Font(None, 20)
        info = self._info(False, r_pose(car.x, car.y, car.yaw, u, v, kappa, self.x_max, self.y_max))
        dx, dy, dyaw = info["pose_error"]
        text = (f"t {self._steps * self.dt:4.1f} s   reward {self._last_reward:+.3f}   "
                f"r_pose {info['r_pose']:.3f}   dx {dx:+.2f} m   dy {dy:+.2f} m   dyaw {dyaw:+.1f} deg   "
                f"v {car.speed:+.1f} m/s")
        surface.blit(self._font.render(text, True, (0, 0, 0)), (6, size[1] - 18))
        return surface

    def close(self):
        if self._window is not None:
            import pygame

            pygame.display.quit()
            self._window = None
        if self._font is not None:
            import pygame

            pygame.font.quit()
            self._font = None


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point=ParkingEnv)


def play():
    """Park with the arrow keys: up/down accelerate/brake-or-reverse, left/right steer."""
    import pygame

    env = ParkingEnv(render_mode="human")
    env.reset()
    episode_return = 0.0
    while True:
        for event in pygame.event.get():
            if event.type == pygame.QUIT or (event.type == pygame.KEYDOWN and event.key == pygame.K_ESCAPE):
                env.close()
                return
        keys = pygame.key.get_pressed()
        action = np.array([keys[pygame.K_LEFT] - keys[pygame.K_RIGHT],
                           keys[pygame.K_UP] - keys[pygame.K_DOWN]], np.float32)
        _, reward, terminated, truncated, info = env.step(action)
        episode_return += reward
        if terminated or truncated:
            dx, dy, dyaw = info["pose_error"]
            print(f"return {episode_return:.3f}  failure {info['failure']}  r_pose {info['r_pose']:.3f}  "
                  f"dx {dx:+.2f} m  dy {dy:+.2f} m  dyaw {dyaw:+.1f} deg")
            env.reset()
            episode_return = 0.0


def bench(seconds=5.0, seed=0):
    """Time uniform random actions, resets included, in this process, for at least `seconds`
    (s) of wall time. The actions are drawn ahead in blocks so the figure is the environment's,
    not the sampler's. Returns (steps, wall time s, CPU time s of this process)."""
    env = ParkingEnv()
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    steps, block = 0, 1000
    start, start_cpu = time.perf_counter(), time.process_time()
    while time.perf_counter() - start < seconds:
        for action in rng.uniform(-1.0, 1.0, (block, 2)).astype(np.float32):
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        steps += block
    return steps, time.perf_counter() - start, time.process_time() - start_cpu


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", action="store_true", help="time random actions instead of playing")
    parser.add_argument("--seconds", type=float, default=5.0, help="bench duration in s (default 5)")
    args = parser.parse_args(argv)
    if not args.seconds > 0:
        parser.error(f"--seconds {args.seconds}: expected > 0")
    if args.bench:
        steps, wall, cpu = bench(args.seconds)
        # CPU time shows what a loaded machine hides in the wall-clock figure.
        print(f"{steps} steps in {wall:.2f} s wall, {cpu:.2f} s CPU: {steps / cpu:.0f} steps per CPU s")
        print(f"bench: steps_per_s={steps / wall:.0f}")
    else:
        play()


if __name__ == "__main__":
    main()
