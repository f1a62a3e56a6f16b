"""Country Road: the paper's winding-road driving task (Section IV-B, eq. (7), Fig. 3).

A gymnasium environment, numpy only: a random closed road marked by cones, a dynamic
single-track car with Dugoff tyres and the circle of forces, and the reward of eq. (7).
Importing it registers ``lffds/CountryRoad-v0``.

    python countryroad.py                         # drive with the arrow keys (Esc quits)
    python countryroad.py --bench                 # prints, last, "bench: steps_per_s=N"
    python countryroad.py --tracks 9 --out tracks.png   # a grid of random tracks, like Fig. 3
"""

import argparse
import math
import time
import warnings

import gymnasium
import numpy as np
from gymnasium import spaces


# ---------------------------------------------------------------------------------------------
# The car: dynamic single-track model, Dugoff tyres, front-wheel drive
# ---------------------------------------------------------------------------------------------

def dugoff(wheel_speed, u, v_lat, c_sigma, c_alpha, f_max, f_z):
    """Tyre force (longitudinal, lateral) in N, wheel frame, of one axle.

    wheel_speed = W r and u, v_lat (the axle's velocity in the wheel frame) are in m/s;
    c_sigma, c_alpha are stiffnesses per unit of normal load f_z (N); f_max = mu f_z (N).
    The circle of forces: the combined force never exceeds f_max.
    """
    reference = max(abs(wheel_speed), abs(u))
    slip = (wheel_speed - u) / reference if reference > 1e-6 else 0.0  # 0/0 at rest: no slip
    load = f_z / (1.0 + abs(slip))
    fx = c_sigma * slip * load
    fy = -c_alpha * v_lat / (abs(u) + 1e-3) * load  # tan(alpha), finite at u = 0
    demand = math.sqrt(fx * fx + fy * fy)
    if 2.0 * demand > f_max:  # lambda < 1: the tyre slides, scale onto the friction circle
        lam = f_max / (2.0 * demand)
        scale = (2.0 - lam) * lam
        return fx * scale, fy * scale
    return fx, fy


def _spin(omega, d_omega, d_brake):
    """Axle speed (rad/s) after a torque step d_omega and a brake step d_brake >= 0 (rad/s).

    The brake (and rolling resistance) always acts against the rotation; it can stop the
    wheel but never reverse it, and it holds a stopped wheel up to its full torque.
    """
    if omega > 0.0:
        omega += d_omega - d_brake
        return omega if omega > 0.0 else 0.0
    if omega < 0.0:
        omega += d_omega + d_brake
        return omega if omega < 0.0 else 0.0
    if d_omega > d_brake:
        return d_omega - d_brake
    if d_omega < -d_brake:
        return d_omega + d_brake
    return 0.0


