"""Country Road: the paper's winding-road task (Section IV-B, eq. (7), Fig. 3) as a gymnasium env.

The environment the paper's tables came from (CarEnv 1a3a083, `RACING_FAST`): a random closed road
marked by cones, driven counter-clockwise by the paper-era car, and eq. (7). numpy and gymnasium
only (pygame to render, matplotlib to plot tracks). Importing it registers
``lffds/CountryRoad-v0``.

    python countryroad.py                               # drive with the arrow keys (Esc quits)
    python countryroad.py --bench                       # random actions; last line
                                                        # "bench: steps_per_s=N"
    python countryroad.py --tracks 9 --out tracks.png   # a grid of random tracks, like Fig. 3
"""

import argparse
import io
import math
import numbers
import os
import time
import warnings

import gymnasium
import numpy as np

ENV_ID = "lffds/CountryRoad-v0"

# The car (Physics/SimpleModel.py, SimpleImpl.py, Configs.py)
MASS, YAW_INERTIA = 700.0, 812.0  # kg, kg m^2
AXLE = 1.2  # m from the centre of mass to either axle: wheelbase 2.4 m, CoM in the middle
F_Z = MASS * 9.81 / 2.0  # N, normal load per axle
ENGINE_POWER, BRAKE_FORCE = 60e3, 7500.0  # W on the front axle; N at full pedal, split 50/50
K_FRONT, K_REAR, ROLLING = 5.0, 6.0, 0.01  # cornering stiffness per rad per unit of load; C_r
DRAG = 0.5 * 1.25 * 1.45  # kg/m: 1/2 rho C_d A = 0.90625, applied per body component
STEER_MAX, STEER_RATE = math.pi / 6.0, math.radians(60.0)  # rad, rad/s
# m/s, 40.4546, drag only: the velocity normaliser
TOP_SPEED = (ENGINE_POWER / DRAG) ** (1.0 / 3.0)

# The track (Track/Generator.py, Track/Util.py)
# m: point square, push_apart gap, make_non_convex shift
SQUARE, MIN_GAP, OFFSET = 150.0, 15.0, 20.0
SAMPLES = 20  # spline points per segment, both ends included
ROAD_HALF_WIDTH = 4.0  # m: failure beyond it from the centre line
CONE_OFFSET, CONE_SPACING, CONE_RADIUS = 3.5, 5.0, 0.3  # m
# m, the collision box, centred on the CoM
CAR_HALF_LENGTH, CAR_HALF_WIDTH = 3.81 / 2.0, 1.48 / 2.0

# The cone sensor (SensorConeMap.py) and the problem (FreeDriveProblem.py)
VIEW_X, VIEW_Y = (-15.0, 60.0), (-35.0, 35.0)  # m, ego frame, strict bounds
VIEW_SCALE = 60.0  # m, max |bbox|: positions are divided by it
K_CONE, K_SPEED = 0.2, 0.01  # reward per cone hit, per m/s along the track
CHORD = 0.5  # m: the track direction is the centre line's chord over the next 0.5 m
VELOCITY_BOUND, YAW_RATE_BOUND = 1.5, 2.0 * math.pi  # x TOP_SPEED, rad/s: box bounds, not clips
MAX_STEPS = 100_000  # the longest episode accepted
FLOAT32_MAX = float(np.finfo(np.float32).max)  # the observations' type


def interpret(action):
    """(steer target rad, throttle pedal, brake pedal) of an action:
    pedal = clip(a / 1.8 + 0.5, 0, 1)."""
    steer, throttle, brake = action
    return (min(max(steer, -1.0), 1.0) * STEER_MAX, min(max(throttle / 1.8 + 0.5, 0.0), 1.0),
            min(max(brake / 1.8 + 0.5, 0.0), 1.0))


def grip(n):
    """g(n), the force (N) a tyre passes for a combined demand n > 0.7 F_z (N): slope 1 at
    0.7 F_z, peak 1.1 F_z at 1.5 F_z, then less for more (spin, slide), floor 0.35 F_z."""
    return max(1.1 * F_Z - (n - 1.5 * F_Z) ** 2 / (1.6 * F_Z), 0.35 * F_Z)


def tyre(f_long, u, v, k):
    """Force (longitudinal, lateral), N, axle frame, of an axle moving at (u, v) m/s in its own
    frame, asked for f_long N by drive and brake, with cornering stiffness k."""
    fx = f_long - ROLLING * math.tanh(5.0 * u) * F_Z
    alpha = math.atan2(v, max(abs(u), 0.5))  # slip angle, rad
    # 2.1 = 3 x max_grip 0.7
    fy = -k * min(max(alpha, -2.1 / k), 2.1 / k) * F_Z * abs(math.tanh(2.5 * v))
    n = math.sqrt(fx * fx + fy * fy)
    scale = grip(n) / n if n > 0.7 * F_Z else 1.0  # the combined demand, through g above 0.7 F_z
    return fx * scale, fy * scale


