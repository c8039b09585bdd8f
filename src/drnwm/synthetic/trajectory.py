"""Smooth, collision-free robot trajectories at 4 Hz in a `World`.

Model: a unicycle (speed v >= 0 forward only, yaw rate w) integrated at dt = 0.25 s with bounded
acceleration (|dv| <= A_MAX dt) and yaw acceleration (|dw| <= ALPHA_MAX dt), |w| <= W_MAX,
v <= V_MAX. A behaviour schedule (drive to a random goal at a random cruise speed, stop, turn in
place) gives the desired (v, w); each step picks, among controls reachable within the bounds, the
one closest to the desired one that is *provably safe*: from the new state, braking at full
deceleration with the yaw rate held keeps the robot's disc `clearance` away from every wall and
obstacle. The previous step's braking plan is always among the candidates, so a safe choice
always exists (the robot starts at rest in free space) and no trajectory ever collides.
"""

from __future__ import annotations

import math

import numpy as np

DT = 0.25  # seconds per frame (4 Hz)
V_MAX = 1.2  # m/s
A_MAX = 0.8  # m/s^2
W_MAX = 1.0  # rad/s
ALPHA_MAX = 2.0  # rad/s^2
ROBOT_RADIUS = 0.3  # m
MARGIN = 0.2  # m of clearance kept beyond the robot's radius


def _step(x, y, yaw, v, w):
    """Exact unicycle motion over DT with constant (v, w) (arrays broadcast)."""
    yaw_mid = yaw + 0.5 * w * DT
    # Chord length of the arc: 2 v / w sin(w DT / 2), -> v DT as w -> 0.
    half = 0.5 * w * DT
    sinc = np.where(np.abs(half) < 1e-9, 1.0, np.sin(half) / np.where(np.abs(half) < 1e-9, 1.0, half))
    chord = v * DT * sinc
    return x + chord * np.cos(yaw_mid), y + chord * np.sin(yaw_mid), yaw + w * DT


def _brake_path(x, y, yaw, v, w, n):
    """Positions (K, n, 2) while braking from speed v (K,) at A_MAX with yaw rate w held."""
    xs, ys = [], []
    for _ in range(n):
        v = np.maximum(v - A_MAX * DT, 0.0)
        x, y, yaw = _step(x, y, yaw, v, w)
        xs.append(x)
        ys.append(y)
    return np.stack([np.stack(xs, -1), np.stack(ys, -1)], -1)


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


# Motion profiles (docs/world.md):
# - "classic": the first profile (cruise 0.5-1.2 m/s, frequent stops and turns in place; 38% of
#   frames move < 1 cm). Kept so the old datasets and checkpoints can be regenerated.
# - "arcs": smooth forward driving for world models: cruise 0.5-0.9 m/s, turns taken as arcs
#   (the speed is kept while turning), rare short stops and turns in place.
PROFILES = ("classic", "arcs")