class Car:
    """Dynamic single-track ("bicycle") model with Dugoff tyres and front-wheel drive.

    State (world frame right-handed, body frame x forward, y left):
    x, y (m), yaw (rad), vx, vy (m/s, body frame), yaw_rate (rad/s), steer (rad),
    omega_front, omega_rear (axle angular speeds, rad/s). ``speed`` is vx: signed, along
    the heading. The centre of mass is the reference point, in the middle of the wheelbase.

    ``step(steer_target, throttle, brake)`` advances one action: ``substeps`` sub-steps of
    ``dt`` seconds; steer_target in rad (clipped to +-steer_max), pedals in [0, 1].
    The constants (``Car.defaults``) are the original implementation's.
    """

    defaults = {
        "mass": 750.0,               # kg
        "yaw_inertia": 812.0,        # kg m^2
        "wheelbase": 2.4,            # m, centre of mass in the middle
        "wheel_radius": 0.3,         # m
        "axle_inertia": 2.0,         # kg m^2, each axle
        "engine_power": 60e3,        # W
        "engine_torque": 1200.0,     # N m, the torque limit at low wheel speed
        "brake_torque": 3000.0,      # N m at full pedal, shared 50/50 front/rear
        "mu_front": 1.05,            # friction coefficient
        "mu_rear": 1.05,
        "c_sigma_front": 10.0,       # longitudinal stiffness per unit of normal load
        "c_sigma_rear": 12.0,
        "c_alpha_front": 10.0,       # cornering stiffness per unit of normal load, 1/rad
        "c_alpha_rear": 12.0,
        "rolling_resistance": 0.015,  # C_r
        "drag_area": 0.86,           # A Cd rho, kg/m
        "gravity": 9.81,             # m/s^2
        "steer_max": 0.52,           # rad
        "steer_rate": math.radians(60.0),  # rad/s
        "dt": 0.005,                 # s per sub-step
        "substeps": 20,              # sub-steps per action
    }

    def __init__(self, **constants):
        unknown = sorted(set(constants) - set(self.defaults))
        if unknown:
            raise TypeError(f"Car got unknown constant(s) {unknown}; known: {sorted(self.defaults)}")
        for name, value in {**self.defaults, **constants}.items():
            setattr(self, name, value)
        self.f_z = self.mass * self.gravity / 2.0  # N per axle, centre of mass in the middle
        self.top_speed = (2.0 * self.engine_power / self.drag_area) ** (1.0 / 3.0)  # m/s: P = (A Cd rho / 2) v^3
        self.tyre_forces = (0.0, 0.0, 0.0, 0.0)  # N: front x, y (wheel frame), rear x, y, last sub-step
        self.reset()

    def reset(self, x=0.0, y=0.0, yaw=0.0, speed=0.0):
        """Place the car at a pose (m, m, rad), moving straight at ``speed`` (m/s), wheels rolling freely."""
        self.x, self.y, self.yaw = float(x), float(y), float(yaw)
        self.vx, self.vy, self.yaw_rate, self.steer = float(speed), 0.0, 0.0, 0.0
        self.omega_front = self.omega_rear = float(speed) / self.wheel_radius

    @property
    def speed(self):
        """Velocity along the heading, m/s (negative when rolling backwards)."""
        return self.vx

    def step(self, steer_target, throttle, brake):
        """Advance one action; steer_target in rad, throttle and brake pedals in [0, 1]."""
        r, half_l, fz, dt = self.wheel_radius, self.wheelbase / 2.0, self.f_z, self.dt
        dt_j, dt_m, dt_i = dt / self.axle_inertia, dt / self.mass, dt / self.yaw_inertia
        fmax_f, fmax_r = self.mu_front * fz, self.mu_rear * fz
        cs_f, cs_r, ca_f, ca_r = self.c_sigma_front, self.c_sigma_rear, self.c_alpha_front, self.c_alpha_rear
        drag = self.drag_area / 2.0
        torque_max, power = throttle * self.engine_torque, throttle * self.engine_power
        d_brake = dt_j * (brake * self.brake_torque * 0.5 + self.rolling_resistance * fz * r)
        max_turn = self.steer_rate * dt
        target = min(self.steer_max, max(-self.steer_max, steer_target))
        x, y, yaw, vx, vy, w = self.x, self.y, self.yaw, self.vx, self.vy, self.yaw_rate
        delta, om_f, om_r = self.steer, self.omega_front, self.omega_rear
        cos_yaw, sin_yaw = math.cos(yaw), math.sin(yaw)
        for _ in range(self.substeps):
            # axle velocities in the wheel frames; the front wheel is turned by delta
            c, s = math.cos(delta), math.sin(delta)
            v_front = vy + w * half_l
            fxf, fyf = dugoff(om_f * r, vx * c + v_front * s, v_front * c - vx * s, cs_f, ca_f, fmax_f, fz)
            fxr, fyr = dugoff(om_r * r, vx, vy - w * half_l, cs_r, ca_r, fmax_r, fz)
            # front-wheel drive: torque limit at low speed, power limit above
            drive = torque_max if abs(om_f) * torque_max <= power else power / abs(om_f)
            om_f = _spin(om_f, dt_j * (drive - fxf * r), d_brake)
            om_r = _spin(om_r, -dt_j * fxr * r, d_brake)
            # body forces: front tyre force turned back by +delta, drag per body component
            fx = fxf * c - fyf * s + fxr - drag * vx * abs(vx)
            fy = fxf * s + fyf * c + fyr - drag * vy * abs(vy)
            # semi-implicit Euler: the velocity is integrated in the world frame (so the body
            # rotating under it needs no Coriolis term), then yaw and position use the new values
            v_world_x = vx * cos_yaw - vy * sin_yaw + dt_m * (fx * cos_yaw - fy * sin_yaw)
            v_world_y = vx * sin_yaw + vy * cos_yaw + dt_m * (fx * sin_yaw + fy * cos_yaw)
            w += dt_i * (fxf * s + fyf * c - fyr) * half_l
            yaw += dt * w
            x += dt * v_world_x
            y += dt * v_world_y
            cos_yaw, sin_yaw = math.cos(yaw), math.sin(yaw)
            vx = v_world_x * cos_yaw + v_world_y * sin_yaw
            vy = v_world_y * cos_yaw - v_world_x * sin_yaw
            if vx * vx + vy * vy < 0.01 and abs(w) < 0.05 and om_f == 0.0 and om_r == 0.0:
                vx = vy = w = 0.0  # held by the brakes: no creeping from round-off
            # the forces above used the angle at the start of the sub-step
            delta += min(max_turn, max(-max_turn, target - delta))
        self.x, self.y, self.yaw, self.vx, self.vy, self.yaw_rate = x, y, yaw, vx, vy, w
        self.steer, self.omega_front, self.omega_rear = delta, om_f, om_r
        self.tyre_forces = (fxf, fyf, fxr, fyr)


# ---------------------------------------------------------------------------------------------
# The track: a random closed loop (Fig. 3) with cones on both edges
# ---------------------------------------------------------------------------------------------

def _push_apart(points, min_distance, iterations=50):
    """Move points (n, 2) apart until no two are closer than min_distance (m); None if stuck."""
    target = 1.05 * min_distance  # overshoot a little, or pairs would creep up to the limit forever
    for _ in range(iterations):
        diff = points[:, None, :] - points[None, :, :]
        dist = np.sqrt((diff ** 2).sum(-1))
        np.fill_diagonal(dist, target)
        close = dist < min_distance
        if not close.any():
            return points
        push = np.where(close, (target - dist) / (2.0 * np.maximum(dist, 1e-9)), 0.0)
        points = points + (diff * push[..., None]).sum(1)
    return None


def _convex_hull(points):
    """Counter-clockwise convex hull (Andrew's monotone chain) of a few points (n, 2)."""
    pts = sorted(map(tuple, points))

    def half(seq):
        chain = []
        for p in seq:
            while len(chain) >= 2 and ((chain[-1][0] - chain[-2][0]) * (p[1] - chain[-2][1])
                                       - (chain[-1][1] - chain[-2][1]) * (p[0] - chain[-2][0])) <= 0:
                chain.pop()
            chain.append(p)
        return chain[:-1]

    return np.array(half(pts) + half(pts[::-1]))