class SimpleModel:
    """The paper-era car: dynamic single-track model, front-wheel drive, no wheel states.

    State: x, y (m), yaw (rad), vx_world, vy_world (m/s), yaw_rate (rad/s), steer (rad); seen_vx,
    seen_vy (m/s): the body velocity at the start of the last sub-step, which the original
    observes. ``speed``: m/s along the heading. ``step(steer_target rad, throttle, brake)``: one
    action.
    """

    def __init__(self, dt=0.01, substeps=10):
        self.dt, self.substeps = dt, substeps
        self.reset()

    def reset(self, x=0.0, y=0.0, yaw=0.0, speed=0.0):
        """At (x, y) m facing yaw rad, moving straight ahead at speed m/s, steering straight."""
        self.x, self.y, self.yaw, self.steer, self.yaw_rate = (
            float(x), float(y), float(yaw), 0.0, 0.0)
        self.vx_world, self.vy_world = speed * math.cos(yaw), speed * math.sin(yaw)
        self.seen_vx = self.seen_vy = 0.0

    @property
    def speed(self):
        return self.vx_world * math.cos(self.yaw) + self.vy_world * math.sin(self.yaw)

    def step(self, steer_target, throttle, brake):
        dt, max_turn = self.dt, STEER_RATE * self.dt
        x, y, yaw, omega, delta = self.x, self.y, self.yaw, self.yaw_rate, self.steer
        vwx, vwy = self.vx_world, self.vy_world
        for _ in range(self.substeps):
            new = min(max(steer_target, delta - max_turn), delta + max_turn)
            tau = abs(new - delta) / max_turn  # share of the sub-step spent turning
            # the time-average angle, for the forces
            bar = tau * (delta + new) / 2.0 + (1.0 - tau) * new
            c, s = math.cos(yaw), math.sin(yaw)
            u, w = c * vwx + s * vwy, c * vwy - s * vwx  # body frame
            q = w + AXLE * omega
            cb, sb = math.cos(bar), math.sin(bar)
            u_front, w_front = cb * u + sb * q, cb * q - sb * u  # front axle, wheel frame
            # per axle; fades out at rest
            f_brake = -0.5 * brake * BRAKE_FORCE * math.tanh(5.0 * u)
            f_engine = throttle * ENGINE_POWER / max(abs(u_front), 2.0)
            fxf, fyf = tyre(f_brake + f_engine, u_front, w_front, K_FRONT)
            fxr, fyr = tyre(f_brake, u, w - AXLE * omega, K_REAR)
            front_x, front_y = cb * fxf - sb * fyf, sb * fxf + cb * fyf  # into the body frame
            seen_u, seen_w = u, w
            # explicit Euler in the old body frame
            u += dt * (front_x + fxr - DRAG * u * abs(u)) / MASS
            w += dt * (front_y + fyr - DRAG * w * abs(w)) / MASS
            vwx, vwy = c * u - s * w, s * u + c * w
            x, y = x + dt * vwx, y + dt * vwy
            yaw += dt * omega  # with the old yaw rate; no standstill clamp
            omega += dt * AXLE * (front_y - fyr) / YAW_INERTIA
            delta = new
        self.x, self.y, self.yaw, self.vx_world, self.vy_world = x, y, yaw, vwx, vwy
        self.yaw_rate, self.steer, self.seen_vx, self.seen_vy = omega, delta, seen_u, seen_w


def push_apart(points):
    """Three sweeps over the pairs i < j in order, in place: a pair closer than MIN_GAP moves
    each point by the whole deficit along their line."""
    p = points.tolist()
    for _ in range(3):
        for i in range(len(p)):
            for j in range(i + 1, len(p)):
                dx, dy = p[j][0] - p[i][0], p[j][1] - p[i][1]
                d = math.sqrt(dx * dx + dy * dy)
                if 0.0 < d < MIN_GAP:
                    k = (MIN_GAP - d) / d
                    p[i], p[j] = ([p[i][0] - k * dx, p[i][1] - k * dy],
                                  [p[j][0] + k * dx, p[j][1] + k * dy])
    return np.array(p)


def convex_hull(points):
    """Hull vertices (k, 2), clockwise from the lowest point, as GEOS returns them (gift
    wrapping)."""
    p = points.tolist()
    hull = [int(np.argmin(points[:, 1]))]
    while True:
        (ox, oy), best = p[hull[-1]], (hull[-1] + 1) % len(p)
        for r, (rx, ry) in enumerate(p):
            # r left of o -> best
            if (p[best][0] - ox) * (ry - oy) - (p[best][1] - oy) * (rx - ox) > 0.0:
                best = r
        if best == hull[0]:
            return points[hull]
        hull.append(best)