def sample_trajectory(world, n_frames: int = 80, rng: np.random.Generator | None = None,
                      v_range: tuple[float, float] | None = None, profile: str = "classic") -> np.ndarray:
    """Poses float64 (n_frames, 3) (x, y, yaw in [-pi, pi)) at 4 Hz, deterministic from `rng`.

    "classic": forward motion at varied speeds, turns (while driving and in place) and at least one
    stop when n_frames >= 40. "arcs": mostly forward motion on arcs at 0.5-0.9 m/s.
    """
    if profile not in PROFILES:
        raise ValueError(f"unknown motion profile {profile!r}; known: {list(PROFILES)}")
    arcs = profile == "arcs"
    if v_range is None:
        v_range = (0.5, 0.9) if arcs else (0.5, V_MAX)
    rng = rng if rng is not None else np.random.default_rng(0)
    need = ROBOT_RADIUS + MARGIN
    half = world.params.arena_size / 2
    n_brake = int(math.ceil(V_MAX / (A_MAX * DT))) + 1

    def free_point(min_clear: float) -> np.ndarray:
        for _ in range(1000):
            p = rng.uniform(-half, half, size=2)
            if world.clearance(p) >= min_clear:
                return p
        raise RuntimeError("could not find free space in the world (too many obstacles?)")

    # Behaviour schedule: ("go", frames, cruise speed) / ("stop", frames) / ("spin", frames, w).
    schedule: list[tuple] = []
    total = 0
    p_stop, p_spin = (0.05, 0.08) if arcs else (0.25, 0.35)
    while total < n_frames:
        r = rng.random()
        if arcs and schedule and schedule[-1][0] == "go" and r < p_stop:
            seg = ("stop", int(rng.integers(2, 5)), 0.0)
        elif arcs and schedule and schedule[-1][0] == "go" and r < p_spin:
            seg = ("spin", int(rng.integers(3, 6)), float(rng.choice([-1, 1]) * rng.uniform(0.4, 0.8)))
        elif arcs:
            seg = ("go", int(rng.integers(24, 61)), float(rng.uniform(*v_range)))
        elif schedule and schedule[-1][0] == "go" and r < 0.25:
            seg = ("stop", int(rng.integers(4, 11)), 0.0)
        elif schedule and schedule[-1][0] == "go" and r < 0.35:
            seg = ("spin", int(rng.integers(4, 11)), float(rng.choice([-1, 1]) * rng.uniform(0.5, W_MAX)))
        else:
            seg = ("go", int(rng.integers(16, 41)), float(rng.uniform(*v_range)))
        schedule.append(seg)
        total += seg[1]
    if not arcs and n_frames >= 40 and not any(s[0] == "stop" for s in schedule):
        # Insert a stop at a random place in the middle of the trajectory.
        at = int(rng.integers(1, max(2, len(schedule))))
        schedule.insert(at, ("stop", int(rng.integers(4, 9)), 0.0))
    modes = [s for s in schedule for _ in range(s[1])][:n_frames]

    x, y = free_point(need + 0.6)
    yaw = rng.uniform(-math.pi, math.pi)
    v = w = 0.0

    def new_goal() -> np.ndarray:
        if not arcs:
            return free_point(need + 0.4)
        # arcs: prefer goals 1.5 m or more away and roughly ahead, so turns stay gentle arcs
        # and in free line of sight (a stuck robot then turns towards open space)
        cands = [free_point(need + 0.4) for _ in range(12)]

        def score(g):
            d = g - (x, y)
            line = np.stack([x + np.linspace(0.3, 1.0, 8) * d[0], y + np.linspace(0.3, 1.0, 8) * d[1]], -1)
            blocked = world.clearance(line).min() < need
            return abs(_wrap(math.atan2(d[1], d[0]) - yaw)) + (2.0 if np.hypot(*d) < 1.5 else 0.0) + 5.0 * blocked
        return min(cands, key=score)

    goal = new_goal()
    recover = 0  # arcs: frames left of turning in place after getting stuck
    poses = np.empty((n_frames, 3))
    dv, dw = A_MAX * DT, ALPHA_MAX * DT
    stuck = 0
    for k in range(n_frames):
        poses[k] = (x, y, _wrap(yaw))
        if k == n_frames - 1:
            break
        mode, _, arg = modes[k + 1] if k + 1 < n_frames else modes[k]
        if mode == "go":
            to_goal = goal - (x, y)
            if np.hypot(*to_goal) < 0.8:
                goal = new_goal()
                to_goal = goal - (x, y)
            err = _wrap(math.atan2(to_goal[1], to_goal[0]) - yaw)
            if arcs and recover > 0:  # stuck facing an obstacle: turn in place towards the goal
                recover -= 1
                v_des, w_des = 0.0, 0.8 * (1.0 if err >= 0 else -1.0)
            elif arcs:  # turn while driving: gentle yaw rate, speed kept (slowed on sharp turns)
                w_des = float(np.clip(1.0 * err, -0.7, 0.7))
                v_des = arg * max(0.5, math.cos(err))
            else:
                w_des = float(np.clip(1.5 * err, -W_MAX, W_MAX))
                v_des = arg * min(1.0, 1.5 * math.cos(err)) if abs(err) < 1.3 else 0.0
        elif mode == "stop":
            v_des, w_des = 0.0, 0.0
        else:
            v_des, w_des = 0.0, arg if v < 0.05 else 0.0

        v_c = np.unique(np.clip([v + np.clip(v_des - v, -dv, dv), v - dv, v - 0.5 * dv, v, v + 0.5 * dv], 0.0, V_MAX))
        w_c = np.unique(np.clip([w + np.clip(w_des - w, -dw, dw), w - dw, w - 0.5 * dw, w, w + 0.5 * dw, w + dw],
                                -W_MAX, W_MAX))
        V, Wr = (a.ravel() for a in np.meshgrid(v_c, w_c, indexing="ij"))
        nx, ny, nyaw = _step(x, y, yaw, V, Wr)
        path = np.concatenate([np.stack([nx, ny], -1)[:, None], _brake_path(nx, ny, nyaw, V, Wr, n_brake)], 1)
        safe = world.clearance(path).min(1) >= need - 1e-9
        # Look ahead 2 s holding the control: prefer controls that keep well clear of obstacles.
        lx, ly, lyaw = nx, ny, nyaw
        ahead = []
        for _ in range(4 if arcs else 8):
            lx, ly, lyaw = _step(lx, ly, lyaw, V, Wr)
            ahead.append(np.stack([lx, ly], -1))
        c_ahead = world.clearance(np.stack(ahead, 1)).min(1)
        keep = need + (0.15 if arcs else 0.3)
        cost = ((V - v_des) / V_MAX) ** 2 + 0.5 * ((Wr - w_des) / W_MAX) ** 2 \
            + 2.0 * np.maximum(0.0, keep - c_ahead)
        if not safe.any():  # cannot happen (the braking plan is a candidate); brake as a last resort
            safe = (V == V.min())
        cost = np.where(safe, cost, np.inf)
        j = int(np.argmin(cost))
        stuck = stuck + 1 if (mode == "go" and V[j] < 0.05 and recover == 0) else 0
        if arcs and mode == "go" and stuck >= 2 and recover == 0:
            goal, recover, stuck = new_goal(), 4, 0
        elif mode == "go" and (c_ahead[j] < keep or stuck > 3):
            goal = new_goal()  # heading into a corner or stuck: pick a new goal
            stuck = 0
        x, y, yaw, v, w = float(nx[j]), float(ny[j]), float(nyaw[j]), float(V[j]), float(Wr[j])
    return poses