def _catmull_rom(loop, samples):
    """Closed centripetal Catmull-Rom spline (alpha = 0.5) through loop (n, 2), samples per segment."""
    p0, p1, p2, p3 = np.roll(loop, 1, 0), loop, np.roll(loop, -1, 0), np.roll(loop, -2, 0)
    # knot intervals |P_i+1 - P_i|^alpha, alpha = 0.5; t1 = 0 at P1
    d01 = np.linalg.norm(p1 - p0, axis=1) ** 0.5
    d12 = np.linalg.norm(p2 - p1, axis=1) ** 0.5
    d23 = np.linalg.norm(p3 - p2, axis=1) ** 0.5
    t0, t1, t2, t3 = -d01[:, None, None], 0.0, d12[:, None, None], (d12 + d23)[:, None, None]
    t = d12[:, None, None] * np.linspace(0.0, 1.0, samples, endpoint=False)[None, :, None]
    p0, p1, p2, p3 = p0[:, None], p1[:, None], p2[:, None], p3[:, None]
    a1 = ((t1 - t) * p0 + (t - t0) * p1) / (t1 - t0)  # Barry-Goldman pyramid
    a2 = ((t2 - t) * p1 + (t - t1) * p2) / (t2 - t1)
    a3 = ((t3 - t) * p2 + (t - t2) * p3) / (t3 - t2)
    b1 = ((t2 - t) * a1 + (t - t0) * a2) / (t2 - t0)
    b2 = ((t3 - t) * a2 + (t - t1) * a3) / (t3 - t1)
    return (((t2 - t) * b1 + (t - t1) * b2) / (t2 - t1)).reshape(-1, 2)