def make_non_convex(hull, rng):
    """After each hull vertex h_i, insert lambda h_i + (1 - lambda) h_i+1 + s n_i with lambda ~
    U(0.25, 0.75), s ~ U(-OFFSET, OFFSET) and n_i the unit left (outward) normal of the edge."""
    lam = rng.random(len(hull))[:, None] * 0.5 + 0.25  # all lambdas, then all shifts
    shift = rng.random(len(hull))[:, None] * 2.0 * OFFSET - OFFSET
    edge = np.roll(hull, -1, 0) - hull
    normal = np.stack([-edge[:, 1], edge[:, 0]], 1) / np.linalg.norm(edge, axis=1)[:, None]
    middle = lam * hull + (1.0 - lam) * np.roll(hull, -1, 0) + shift * normal
    return np.stack([hull, middle], 1).reshape(-1, 2)


def catmull_rom(points):
    """Closed centripetal Catmull-Rom spline (alpha 0.5, Barry-Goldman) through points (k, 2):
    segment i runs from P_i-1 to P_i in SAMPLES points with both ends, so the first = the last."""
    p = [np.roll(points, r, 0)[:, None] for r in (2, 1, 0, -1)]  # P_i-2 .. P_i+1, (k, 1, 2) each
    gaps = [np.linalg.norm(b - a, axis=2, keepdims=True) ** 0.5 for a, b in zip(p, p[1:])]
    # knots: t_j+1 = t_j + |P_j+1 - P_j|^0.5
    t0, t1, t2, t3 = np.cumsum([0.0 * gaps[0]] + gaps, axis=0)
    t = t1 + (t2 - t1) * np.linspace(0.0, 1.0, SAMPLES)[None, :, None]

    def lerp(ta, tb, a, b):
        return ((tb - t) * a + (t - ta) * b) / (tb - ta)

    a1, a2, a3 = lerp(t0, t1, p[0], p[1]), lerp(t1, t2, p[1], p[2]), lerp(t2, t3, p[2], p[3])
    return lerp(t1, t2, lerp(t0, t2, a1, a2), lerp(t1, t3, a2, a3)).reshape(-1, 2)