def _resample(loop, spacing):
    """The closed polyline loop (n, 2) at points evenly spaced by about spacing (m) along it."""
    closed = np.vstack([loop, loop[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    n = max(8, int(round(s[-1] / spacing)))
    s_new = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.stack([np.interp(s_new, s, closed[:, 0]), np.interp(s_new, s, closed[:, 1])], 1)


def _close_pairs(points, distance):
    """Index pairs i < j of points (n, 2) closer than distance (m).

    Sweep and prune: with the points sorted by x, only those less than distance apart in x
    are compared, a few per cent of all pairs on a track.
    """
    n = len(points)
    order = np.argsort(points[:, 0], kind="stable")
    xs, ys = points[order, 0], points[order, 1]
    count = np.searchsorted(xs, xs + distance) - np.arange(1, n + 1)  # followers within distance in x
    first = np.repeat(np.arange(n), count)
    second = first + 1 + np.arange(len(first)) - np.repeat(np.cumsum(count) - count, count)
    close = (xs[second] - xs[first]) ** 2 + (ys[second] - ys[first]) ** 2 < distance * distance
    i, j = order[first[close]], order[second[close]]
    return np.minimum(i, j), np.maximum(i, j)


def self_intersects(loop):
    """True if the closed polyline loop (n, 2) crosses itself (two non-adjacent segments intersect)."""
    n = len(loop)
    seg = np.roll(loop, -1, 0) - loop
    # broad phase: segments that intersect start within two segment lengths of each other
    i, j = _close_pairs(loop, 2.0 * np.sqrt((seg ** 2).sum(1).max()))
    keep = (j - i > 1) & (j - i != n - 1)  # neighbours share a point
    i, j = i[keep], j[keep]

    def side(p, d, q):  # sign of the turn from segment (p, p + d) to the point q
        return d[:, 0] * (q[:, 1] - p[:, 1]) - d[:, 1] * (q[:, 0] - p[:, 0])

    a, da, b, db = loop[i], seg[i], loop[j], seg[j]
    return bool(np.any((side(a, da, b) * side(a, da, b + db) < 0) & (side(b, db, a) * side(b, db, a + da) < 0)))


def band_overlaps(loop, half_width):
    """True if the road band of half_width (m) around the closed centre line loop (n, 2) overlaps itself.

    Two stretches of road overlap when points farther apart along the road than half a circle
    of radius half_width (pi half_width, so a U-turn of exactly that radius still passes) lie
    closer than 2 half_width. Corners sharper than that radius are allowed: there the inner
    edge of the road is where the two stretches meet, as on the original's tracks.
    """
    step = np.sqrt(((np.roll(loop, -1, 0) - loop) ** 2).sum(1))
    s = np.concatenate([[0.0], np.cumsum(step[:-1])])
    i, j = _close_pairs(loop, 2.0 * half_width)
    along = s[j] - s[i]
    along = np.minimum(along, step.sum() - along)
    return bool(np.any(along > math.pi * half_width))


def _random_loop(rng, points=(10, 20), square=155.0, min_distance=15.0, displacement=20.0, samples=20):
    """One candidate centre line, made like the original's; None when the points cannot be spread.

    10-20 points in a square, spread 15 m apart; their convex hull with a displaced point
    inserted on every edge, spread again; a closed centripetal Catmull-Rom spline through them.
    The square is 155 m, not the original's 150 m: that puts the median length at its 500 m.
    """
    p = _push_apart(rng.uniform(0.0, square, (int(rng.integers(points[0], points[1] + 1)), 2)), min_distance)
    if p is None:
        return None
    hull = _convex_hull(p)
    edge = np.roll(hull, -1, 0) - hull
    normal = np.stack([-edge[:, 1], edge[:, 0]], 1) / np.linalg.norm(edge, axis=1)[:, None]
    k = len(hull)
    middle = hull + rng.uniform(0.25, 0.75, (k, 1)) * edge + rng.uniform(-displacement, displacement, (k, 1)) * normal
    loop = _push_apart(np.stack([hull, middle], 1).reshape(-1, 2), min_distance)
    if loop is None:
        return None
    return _catmull_rom(loop, samples)


def _fallback_loop(rng, length=500.0):
    """A wavy, star-shaped loop r(theta) = R (1 + a sin(k theta + phi)) of the given length (m).

    Always valid: with a <= 0.2 and k <= 4 it bends no tighter than about R / 4.6 (17 m).
    """
    theta = np.linspace(0.0, 2.0 * np.pi, 400, endpoint=False)
    radius = 1.0 + rng.uniform(0.1, 0.2) * np.sin(int(rng.integers(2, 5)) * theta + rng.uniform(0.0, 2.0 * np.pi))
    loop = np.stack([radius * np.cos(theta), radius * np.sin(theta)], 1)
    return loop * (length / np.linalg.norm(np.roll(loop, -1, 0) - loop, axis=1).sum())


class Track:
    """A closed road: centre line, its unit tangents and arc lengths, and the cones on its edges.

    ``centre`` (n, 2) m, evenly spaced, in driving order; ``tangent`` (n, 2) the unit direction
    of the segment from point i to i + 1; ``seg_length`` (n,) m; ``s`` (n,) arc length at each
    point (m); ``length`` (m); ``normal`` (n, 2) unit vertex normals to the left;
    ``cones`` (m, 2) m; ``cone_left`` (m,) bool, True on the left edge in the driving
    direction; ``attempts`` the candidates drawn, ``fallback`` True if none was accepted.
    """

    def __init__(self, centre, cone_offset, cone_spacing, attempts=1, fallback=False):
        self.centre = np.ascontiguousarray(centre, dtype=np.float64)
        seg = np.roll(self.centre, -1, 0) - self.centre
        self.seg_length = np.linalg.norm(seg, axis=1)
        self.tangent = seg / self.seg_length[:, None]
        self.s = np.concatenate([[0.0], np.cumsum(self.seg_length[:-1])])
        self.length = float(self.seg_length.sum())
        self.attempts, self.fallback = attempts, fallback
        mean = self.tangent + np.roll(self.tangent, 1, 0)  # both segments at a vertex
        mean /= np.linalg.norm(mean, axis=1)[:, None]
        self.normal = np.stack([-mean[:, 1], mean[:, 0]], 1)
        left = self._edge(cone_offset, cone_spacing)
        right = self._edge(-cone_offset, cone_spacing)
        self.cones = np.vstack([left, right])
        self.cone_left = np.arange(len(self.cones)) < len(left)

    def _edge(self, offset, spacing):
        """Points every ``spacing`` m along the edge at signed ``offset`` (m, + left) of the centre line.

        Inside a corner tighter than |offset| the offset curve folds back into the road; those
        points lie closer than |offset| to a nearby stretch of the centre line and are dropped,
        so the edge follows the boundary of the road where the two stretches meet.
        """
        edge = self.centre + offset * self.normal
        n = len(edge)
        reach = int(math.ceil(math.pi * abs(offset) / self.seg_length.min())) + 1
        window = (np.arange(n)[:, None] + np.arange(-reach, reach + 1)[None, :]) % n
        near_x, near_y = self.centre[window, 0], self.centre[window, 1]
        dist2 = ((edge[:, 0, None] - near_x) ** 2 + (edge[:, 1, None] - near_y) ** 2).min(1)
        return _resample(edge[dist2 >= (0.999 * offset) ** 2], spacing)

    def edges(self, half_width):
        """Left and right road edges (n, 2) at half_width (m) from the centre line, for drawing."""
        return self.centre + half_width * self.normal, self.centre - half_width * self.normal


def make_track(rng, road_width=8.0, cone_width=7.0, cone_spacing=5.0, retries=30, length=(390.0, 600.0), spacing=1.0):
    """A random closed track (about 500 m, tight and winding) driven in a random direction.

    Candidates are drawn like the original's and rejected if their length (m) is outside
    ``length`` (the original's range), the centre line crosses itself or the road band
    (road_width, m) overlaps itself; after ``retries`` rejections a wavy loop that is always
    valid is used, so this never hangs. Cones every cone_spacing (m) on both edges,
    cone_width (m) apart; the centre line is sampled every ``spacing`` m.
    """
    centre, attempts = None, 0
    while centre is None and attempts < retries:
        attempts += 1
        loop = _random_loop(rng)
        if loop is not None:
            candidate = _resample(loop, spacing)
            size = np.linalg.norm(np.roll(candidate, -1, 0) - candidate, axis=1).sum()
            if (length[0] <= size <= length[1] and not band_overlaps(candidate, road_width / 2.0)
                    and not self_intersects(candidate)):
                centre = candidate
    fallback = centre is None
    if fallback:
        centre = _resample(_fallback_loop(rng), spacing)
    if rng.random() < 0.5:
        centre = centre[::-1]
    return Track(centre, cone_width / 2.0, cone_spacing, attempts=attempts, fallback=fallback)


# ---------------------------------------------------------------------------------------------
# The environment
# ---------------------------------------------------------------------------------------------

class CountryRoadEnv(gymnasium.Env):
    """Country Road (Section IV-B of the paper): drive as far as possible along a random winding road.

    Every reset draws a new closed track (about 500 m, 8 m wide, Fig. 3) with cones every
    5 m on both edges, driven in a random direction. The car is a dynamic single-track model
    with Dugoff tyres and the circle of forces (``Car``), front-wheel drive, 20 sub-steps of
    5 ms per 0.1 s action, so it can understeer, oversteer, spin and skid. The road edge is
    seen only through the cones.

    Action: ``Box(-1, 1, (3,), float32)``, values outside [-1, 1] are clipped; a wrong shape
    or a non-finite value raises ValueError.

    | index | meaning  | mapping                                                              |
    |-------|----------|----------------------------------------------------------------------|
    | 0     | steer    | target angle = a x steer_max (0.52 rad), + left; reached at 60 deg/s |
    | 1     | throttle | pedal = clip(a / 1.8 + 0.5, 0, 1): a dead zone at both ends          |
    | 2     | brake    | pedal = clip(a / 1.8 + 0.5, 0, 1); full pedal = 3,000 N m            |

    Observation: ``Dict(state=Box(-1, 1, (4,)), objects=Box(-1, 1, (100, 5)))``, float32
    (finite bounds: gymnasium's checker warns about infinite ones).

    | state | meaning                                | unit  | divided by                                   |
    |-------|----------------------------------------|-------|----------------------------------------------|
    | 0     | v_x, body frame (forward)              | m/s   | top speed (2 P / A Cd rho)^(1/3) = 51.9 m/s  |
    | 1     | v_y, body frame (left)                 | m/s   | the same                                     |
    | 2     | yaw rate, counter-clockwise +          | rad/s | pi rad/s (``yaw_rate_scale``)                |
    | 3     | steering angle, + left                 | rad   | steer_max = 0.52 rad                         |

    The yaw-rate bound: steady cornering stays below sqrt(mu g tan(steer_max) / L) = 1.57
    rad/s and a slide at full lock below 3 rad/s; pi rad/s covers both. The state is clipped
    to [-1, 1], so the yaw rate saturates only in a full spin (3.5-4.2 rad/s at 30-40 m/s),
    when the car is lost anyway. ``objects`` has one row per cone in the ego-frame box
    x in (-15, 45) m, y in (-30, 30) m (x forward, y left):
    (presence = 1.0, x / 45, y / 45, is_left, is_right), nearest first (stable order), then
    all-zero rows. With more than 100 cones in view the nearest 100 are kept (warned once).
    is_left marks the left edge in the driving direction, on every track and direction.

    Reward, eq. (7): r = -1[fail] - 0.2 x (cones hit this step) + 0.01 n_track . v_ego, with
    n_track the unit direction of the track at the closest centre-line point and v_ego the
    car's velocity (m/s). On the failing step the reward is exactly -1. A cone is hit when it
    lies within cone_radius of the box the car body swept during the step (rotation ignored);
    a hit cone disappears and counts once.

    Start: at rest on the first centre-line point, facing along the track, steering straight.
    ``reset(options={"track": Track(...)})`` drives a given track instead of a random one.

    Episode end: terminated when the car's reference point (centre of mass) is more than
    road_width / 2 = 4 m from the centre line (failure); truncated after time_limit = 60 s
    (600 steps), or after idle_time = 5 s in a row below idle_speed = 0.1 m/s, as the
    original did (``idle_time=None`` turns that off).

    info (every step and reset): ``failure`` (bool, left the road this step), ``speed``
    (m/s, velocity along the track direction), ``cones_hit`` (this episode), ``progress``
    (m along the centre line this episode, negative backwards).

    Keywords (``CountryRoadEnv.defaults``, units in its comments): the episode (time_limit,
    idle_time, idle_speed), the road (road_width, cone_width, cone_spacing, cone_radius,
    track_retries), the car body (car_length, car_width), the sensor (view_front, view_back,
    view_side, max_objects), rendering (render_size, render_scale) and every physics constant
    of ``Car.defaults``. An unknown keyword raises TypeError, a bad value ValueError.

    ``env.unwrapped.car`` is the ``Car`` (x, y, yaw, vx, vy, yaw_rate, steer, omega_front,
    omega_rear, speed); ``env.unwrapped.track`` the ``Track``. Render modes: ``rgb_array``
    (H x W x 3 uint8, following the car, north up) and ``human`` (a window).
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}
    yaw_rate_scale = math.pi  # rad/s, the yaw-rate normalisation bound (see above)

    defaults = {
        "time_limit": 60.0,      # s, then truncated
        "idle_time": 5.0,        # s in a row below idle_speed, then truncated; None: never
        "idle_speed": 0.1,       # m/s
        "road_width": 8.0,       # m; failure beyond half of it from the centre line
        "cone_width": 7.0,       # m between the two rows of cones
        "cone_spacing": 5.0,     # m between cones along each edge
        "cone_radius": 0.15,     # m, for hits
        "track_retries": 30,     # candidate tracks drawn before the always-valid fallback
        "car_length": 3.6,       # m, body, for hits and drawing
        "car_width": 1.6,        # m
        "view_front": 45.0,      # m ahead of the reference point: cones seen up to here
        "view_back": 15.0,       # m behind
        "view_side": 30.0,       # m to either side
        "max_objects": 100,      # rows of the objects array
        "render_size": 600,      # px, square picture
        "render_scale": 8.0,     # px/m
        **Car.defaults,
    }
    _integers = {"track_retries": 0, "max_objects": 1, "render_size": 16, "substeps": 1}  # and their minimum
    _may_be_zero = {"view_back", "cone_radius", "rolling_resistance"}

    def __init__(self, render_mode=None, **overrides):
        unknown = sorted(set(overrides) - set(self.defaults))
        if unknown:
            raise TypeError(f"CountryRoadEnv got unknown keyword(s) {unknown}; known: {sorted(self.defaults)}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}; accepted: None, {self.metadata['render_modes']}")
        self.config = {**self.defaults, **overrides}
        for name, value in self.config.items():
            self._check(name, value)
        cfg = self.config
        self.render_mode = render_mode
        self.car = Car(**{name: cfg[name] for name in Car.defaults})
        self.track = None
        self.step_dt = self.car.dt * self.car.substeps  # s per action
        self.max_steps = int(round(cfg["time_limit"] / self.step_dt))
        self.idle_steps = None if cfg["idle_time"] is None else int(round(cfg["idle_time"] / self.step_dt))
        # normalisation bounds: the largest observable values
        self.position_scale = max(cfg["view_front"], cfg["view_back"], cfg["view_side"])  # m
        n = cfg["max_objects"]
        self.action_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
        self.observation_space = spaces.Dict({
            "state": spaces.Box(-1.0, 1.0, (4,), np.float32),
            "objects": spaces.Box(-1.0, 1.0, (n, 5), np.float32),  # positions / position_scale
        })
        self._warned_full = False
        self._screen = self._window_surface = self._clock = self._font = None

    def _check(self, name, value):
        """Raise ValueError unless value is acceptable for keyword name."""
        if name == "idle_time" and value is None:
            return
        if name in self._integers:
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < self._integers[name]:
                raise ValueError(f"{name}={value!r}; expected an integer >= {self._integers[name]}")
            return
        number = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
        if not number or not math.isfinite(value):
            raise ValueError(f"{name}={value!r}; expected a finite number" + (" or None" if name == "idle_time" else ""))
        if value < 0 or (value == 0 and name not in self._may_be_zero):
            raise ValueError(f"{name}={value!r}; expected a number {'>=' if name in self._may_be_zero else '>'} 0")

    # --- episode ---------------------------------------------------------------------------

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        cfg = self.config
        track = (options or {}).get("track")
        if track is None:
            track = make_track(self.np_random, cfg["road_width"], cfg["cone_width"], cfg["cone_spacing"],
                               cfg["track_retries"])
        elif not isinstance(track, Track):
            raise ValueError(f"options['track'] must be a Track, got {type(track).__name__}")
        self.track = track
        start, direction = track.centre[0], track.tangent[0]
        self.car.reset(start[0], start[1], math.atan2(direction[1], direction[0]))
        self._cx, self._cy = track.centre[:, 0].copy(), track.centre[:, 1].copy()
        self._tx, self._ty = track.tangent[:, 0].copy(), track.tangent[:, 1].copy()
        self._cone_x, self._cone_y = track.cones[:, 0].copy(), track.cones[:, 1].copy()
        self._cone_flags = np.stack([track.cone_left, ~track.cone_left], 1).astype(np.float32)
        self.cone_alive = np.ones(len(track.cones), dtype=bool)
        # segments around the last closest one searched each step: 1.5 x the top speed's reach
        half = int(math.ceil(1.5 * self.car.top_speed * self.step_dt / track.seg_length.min())) + 2
        half = min(half, len(track.centre) // 2)
        self._search = np.arange(-half, half + 1)
        self._index, self._arc = 0, 0.0
        self.progress, self.cones_hit, self.steps, self._idle = 0.0, 0, 0, 0
        observation = self._observe(*self._ego_cones())
        if self.render_mode == "human":
            self.render()
        return observation, {"failure": False, "speed": 0.0, "cones_hit": 0, "progress": 0.0}

    def step(self, action):
        if self.track is None:
            raise RuntimeError("CountryRoadEnv.step() called before reset()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (3,):
            raise ValueError(f"action must have shape (3,) (steer, throttle, brake); got shape {a.shape}: {action!r}")
        steer, throttle, brake = a.tolist()
        if not (math.isfinite(steer) and math.isfinite(throttle) and math.isfinite(brake)):
            raise ValueError(f"action must be finite; got {action!r}")
        car = self.car
        x0, y0 = car.x, car.y
        car.step(min(1.0, max(-1.0, steer)) * car.steer_max,
                 min(1.0, max(0.0, throttle / 1.8 + 0.5)),  # pedal mapping with dead zones
                 min(1.0, max(0.0, brake / 1.8 + 0.5)))
        self.steps += 1

        ex, ey = self._ego_cones()
        hits = self._hit_cones(ex, ey, x0 - car.x, y0 - car.y)
        distance, direction_x, direction_y = self._locate()
        failure = distance > self.config["road_width"] / 2.0
        cos_yaw, sin_yaw = math.cos(car.yaw), math.sin(car.yaw)
        speed = (direction_x * (car.vx * cos_yaw - car.vy * sin_yaw)
                 + direction_y * (car.vx * sin_yaw + car.vy * cos_yaw))  # n_track . v_ego, m/s
        reward = -1.0 if failure else -0.2 * hits + 0.01 * speed  # eq. (7)

        self._idle = self._idle + 1 if math.hypot(car.vx, car.vy) < self.config["idle_speed"] else 0
        truncated = not failure and (self.steps >= self.max_steps
                                     or (self.idle_steps is not None and self._idle >= self.idle_steps))
        observation = self._observe(ex, ey)
        if self.render_mode == "human":
            self.render()
        info = {"failure": failure, "speed": speed, "cones_hit": self.cones_hit, "progress": self.progress}
        return observation, reward, failure, truncated, info

    # --- geometry --------------------------------------------------------------------------

    def _ego_cones(self):
        """All cones in the ego frame (x forward, y left), m."""
        car = self.car
        c, s = math.cos(car.yaw), math.sin(car.yaw)
        dx, dy = self._cone_x - car.x, self._cone_y - car.y
        return dx * c + dy * s, dy * c - dx * s

    def _hit_cones(self, ex, ey, back_x, back_y):
        """Remove and count the cones the body touched while moving from (x - back_x, y - back_y) to here."""
        cfg = self.config
        c, s = math.cos(self.car.yaw), math.sin(self.car.yaw)
        bx, by = back_x * c + back_y * s, back_y * c - back_x * s  # previous position, ego frame, m
        reach_x = cfg["car_length"] / 2.0 + cfg["cone_radius"]
        reach_y = cfg["car_width"] / 2.0 + cfg["cone_radius"]
        hit = (self.cone_alive & (ex > min(0.0, bx) - reach_x) & (ex < max(0.0, bx) + reach_x)
               & (ey > min(0.0, by) - reach_y) & (ey < max(0.0, by) + reach_y))
        hits = int(np.count_nonzero(hit))
        if hits:
            self.cone_alive &= ~hit
            self.cones_hit += hits
        return hits

    def _locate(self):
        """Distance (m) to the centre line and its direction at the closest point; updates progress.

        A local search around the previous closest segment; the whole line is searched when
        the car seems off the road or the best segment lies at the edge of the searched ones.
        """
        n = len(self._cx)
        index = (self._index + self._search) % n
        best, t, dist2 = self._project(index)
        if dist2 > (self.config["road_width"] / 2.0) ** 2 or best in (index[0], index[-1]):
            best, t, dist2 = self._project(np.arange(n))
        arc = float(self.track.s[best]) + t
        length = self.track.length
        self.progress += (arc - self._arc + length / 2.0) % length - length / 2.0  # across the start line too
        self._index, self._arc = best, arc
        return math.sqrt(dist2), float(self._tx[best]), float(self._ty[best])

    def _project(self, index):
        """Closest of the segments ``index`` to the car: (segment, m along it, squared distance m^2)."""
        px, py = self.car.x - self._cx[index], self.car.y - self._cy[index]
        tx, ty = self._tx[index], self._ty[index]
        t = np.clip(px * tx + py * ty, 0.0, self.track.seg_length[index])
        d2 = (px - t * tx) ** 2 + (py - t * ty) ** 2
        k = int(np.argmin(d2))
        return int(index[k]), float(t[k]), float(d2[k])

    def _observe(self, ex, ey):
        """The observation dict; cones in the view box, nearest first."""
        cfg, car = self.config, self.car
        seen = np.flatnonzero(self.cone_alive & (ex > -cfg["view_back"]) & (ex < cfg["view_front"])
                              & (ey > -cfg["view_side"]) & (ey < cfg["view_side"]))
        rows = cfg["max_objects"]
        if len(seen) > rows and not self._warned_full:
            warnings.warn(f"{len(seen)} cones in view, more than max_objects={rows}: keeping the nearest")
            self._warned_full = True
        seen = seen[np.argsort(ex[seen] ** 2 + ey[seen] ** 2, kind="stable")[:rows]]
        k = len(seen)
        objects = np.zeros((rows, 5), dtype=np.float32)
        objects[:k, 0] = 1.0
        objects[:k, 1] = ex[seen] / self.position_scale
        objects[:k, 2] = ey[seen] / self.position_scale
        objects[:k, 3:] = self._cone_flags[seen]
        state = np.array([car.vx / car.top_speed, car.vy / car.top_speed,
                          car.yaw_rate / self.yaw_rate_scale, car.steer / car.steer_max], dtype=np.float32)
        np.clip(state, -1.0, 1.0, out=state)
        return {"state": state, "objects": objects}

    # --- rendering -------------------------------------------------------------------------

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("CountryRoadEnv.render() without a render_mode: "
                                  "pass render_mode='rgb_array' or 'human'")
            return None
        surface = self._draw()
        import pygame
        if self.render_mode == "rgb_array":
            return np.transpose(pygame.surfarray.array3d(surface), (1, 0, 2)).copy()
        if self._window_surface is None:
            pygame.display.init()
            pygame.display.set_caption("Country Road")
            self._window_surface = pygame.display.set_mode(surface.get_size())
            self._clock = pygame.time.Clock()
        self._window_surface.blit(surface, (0, 0))
        pygame.event.pump()
        pygame.display.flip()
        self._clock.tick(self.metadata["render_fps"])
        return None

    def _draw(self):
        """The scene around the car on a pygame Surface: grass, road band, cones, car, speed."""
        import os
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import pygame
        cfg, car, track = self.config, self.car, self.track
        size, scale = cfg["render_size"], cfg["render_scale"]
        if self._screen is None:
            pygame.font.init()
            self._screen = pygame.Surface((size, size))
            self._font = pygame.font.Font(None, 24)
        screen = self._screen
        screen.fill((70, 125, 60))

        def to_screen(xy):  # world (..., 2) m -> pixels, north up, the car in the middle
            return np.stack([size / 2 + (xy[..., 0] - car.x) * scale, size / 2 - (xy[..., 1] - car.y) * scale], -1)

        view = size / scale  # m, the picture's width; a margin for the road's width
        near = np.hypot(track.centre[:, 0] - car.x, track.centre[:, 1] - car.y) < view + cfg["road_width"]
        left, right = (to_screen(edge) for edge in track.edges(cfg["road_width"] / 2.0))
        for i in np.flatnonzero(near | np.roll(near, 1)):
            j = (i + 1) % len(left)
            pygame.draw.polygon(screen, (95, 95, 100), [left[i], left[j], right[j], right[i]])
        radius = max(2, int(round(0.25 * scale)))
        alive = self.cone_alive
        for (px, py), is_left in zip(to_screen(track.cones[alive]).tolist(), track.cone_left[alive]):
            if -radius <= px <= size + radius and -radius <= py <= size + radius:
                pygame.draw.circle(screen, (40, 90, 255) if is_left else (255, 210, 0), (px, py), radius)

        c, s = math.cos(car.yaw), math.sin(car.yaw)

        def box(cx, cy, length, width, angle):  # rectangle at body point (cx, cy), turned by angle
            ca, sa = math.cos(angle), math.sin(angle)
            corners = np.array([[length, width], [length, -width], [-length, -width], [-length, width]]) / 2.0
            local = np.stack([cx + corners[:, 0] * ca - corners[:, 1] * sa,
                              cy + corners[:, 0] * sa + corners[:, 1] * ca], 1)
            world = np.stack([car.x + local[:, 0] * c - local[:, 1] * s, car.y + local[:, 0] * s + local[:, 1] * c], 1)
            return to_screen(world).tolist()

        pygame.draw.polygon(screen, (200, 30, 30), box(0.0, 0.0, cfg["car_length"], cfg["car_width"], 0.0))
        axle, track_half = car.wheelbase / 2.0, cfg["car_width"] / 2.0 - 0.2
        for bx, angle in ((axle, car.steer), (-axle, 0.0)):
            for by in (track_half, -track_half):
                pygame.draw.polygon(screen, (20, 20, 20), box(bx, by, 0.6, 0.25, angle))
        text = f"{car.speed * 3.6:5.1f} km/h   progress {self.progress:5.0f} m   cones hit {self.cones_hit}"
        screen.blit(self._font.render(text, True, (255, 255, 255)), (8, 8))
        return screen

    def close(self):
        if self._window_surface is not None:
            import pygame
            pygame.display.quit()
            self._window_surface = None


if "lffds/CountryRoad-v0" not in gymnasium.registry:
    gymnasium.register(id="lffds/CountryRoad-v0", entry_point=CountryRoadEnv)


# ---------------------------------------------------------------------------------------------
# Command line: drive, bench, tracks
# ---------------------------------------------------------------------------------------------

def drive(env, max_steps=None):
    """Drive env (render_mode='human') with the arrow keys: left/right steer, up throttle, down brake."""
    import pygame
    env.reset()
    episode_return, steps = 0.0, 0
    while max_steps is None or steps < max_steps:
        for event in pygame.event.get():
            if event.type == pygame.QUIT or (event.type == pygame.KEYDOWN and event.key == pygame.K_ESCAPE):
                return
        keys = pygame.key.get_pressed()
        action = [float(keys[pygame.K_LEFT]) - float(keys[pygame.K_RIGHT]),
                  1.0 if keys[pygame.K_UP] else -1.0, 1.0 if keys[pygame.K_DOWN] else -1.0]
        _, reward, terminated, truncated, info = env.step(action)
        episode_return += reward
        steps += 1
        if terminated or truncated:
            print(f"return {episode_return:.2f}  progress {info['progress']:.0f} m  cones hit {info['cones_hit']}"
                  f"  {'left the road' if terminated else 'time up'}")
            env.reset()
            episode_return = 0.0


def bench(seconds=5.0, seed=0):
    """Steps per second with random steering and forward-biased throttle, resets included."""
    env = CountryRoadEnv()
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    steps = episodes = 0
    start = time.perf_counter()
    while True:
        # throttle pedal 0.5 to 1, brake pedal at most 0.22: the car moves and mostly leaves the road
        action = np.array([rng.uniform(-1.0, 1.0), rng.uniform(0.0, 1.0), rng.uniform(-1.0, -0.5)])
        _, _, terminated, truncated, _ = env.step(action)
        steps += 1
        if terminated or truncated:
            env.reset()
            episodes += 1
        if steps % 100 == 0 and time.perf_counter() - start >= seconds:
            break
    return steps / (time.perf_counter() - start), steps, episodes


def plot_tracks(count, path, seed=0):
    """Save a grid of ``count`` random tracks (centre line, cones by side, start and direction) to path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rng = np.random.default_rng(seed)
    columns = int(math.ceil(math.sqrt(count)))
    rows = int(math.ceil(count / columns))
    fig, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 3.2 * rows), squeeze=False)
    for k, ax in enumerate(axes.flat):
        ax.set_axis_off()
        if k >= count:
            continue
        track = make_track(rng)
        for edge in track.edges(4.0):  # the 8 m road
            loop = np.vstack([edge, edge[:1]])
            ax.plot(loop[:, 0], loop[:, 1], color="0.75", lw=0.6, zorder=1)
        for flag, colour in ((track.cone_left, "tab:blue"), (~track.cone_left, "orange")):
            ax.scatter(track.cones[flag, 0], track.cones[flag, 1], s=2, color=colour, zorder=2)
        (x, y), (dx, dy) = track.centre[0], track.tangent[0]
        ax.annotate("", (x + 15 * dx, y + 15 * dy), (x, y), arrowprops={"arrowstyle": "->", "color": "red"})
        ax.set_title(f"{track.length:.0f} m", fontsize=9)
        ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bench", action="store_true", help="time random driving, print steps per second")
    parser.add_argument("--seconds", type=float, default=5.0, help="bench duration (s, at least 5 for a figure)")
    parser.add_argument("--tracks", type=int, metavar="N", help="save a grid of N random tracks")
    parser.add_argument("--out", default="tracks.png", help="picture file for --tracks")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.bench:
        rng = np.random.default_rng(args.seed)
        start = time.perf_counter()
        tracks = [make_track(rng) for _ in range(100)]
        per_track = (time.perf_counter() - start) / len(tracks)
        print(f"track generation: {1e3 * per_track:.2f} ms/track, {np.mean([t.attempts for t in tracks]):.2f} "
              f"candidates/track, median length {np.median([t.length for t in tracks]):.0f} m")
        rate, steps, episodes = bench(args.seconds, args.seed)
        print(f"{steps} steps, {episodes} episodes ({steps / max(episodes, 1):.0f} steps each)")
        print(f"bench: steps_per_s={rate:.0f}")
    elif args.tracks is not None:
        if args.tracks < 1:
            parser.error(f"--tracks {args.tracks}: expected at least 1")
        plot_tracks(args.tracks, args.out, args.seed)
        print(f"saved {args.tracks} tracks to {args.out}")
    else:
        env = CountryRoadEnv(render_mode="human")
        drive(env)
        env.close()


if __name__ == "__main__":
    main()