def band_overlaps(loop, half_width=ROAD_HALF_WIDTH):
    """Whether the road of half_width (m) around the closed line loop (n, 2) overlaps itself:
    resampled every metre, points farther apart along it than a U-turn of radius half_width
    (pi half_width) lie closer than 2 half_width. A crossing is such an overlap too."""
    closed = np.vstack([loop, loop[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    u = np.arange(0.0, s[-1], 1.0)
    x, y = np.interp(u, s, closed[:, 0]), np.interp(u, s, closed[:, 1])
    along = np.abs(u[:, None] - u)
    near = (x[:, None] - x) ** 2 + (y[:, None] - y) ** 2 < (2.0 * half_width) ** 2
    return bool(np.any(near & (np.minimum(along, s[-1] - along) > math.pi * half_width)))


def cone_walk(ring):
    """Cones along the closed polyline ring (m, 2) from ring[0]: each next one where a circle of
    CONE_SPACING around the last first cuts the ring further on; the loop is left open."""
    points = ring.tolist() + [ring[0].tolist()]
    cones = [points[0]]
    for (ax, ay), (bx, by) in zip(points, points[1:]):
        # the circle cuts a-b
        while (bx - cones[-1][0]) ** 2 + (by - cones[-1][1]) ** 2 >= CONE_SPACING ** 2:
            dx, dy, fx, fy = bx - ax, by - ay, ax - cones[-1][0], ay - cones[-1][1]
            a, b = dx * dx + dy * dy, fx * dx + fy * dy
            # the far root
            t = (-b + math.sqrt(b * b - a * (fx * fx + fy * fy - CONE_SPACING ** 2))) / a
            cones.append([ax + t * dx, ay + t * dy])
    return np.array(cones)


class Track:
    """A closed road in driving order (the generated ones run counter-clockwise).

    ``centre`` (n, 2) m: centre-line vertices, repeats dropped; segment i runs from vertex i to
    i + 1: unit ``tangent``, ``seg_length`` m, arc length ``s`` at its start; ``length`` m;
    ``normal``: unit vertex normals to the left; ``start_yaw``: the heading (rad) of the last
    segment, into vertex 0, where the car starts (the original's -(centerline[1] - centerline[0]));
    ``cones`` (m, 2) m, ``cone_type`` (m,): 1 on the right edge, walked against the driving
    direction from the start (GEOS's exterior ring), then 2 on the left edge, along it.
    """

    def __init__(self, centre):
        c = np.asarray(centre, dtype=np.float64)
        # the spline repeats its joints
        c = c[np.linalg.norm(np.roll(c, -1, 0) - c, axis=1) > 1e-9]
        seg = np.roll(c, -1, 0) - c
        self.centre, self.seg_length = c, np.linalg.norm(seg, axis=1)
        self.tangent = seg / self.seg_length[:, None]
        self.s = np.concatenate([[0.0], np.cumsum(self.seg_length[:-1])])
        self.length = float(self.seg_length.sum())
        mean = self.tangent + np.roll(self.tangent, 1, 0)
        self.normal = (np.stack([-mean[:, 1], mean[:, 0]], 1)
                       / np.linalg.norm(mean, axis=1)[:, None])
        self.start_yaw = math.atan2(seg[-1, 1], seg[-1, 0])
        right, left = (cone_walk(np.roll(self._edge(-CONE_OFFSET)[::-1], 1, 0)),
                       cone_walk(self._edge(CONE_OFFSET)))
        self.cones, self.cone_type = (np.vstack([right, left]),
                                      np.repeat([1, 2], [len(right), len(left)]))

    def _edge(self, offset):
        """The edge at signed offset (m, + left) without the points where it folds back inside a
        corner tighter than |offset| (a buffer's ring drops them too)."""
        edge = self.centre + offset * self.normal
        gap2 = ((edge[:, 0, None] - self.centre[:, 0]) ** 2
                + (edge[:, 1, None] - self.centre[:, 1]) ** 2).min(1)
        return edge[gap2 >= (0.999 * offset) ** 2]


def make_track(rng):
    """A random track drawn as the original's Generator.py draws it, redrawn until valid."""
    while True:
        n = int(rng.integers(10, 20, endpoint=True))
        hull = convex_hull(push_apart(rng.uniform(0.0, 1.0, (n, 2)) * SQUARE))
        line = catmull_rom(push_apart(make_non_convex(hull, rng)))
        if np.all(np.isfinite(line)) and not band_overlaps(line[:-1]):
            return Track(line[::-1])  # driven against the index order, so counter-clockwise


class CountryRoadEnv(gymnasium.Env):
    """Country Road (Section IV-B): drive fast along a random winding road seen through cones.

    ## Description
    Every reset draws a closed road (about 390-600 m, Fig. 3) as the original's generator does,
    driven counter-clockwise: cones 3.5 m either side of the centre line every 5 m, type 1 on the
    right (exterior) edge, type 2 on the left (interior). The car (`SimpleModel`): 700 kg,
    front-wheel drive, 60 kW, tyres that lose grip past their peak, 10 sub-steps per step, steering
    60 deg/s. Unlike the original, no GEOS: a numpy band test (stricter) and offset curves for the
    cone rows.

    ## Action Space
    `Box(-1, 1, (3,), float32)`; values outside are clipped, a wrong shape or a non-finite value
    raises ValueError. Pedal = clip(a / 1.8 + 0.5, 0, 1): a = 0 presses it half-way.

    | Num | Action   | Meaning                                                   |
    |-----|----------|-----------------------------------------------------------|
    | 0   | steer    | target angle a x pi/6 rad, + left                         |
    | 1   | throttle | pedal x 60 kW / max(front axle speed, 2 m/s), front axle  |
    | 2   | brake    | pedal x 7,500 N, half on each axle                        |

    ## Observation Space
    `Dict(state=Box((4,)), objects=Box((n_objects, 5)))`, float32, finite bounds (not clips).

    | key     | index | meaning                                                  | bound         |
    |---------|-------|----------------------------------------------------------|---------------|
    | state   | 0     | v_x (m/s, body frame) / 40.4546 (TOP_SPEED)              | +-1.5         |
    | state   | 1     | v_y (m/s, body frame, + left) / 40.4546                  | +-1.5         |
    | state   | 2     | yaw rate, rad/s (/ yaw_rate_scale if given)              | +-2 pi        |
    | state   | 3     | steering angle / (pi/6)                                  | +-1           |
    | objects | i, 0  | presence, exactly 1.0 or 0.0                             | {0, 1}        |
    | objects | i, 1  | cone x (m, ego frame, forward) / 60                      | (-0.25, 1)    |
    | objects | i, 2  | cone y (m, ego frame, left) / 60                         | (-7/12, 7/12) |
    | objects | i, 3  | 1 for type 1 (right edge); left_first: for the left edge | {0, 1}        |
    | objects | i, 4  | 1 for type 2 (left edge); left_first: for the right edge | {0, 1}        |

    v_x, v_y are taken at the start of the last sub-step; the state is zero at reset. Objects: each
    remaining cone with -15 < x < 60 and -35 < y < 35 m in the ego frame (origin: centre of mass)
    in the cone array's order (right edge, then left), then zero rows; over n_objects, the first
    (one warning).

    ## Rewards
    eq. (7): r = -0.2 x (cones hit this step) + 0.01 v_f, v_f (m/s) the world velocity along the
    centre line's chord over the next 0.5 m from the car's closest point. A cone is hit when its
    centre lies within 0.3 m of the car's 3.81 m x 1.48 m box at the end of the step; it is
    removed before the observation. A failing step gives exactly -1.

    ## Starting State
    At rest on the centre line's first point, facing along the road, steering straight. The car is
    `env.unwrapped.car` (a `SimpleModel`), the road `env.unwrapped.track` (a `Track`).

    ## Episode End
    Terminated (failure) when the centre of mass is more than 4 m from the centre line. Else
    truncated when the summed time reaches time_limit (step 600), or when the idle time (+dt on
    each step that moves the car less than idle_speed x dt, reset by any other) exceeds idle_time
    (the 51st idle step in a row). info, on reset and every step: `failure` (bool), `speed` (v_f,
    m/s), `cones_hit` (this episode), `progress` (m along the centre line, this episode).

    ## Arguments
    `CountryRoadEnv(render_mode=None, **keywords)` or `gymnasium.make("lffds/CountryRoad-v0")`; an
    unknown keyword raises TypeError, a bad value ValueError (a yaw_rate_scale below 1.85e-38
    rad/s too: the bound would be inf); `reset` takes no options. A step whose car state is not
    finite, or beyond float32 where observed (the explicit Euler sub-steps diverge for a dt far
    too long: dt=1e6), raises FloatingPointError naming dt.

    | keyword        | default | meaning                                                       |
    |----------------|---------|---------------------------------------------------------------|
    | render_mode    | None    | None, "rgb_array" (600 x 600 x 3 uint8) or "human" (a window) |
    | dt             | 0.1 s   | step, of 10 physics sub-steps                                 |
    | time_limit     | 60.0 s  | truncation                                                    |
    | idle_time      | 5.0 s   | truncation when idle for longer; None: never                  |
    | idle_speed     | 0.1 m/s | a step below it counts as idle                                |
    | n_objects      | 100     | rows of objects                                               |
    | yaw_rate_scale | None    | None: the yaw rate raw; a number (rad/s): divided by it       |
    | left_first     | False   | True: columns 3, 4 = (is_left, is_right)                      |
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}
    RENDER_SIZE, RENDER_SCALE = 600, 8.0  # px, px/m

    def __init__(self, render_mode=None, *, dt=0.1, time_limit=60.0, idle_time=5.0, idle_speed=0.1,
                 n_objects=100, yaw_rate_scale=None, left_first=False):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}: expected None or one of "
                             f"{self.metadata['render_modes']}")
        for name, value in dict(dt=dt, time_limit=time_limit, idle_time=idle_time,
                                idle_speed=idle_speed, yaw_rate_scale=yaw_rate_scale).items():
            if not ((value is None and name in ("idle_time", "yaw_rate_scale"))
                    or (isinstance(value, numbers.Real) and not isinstance(value, bool)
                        and 0 < value < math.inf)):
                raise ValueError(f"{name}={value!r}: expected a finite number > 0")
        if (isinstance(n_objects, bool) or not isinstance(n_objects, numbers.Integral)
                or n_objects < 1):
            raise ValueError(f"n_objects={n_objects!r}: expected an integer >= 1")
        if not isinstance(left_first, bool):
            raise ValueError(f"left_first={left_first!r}: expected True or False")
        if time_limit / dt > MAX_STEPS:
            raise ValueError(f"dt={dt!r}: expected at most {MAX_STEPS} steps in "
                             f"time_limit={time_limit!r}")
        if yaw_rate_scale is not None and not YAW_RATE_BOUND / yaw_rate_scale < FLOAT32_MAX:
            raise ValueError(f"yaw_rate_scale={yaw_rate_scale!r}: expected at least "
                             f"{YAW_RATE_BOUND / FLOAT32_MAX:.3g} rad/s, so that the yaw rate's "
                             "bound 2 pi / yaw_rate_scale stays a float32 number")
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": 1.0 / dt}
        self.dt, self.time_limit, self.idle_speed = float(dt), float(time_limit), float(idle_speed)
        self.idle_time = math.inf if idle_time is None else float(idle_time)
        self.n_objects, self.left_first = int(n_objects), left_first
        self.yaw_rate_scale = 1.0 if yaw_rate_scale is None else float(yaw_rate_scale)
        self.car = SimpleModel(self.dt / 10, 10)  # 10 sub-steps per step
        v, w, box = VELOCITY_BOUND, YAW_RATE_BOUND / self.yaw_rate_scale, gymnasium.spaces.Box
        low = [[0.0, VIEW_X[0] / VIEW_SCALE, VIEW_Y[0] / VIEW_SCALE, 0.0, 0.0]] * self.n_objects
        high = [[1.0, VIEW_X[1] / VIEW_SCALE, VIEW_Y[1] / VIEW_SCALE, 1.0, 1.0]] * self.n_objects
        self.action_space = box(-1.0, 1.0, (3,), np.float32)
        self.observation_space = gymnasium.spaces.Dict({
            "state": box(np.float32([-v, -v, -w, -1.0]), np.float32([v, v, w, 1.0]),
                         dtype=np.float32),
            "objects": box(np.float32(low), np.float32(high), dtype=np.float32)})
        self.track = self._window = self._clock = self._font = None
        self._warned_full = False

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if not (options is None or options == {}):
            raise ValueError(f"options={options!r}: CountryRoadEnv.reset accepts no options")
        track = self.track = make_track(self.np_random)
        self.car.reset(*track.centre[0], track.start_yaw)
        # types of columns 3, 4
        kind, (first, second) = track.cone_type, (2, 1) if self.left_first else (1, 2)
        self._cone_rows = np.stack([kind > 0, 0 * kind, 0 * kind, kind == first, kind == second],
                                   1).astype(np.float32)
        self.cone_alive = np.ones(len(track.cones), dtype=bool)
        self.time = self.idle = self.progress = 0.0
        self.cones_hit = 0
        self._arc = self._locate()[0]
        observation = self._observe()[0]
        if self.render_mode == "human":
            self.render()
        return observation, self._info(False, 0.0)

    def step(self, action):
        if self.track is None:
            raise RuntimeError("CountryRoadEnv.step() called before reset()")
        car, track = self.car, self.track
        x0, y0 = car.x, car.y
        car.step(*interpret(self._check_action(action)))
        # A dt too long for the car's explicit Euler sub-steps makes them diverge: stop at the
        # first state that is not finite, or beyond float32 where observed, before NaN or inf
        # reach the observation, the reward or math.cos (a sum is inf or NaN when a term is).
        if not (math.isfinite(car.x + car.y + car.yaw + car.vx_world + car.vy_world)
                and (abs(car.seen_vx) + abs(car.seen_vy)) / TOP_SPEED
                + abs(car.yaw_rate) / self.yaw_rate_scale < FLOAT32_MAX):
            raise FloatingPointError(
                f"CountryRoadEnv: the car's state left the finite float32 numbers in the step to "
                f"t = {self.time + self.dt:.6g} s (v_x {car.seen_vx:.3g} m/s, v_y "
                f"{car.seen_vy:.3g} m/s, yaw rate {car.yaw_rate:.3g} rad/s): likely "
                f"dt={self.dt!r} s is too long for its 10 explicit Euler sub-steps"
                + (f" (or yaw_rate_scale={self.yaw_rate_scale!r} rad/s too small)"
                   if self.yaw_rate_scale != 1.0 else ""))
        # a running sum, as the original's: step 600 reaches 60.0000000000006 s
        self.time += self.dt
        observation, hits = self._observe()
        arc, distance, nx, ny = self._locate()
        self.progress += (arc - self._arc + track.length / 2) % track.length - track.length / 2
        self._arc = arc
        speed = nx * car.vx_world + ny * car.vy_world  # v_f, m/s
        failure = distance > ROAD_HALF_WIDTH
        reward = -1.0 if failure else -K_CONE * hits + K_SPEED * speed  # eq. (7)
        self.idle = (self.idle + self.dt
                     if math.hypot(car.x - x0, car.y - y0) / self.dt < self.idle_speed else 0.0)
        truncated = not failure and (self.time >= self.time_limit or self.idle > self.idle_time)
        if self.render_mode == "human":
            self.render()
        return observation, reward, failure, truncated, self._info(failure, speed)

    def _check_action(self, action):
        a = np.asarray(action)
        if (a.shape != (3,) or a.dtype.kind not in "biuf"
                or not all(map(math.isfinite, a.tolist()))):
            raise ValueError(f"action={action!r}: expected 3 finite numbers "
                             "(steer, throttle, brake)")
        return [float(v) for v in a.tolist()]

    def _locate(self):
        """(arc length m, distance m, unit track direction x, y) at the car's closest centre-line
        point."""
        track = self.track
        rel = np.array([self.car.x, self.car.y]) - track.centre
        along = np.einsum("ij,ij->i", rel, track.tangent)
        t = np.clip(along, 0.0, track.seg_length)
        # squared distance to each segment
        d2 = np.einsum("ij,ij->i", rel, rel) - t * (2.0 * along - t)
        k = j = int(np.argmin(d2))
        ahead = t[k] + CHORD  # m past vertex j
        while ahead > track.seg_length[j]:
            ahead, j = ahead - track.seg_length[j], (j + 1) % len(t)
        nx, ny = (track.centre[j] + ahead * track.tangent[j] - track.centre[k]
                  - t[k] * track.tangent[k]).tolist()
        norm = math.hypot(nx, ny)
        return float(track.s[k] + t[k]), math.sqrt(max(float(d2[k]), 0.0)), nx / norm, ny / norm

    def _observe(self):
        """The observation after removing the cones the car's box touches, and their number."""
        car = self.car
        c, s = math.cos(car.yaw), math.sin(car.yaw)
        rel = self.track.cones - (car.x, car.y)
        ex, ey = rel @ (c, s), rel @ (-s, c)  # ego frame, m
        hit = self.cone_alive & ((np.maximum(np.abs(ex) - CAR_HALF_LENGTH, 0.0) ** 2
                                  + np.maximum(np.abs(ey) - CAR_HALF_WIDTH, 0.0) ** 2)
                                 < CONE_RADIUS ** 2)
        hits = int(np.count_nonzero(hit))
        self.cone_alive &= ~hit
        self.cones_hit += hits
        seen = np.flatnonzero(self.cone_alive & (ex > VIEW_X[0]) & (ex < VIEW_X[1])
                              & (ey > VIEW_Y[0]) & (ey < VIEW_Y[1]))
        if len(seen) > self.n_objects and not self._warned_full:
            self._warned_full = True
            warnings.warn(f"CountryRoadEnv: {len(seen)} cones seen, more than "
                          f"n_objects={self.n_objects}; keeping the first in array order",
                          stacklevel=3)
        seen = seen[:self.n_objects]
        objects = np.zeros((self.n_objects, 5), np.float32)
        objects[:len(seen)] = self._cone_rows[seen]
        objects[:len(seen), 1], objects[:len(seen), 2] = (ex[seen] / VIEW_SCALE,
                                                          ey[seen] / VIEW_SCALE)
        state = np.array([car.seen_vx / TOP_SPEED, car.seen_vy / TOP_SPEED,
                          car.yaw_rate / self.yaw_rate_scale, car.steer / STEER_MAX], np.float32)
        return {"state": state, "objects": objects}, hits

    def _info(self, failure, speed):
        return {"failure": failure, "speed": speed, "cones_hit": self.cones_hit,
                "progress": self.progress}

    def render(self):
        """Around the car, north up: grass, road, cones (type 1 blue, type 2 yellow), the car
        (red)."""
        if self.render_mode is None:
            gymnasium.logger.warn('CountryRoadEnv.render() called without a render_mode; pass '
                                  '"rgb_array" or "human"')
            return None
        import pygame
        car, track, size, scale = self.car, self.track, self.RENDER_SIZE, self.RENDER_SCALE

        def screen(xy):  # world points (..., 2) m -> pixels
            return np.stack([size / 2 + (xy[..., 0] - car.x) * scale,
                             size / 2 - (xy[..., 1] - car.y) * scale], -1)

        surface = pygame.Surface((size, size))
        surface.fill((70, 125, 60))
        centre = screen(track.centre).tolist()
        pygame.draw.lines(surface, (95, 95, 100), True, centre, round(2 * ROAD_HALF_WIDTH * scale))
        for xy in centre:  # round joins
            pygame.draw.circle(surface, (95, 95, 100), xy, ROAD_HALF_WIDTH * scale)
        for xy, kind in zip(screen(track.cones[self.cone_alive]).tolist(),
                            track.cone_type[self.cone_alive]):
            pygame.draw.circle(surface, (40, 90, 255) if kind == 1 else (255, 210, 0), xy,
                               CONE_RADIUS * scale)
        c, s = math.cos(car.yaw), math.sin(car.yaw)
        body = (np.array([[1.2, 0], [1, -1], [-1, -1], [-1, 1], [1, 1]])
                * (CAR_HALF_LENGTH, CAR_HALF_WIDTH))  # nosed
        pygame.draw.polygon(surface, (200, 30, 30),
                            screen(body @ [[c, s], [-s, c]] + (car.x, car.y)).tolist())
        if self._font is None:
            pygame.font.init()
            self._font = pygame.font.Font(None, 24)
        text = (f"{car.speed * 3.6:5.1f} km/h   progress {self.progress:5.0f} m   "
                f"cones hit {self.cones_hit}")
        surface.blit(self._font.render(text, True, (255, 255, 255)), (8, 8))
        if self.render_mode == "rgb_array":
            return np.transpose(pygame.surfarray.array3d(surface), (1, 0, 2))
        if self._window is None:
            pygame.display.init()
            pygame.display.set_caption("lffds Country Road")
            self._window = pygame.display.set_mode((size, size))
            self._clock = pygame.time.Clock()
        self._window.blit(surface, (0, 0))
        pygame.event.pump()
        pygame.display.flip()
        self._clock.tick(self.metadata["render_fps"])
        return None

    def close(self):
        if self._window is not None:
            import pygame
            pygame.display.quit()
            self._window = None


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point=CountryRoadEnv)


def play(max_steps=None):
    """Drive with the arrow keys: left/right steer, up throttle, down brake; Esc quits."""
    import pygame
    env = CountryRoadEnv(render_mode="human")
    env.reset()
    episode_return, steps = 0.0, 0
    while max_steps is None or steps < max_steps:
        if any(e.type == pygame.QUIT or getattr(e, "key", None) == pygame.K_ESCAPE
               for e in pygame.event.get()):
            break
        keys = pygame.key.get_pressed()
        action = [keys[pygame.K_LEFT] - keys[pygame.K_RIGHT], 2 * keys[pygame.K_UP] - 1,
                  2 * keys[pygame.K_DOWN] - 1]
        _, reward, terminated, truncated, info = env.step(action)
        episode_return, steps = episode_return + reward, steps + 1
        if terminated or truncated:
            print(f"return {episode_return:.2f}, {info['progress']:.0f} m, "
                  f"{info['cones_hit']} cones hit")
            env.reset()
            episode_return = 0.0
    env.close()


def bench(seconds=5.0, seed=0):
    """Uniform random actions, resets included, for at least seconds (s) of wall time.
    Returns (steps, episodes, wall time s, mean ms of 50 make_track calls)."""
    env, rng = CountryRoadEnv(), np.random.default_rng(seed)
    start = time.perf_counter()
    for _ in range(50):
        make_track(rng)
    track_ms = 20.0 * (time.perf_counter() - start)  # 1000 ms / 50 tracks
    env.reset(seed=seed)
    steps = episodes = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for action in rng.uniform(-1.0, 1.0, (1000, 3)):
            if any(env.step(action)[2:4]):
                env.reset()
                episodes += 1
        steps += 1000
    return steps, episodes, time.perf_counter() - start, track_ms


def plot_tracks(count, path, seed=0):
    """Save a grid of count random tracks (centre line, cones by type, start and direction) to
    path."""
    import matplotlib.pyplot as plt
    rng, columns = np.random.default_rng(seed), math.ceil(math.sqrt(count))
    rows = math.ceil(count / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 3.2 * rows), squeeze=False)
    for ax in axes.flat[count:]:
        ax.set_axis_off()
    for ax in axes.flat[:count]:
        track = make_track(rng)
        ax.set_axis_off()
        # centre line
        ax.plot(*np.vstack([track.centre, track.centre[:1]]).T, color="0.75", lw=0.6)
        for kind, colour in ((1, "tab:blue"), (2, "gold")):
            ax.scatter(*track.cones[track.cone_type == kind].T, s=2, color=colour)
        (x, y), yaw = track.centre[0], track.start_yaw
        ax.annotate("", (x + 25 * math.cos(yaw), y + 25 * math.sin(yaw)), (x, y),
                    arrowprops={"arrowstyle": "->", "color": "red"})
        ax.set_title(f"{track.length:.0f} m, {len(track.cones)} cones", fontsize=9)
        ax.set_aspect("equal")
    fig.tight_layout()
    picture = io.BytesIO()  # encoded in memory, then written whole or not at all
    try:
        fig.savefig(picture, format=os.path.splitext(path)[1][1:].lower() or "png", dpi=120)
    finally:
        plt.close(fig)
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "wb") as f:
        f.write(picture.getbuffer())
    os.replace(tmp, path)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", action="store_true",
                        help="time random actions, print steps per second")
    parser.add_argument("--seconds", type=float, default=5.0,
                        help="bench duration in s (default 5)")
    parser.add_argument("--tracks", type=int, metavar="N",
                        help="save a grid of N random tracks to --out")
    parser.add_argument("--out", default="tracks.png", help="picture file for --tracks")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the bench and the tracks (default 0)")
    args = parser.parse_args(argv)
    if not args.seconds > 0 or (args.tracks is not None and args.tracks < 1):
        parser.error(f"--seconds {args.seconds}, --tracks {args.tracks}: expected > 0 and >= 1")
    if args.bench:
        steps, episodes, wall, track_ms = bench(args.seconds, args.seed)
        print(f"{steps} steps, {episodes} episodes in {wall:.2f} s; make_track {track_ms:.1f} ms")
        print(f"bench: steps_per_s={steps / wall:.0f}")
    elif args.tracks is not None:
        plot_tracks(args.tracks, args.out, args.seed)
        print(f"saved {args.tracks} tracks to {args.out}")
    else:
        play()


if __name__ == "__main__":
    main()
