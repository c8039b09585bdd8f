"""The synthetic world: a walled arena with box and cylinder obstacles, rendered by exact ray casting.

Geometry (world frame, docs/conventions.md: x, y on the ground, z up, metres):
- ground plane z = 0 over the square arena [-L/2, L/2]^2;
- four walls of height `wall_height` on the arena's border (seen from inside);
- axis-aligned boxes [x0, x1] x [y0, y1] x [0, h] and vertical cylinders (centre, radius, height);
- a sky at infinity above the walls (depth +inf).

Ray casting is vectorised numpy in float64. A pixel's ray is d = R_world_cam @ ((u - cx)/fx,
(v - cy)/fy, 1), so the ray parameter of the first hit IS the camera z-depth (no conversion).
Depth is cast through pixel centres only, so `backproject(uv, depth)` lands exactly on the
surface; RGB is averaged over `supersample`^2 sub-pixel rays (anti-aliasing).
"""

from __future__ import annotations

import colorsys
import json
import math
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from drnwm.errors import DataError
from drnwm.geometry.camera import Camera, camera_to_world
from drnwm.synthetic import textures as tx
from drnwm.synthetic.trajectory import sample_trajectory
from drnwm.utils.config import strict_from_dict

# Surface kinds stored in Hits.kind.
SKY, GROUND, WALL, BOX, CYLINDER = 0, 1, 2, 3, 4
KIND_NAMES = {SKY: "sky", GROUND: "ground", WALL: "wall", BOX: "box", CYLINDER: "cylinder"}


def default_camera(size: int = 224) -> Camera:
    """The synthetic robot's camera: square `size` x `size` image, 90 deg horizontal (and vertical)
    field of view, mounted 0.5 m above the ground over the robot origin, pitched down 5 deg."""
    return Camera.from_fov(size, size, 90.0, mount_height=0.5, mount_forward=0.0, pitch=math.radians(5.0))


@dataclass
class WorldParams:
    """Everything (with the seed) that defines a scene; saved in world.json."""

    arena_size: float = 12.0  # metres, side of the square arena centred on the origin
    wall_height: float = 2.5
    n_boxes: int = 5
    n_cylinders: int = 5
    box_half_size: tuple[float, float] = (0.3, 0.9)
    box_height: tuple[float, float] = (0.3, 2.0)
    cylinder_radius: tuple[float, float] = (0.15, 0.55)
    cylinder_height: tuple[float, float] = (0.5, 2.5)
    obstacle_gap: float = 1.4  # minimum free gap between obstacles (and obstacle to wall), metres

    def __post_init__(self):
        for f in fields(self):  # world.json holds the (low, high) ranges as JSON lists
            if isinstance(getattr(self, f.name), list):
                setattr(self, f.name, tuple(getattr(self, f.name)))

    @classmethod
    def from_dict(cls, d: dict) -> "WorldParams":
        return strict_from_dict(cls, d, "world params", error=DataError)  # world.json: a dataset file


class Hits(NamedTuple):
    """First ray hits for rays (..., P): t = camera z-depth (inf for sky), kind (SKY/GROUND/...),
    index of the object within its kind (wall 0..3, box i, cylinder i; -1 otherwise), world points
    (inf for sky) and unit outward normals (0 for sky)."""

    depth: np.ndarray
    kind: np.ndarray
    index: np.ndarray
    points: np.ndarray
    normals: np.ndarray


@dataclass
class World:
    seed: int
    params: WorldParams
    boxes: np.ndarray  # (B, 5) float64: x0, y0, x1, y1, height
    cylinders: np.ndarray  # (C, 4) float64: cx, cy, radius, height
    materials: list[dict] = field(repr=False)  # [ground, wall 0..3, boxes..., cylinders...]
    sky: dict = field(repr=False)  # {"horizon": rgb, "zenith": rgb}
    camera: Camera | None = None  # set by World.load (the dataset's camera)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_seed(cls, seed: int, **params) -> "World":
        """A procedural scene from `seed`; `params` override `WorldParams` fields."""
        p = WorldParams.from_dict(params)
        rng = np.random.default_rng([int(seed), 0x57041D])
        half = p.arena_size / 2
        footprints: list[tuple[float, float, float, float]] = []  # (cx, cy, half-x, half-y) bounds
        boxes, cylinders = [], []

        def place(hx: float, hy: float) -> tuple[float, float] | None:
            for _ in range(200):
                lim_x, lim_y = half - p.obstacle_gap - hx, half - p.obstacle_gap - hy
                if lim_x <= 0 or lim_y <= 0:
                    return None
                cx, cy = rng.uniform(-lim_x, lim_x), rng.uniform(-lim_y, lim_y)
                if all(abs(cx - ox) >= hx + ohx + p.obstacle_gap or abs(cy - oy) >= hy + ohy + p.obstacle_gap
                       for ox, oy, ohx, ohy in footprints):
                    footprints.append((cx, cy, hx, hy))
                    return cx, cy
            return None

        for _ in range(p.n_boxes):
            hx, hy = rng.uniform(*p.box_half_size, size=2)
            c = place(hx, hy)
            if c is not None:
                boxes.append([c[0] - hx, c[1] - hy, c[0] + hx, c[1] + hy, rng.uniform(*p.box_height)])
        for _ in range(p.n_cylinders):
            r = rng.uniform(*p.cylinder_radius)
            c = place(r, r)
            if c is not None:
                cylinders.append([c[0], c[1], r, rng.uniform(*p.cylinder_height)])
        materials = ([tx.random_material(rng, "ground")] + [tx.random_material(rng, "wall") for _ in range(4)]
                     + [tx.random_material(rng, "box") for _ in boxes]
                     + [tx.random_material(rng, "cylinder") for _ in cylinders])
        hue = rng.uniform(0.52, 0.66)
        sky = {"horizon": list(colorsys.hsv_to_rgb(hue, rng.uniform(0.1, 0.3), 0.95)),
               "zenith": list(colorsys.hsv_to_rgb(hue, rng.uniform(0.5, 0.8), rng.uniform(0.6, 0.85)))}
        world = cls(int(seed), p, np.asarray(boxes, np.float64).reshape(-1, 5),
                    np.asarray(cylinders, np.float64).reshape(-1, 4), materials, sky)
        world._noise = tx.ValueNoise(rng)
        return world

    def to_dict(self) -> dict:
        """What world.json holds: the seed and every parameter (enough for `from_seed`)."""
        return {"seed": self.seed, "params": asdict(self.params), "version": 1}

    @classmethod
    def from_dict(cls, d: dict) -> "World":
        if "seed" not in d:
            raise DataError("world.json has no 'seed'")
        return cls.from_seed(int(d["seed"]), **d.get("params", {}))

    @classmethod
    def load(cls, root: str | os.PathLike) -> "World":
        """Rebuild the scene of a generated dataset from DIR/world.json (+ DIR/camera.json)."""
        root = Path(root)
        try:
            world = cls.from_dict(json.loads((root / "world.json").read_text()))
        except FileNotFoundError:
            raise DataError(f"{root}: no world.json (not a synthetic-world dataset)") from None
        except json.JSONDecodeError as e:
            raise DataError(f"{root / 'world.json'}: invalid JSON ({e})") from None
        cam_path = root / "camera.json"
        if cam_path.is_file():
            try:
                world.camera = Camera.from_dict(json.loads(cam_path.read_text())["camera"])
            except (KeyError, ValueError, TypeError) as e:
                raise DataError(f"{cam_path}: no valid 'camera' entry ({e})") from None
        return world

    # ------------------------------------------------------------------ geometry
    def clearance(self, xy: np.ndarray) -> np.ndarray:
        """2-D signed distance from ground points (..., 2) to the nearest wall or obstacle footprint
        (negative inside an obstacle or outside the arena)."""
        xy = np.asarray(xy, np.float64)
        half = self.params.arena_size / 2
        d = half - np.abs(xy).max(-1)
        for x0, y0, x1, y1, _ in self.boxes:
            c = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
            q = np.abs(xy - c) - np.array([(x1 - x0) / 2, (y1 - y0) / 2])
            out = np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(-1), 0.0)
            d = np.minimum(d, out)
        for cx, cy, r, _ in self.cylinders:
            d = np.minimum(d, np.hypot(xy[..., 0] - cx, xy[..., 1] - cy) - r)
        return d

    def cast(self, origins: np.ndarray, dirs: np.ndarray, normals: bool = True,
             boxes: np.ndarray | None = None, cylinders: np.ndarray | None = None) -> Hits:
        """First hits of rays. origins (F, 3) (one per frame, inside the arena above the ground),
        dirs (F, P, 3) float64 -> Hits with arrays (F, P) / (F, P, 3); depth = ray parameter t.

        Per primitive only the hit distance and a small face code are kept; points and normals are
        computed once at the end from (kind, index, face) (cheaper than scattering per primitive).
        boxes / cylinders: optional indices of the obstacles to test (the others are known to be
        out of view, see `_visible`); default all.
        """
        box_ids = range(len(self.boxes)) if boxes is None else boxes
        cyl_ids = range(len(self.cylinders)) if cylinders is None else cylinders
        ox, oy, oz = (origins[:, None, i] for i in range(3))
        dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
        shape = dx.shape
        inf = np.inf
        kind = np.zeros(shape, np.int8)
        index = np.full(shape, -1, np.int16)
        face = np.zeros(shape, np.int8)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            # 1 / d with zeros replaced by a tiny positive number: slabs then give +-inf correctly.
            ix = 1.0 / np.where(dx == 0, 1e-300, dx)
            iy = 1.0 / np.where(dy == 0, 1e-300, dy)
            iz = 1.0 / np.where(dz == 0, 1e-300, dz)
            # Ground.
            best = np.where(dz < 0, -oz * iz, inf)
            kind[best < inf] = GROUND
            # Walls (inside the arena box: the exit distance along x and along y).
            half = self.params.arena_size / 2
            tx_ = np.where(dx > 0, half - ox, -half - ox) * ix
            ty_ = np.where(dy > 0, half - oy, -half - oy) * iy
            t = np.minimum(tx_, ty_)
            z = oz + t * dz
            upd = (t < best) & (z <= self.params.wall_height)
            best = np.where(upd, t, best)
            kind[upd] = WALL
            # wall index: 0 = +x, 1 = -x, 2 = +y, 3 = -y.
            widx = np.where(tx_ <= ty_, np.where(dx > 0, 0, 1), np.where(dy > 0, 2, 3)).astype(np.int16)
            np.copyto(index, widx, where=upd)
            # Boxes: slab method, per axis (origins are always outside obstacles).
            for i in box_ids:
                x0, y0, x1, y1, h = self.boxes[i]
                ax, bx = (x0 - ox) * ix, (x1 - ox) * ix
                ay, by = (y0 - oy) * iy, (y1 - oy) * iy
                az, bz = (0.0 - oz) * iz, (h - oz) * iz
                nx_, ny_, nz_ = np.minimum(ax, bx), np.minimum(ay, by), np.minimum(az, bz)
                tnear = np.maximum(np.maximum(nx_, ny_), nz_)
                tfar = np.minimum(np.minimum(np.maximum(ax, bx), np.maximum(ay, by)), np.maximum(az, bz))
                upd = (tnear <= tfar) & (tnear > 0) & (tnear < best)
                if not upd.any():
                    continue
                best = np.where(upd, tnear, best)
                kind[upd] = BOX
                index[upd] = i
                # face: 0 = x side, 1 = y side, 2 = top (the slab whose entry is the last).
                f = np.where(tnear == nx_, 0, np.where(tnear == ny_, 1, 2)).astype(np.int8)
                np.copyto(face, f, where=upd)
            # Cylinders: side (quadratic in x, y) then the top cap.
            a = dx * dx + dy * dy
            inv_a = 1.0 / np.where(a == 0, 1e-300, a)
            for i in cyl_ids:
                cx, cy, r, h = self.cylinders[i]
                px, py = ox - cx, oy - cy
                b = px * dx + py * dy
                c = px * px + py * py - r * r
                disc = b * b - a * c
                t_side = (-b - np.sqrt(np.maximum(disc, 0))) * inv_a
                z = oz + t_side * dz
                t_side = np.where((disc >= 0) & (t_side > 0) & (z >= 0) & (z <= h), t_side, inf)
                t_cap = (h - oz) * iz
                qx, qy = px + t_cap * dx, py + t_cap * dy
                t_cap = np.where((t_cap > 0) & (qx * qx + qy * qy <= r * r), t_cap, inf)
                t = np.minimum(t_side, t_cap)
                upd = t < best
                if not upd.any():
                    continue
                best = np.where(upd, t, best)
                kind[upd] = CYLINDER
                index[upd] = i
                np.copyto(face, (t_cap < t_side).astype(np.int8), where=upd)  # 0 side, 1 top
        points = np.stack([ox + best * dx, oy + best * dy, oz + best * dz], -1)
        points[kind == SKY] = inf
        normal = np.zeros(shape + (3,))
        if normals:
            normal[kind == GROUND] = (0.0, 0.0, 1.0)
            wall = kind == WALL
            normal[wall] = np.array([[-1.0, 0, 0], [1.0, 0, 0], [0, -1.0, 0], [0, 1.0, 0]])[index[wall]]
            box = kind == BOX
            if box.any():
                fb = face[box].astype(np.int64)
                n = np.zeros((fb.size, 3))
                n[np.arange(fb.size), fb] = -np.sign(dirs[box][np.arange(fb.size), fb])
                normal[box] = n
            cyl = kind == CYLINDER
            if cyl.any():
                c = self.cylinders[index[cyl]]
                top = face[cyl] == 1
                p = points[cyl]
                n = np.stack([(p[:, 0] - c[:, 0]) / c[:, 2], (p[:, 1] - c[:, 1]) / c[:, 2], np.zeros(len(p))], -1)
                n[top] = (0.0, 0.0, 1.0)
                normal[cyl] = n
        return Hits(best, kind, index, points, normal)

    # ------------------------------------------------------------------ rendering
    def _rays(self, poses: np.ndarray, camera: Camera, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera centres (F, 3) and world ray directions (F, S, H*W, 3) for sub-pixel offsets (S, 2)."""
        T = camera_to_world(torch.as_tensor(poses, dtype=torch.float64), camera).numpy()
        v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
        u = u.reshape(1, -1) + offsets[:, :1]
        v = v.reshape(1, -1) + offsets[:, 1:]
        d_cam = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1)
        dirs = d_cam[None] @ T[:, None, :3, :3].transpose(0, 1, 3, 2)
        return T[:, :3, 3], dirs

    def _visible(self, poses: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the boxes and cylinders whose bounding box may be seen from any of `poses`
        (conservative: a primitive is dropped only if all its corners are behind the camera or all
        project beyond the same image border)."""
        aabbs = [(x0, y0, x1, y1, h) for x0, y0, x1, y1, h in self.boxes]
        aabbs += [(cx - r, cy - r, cx + r, cy + r, h) for cx, cy, r, h in self.cylinders]
        if not aabbs:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        a = np.asarray(aabbs)
        corners = np.stack([a[:, [0, 0, 0, 0, 2, 2, 2, 2]], a[:, [1, 1, 3, 3, 1, 1, 3, 3]],
                            a[:, 4:5] * np.array([0, 1, 0, 1, 0, 1, 0, 1])], -1)  # (N, 8, 3)
        T = torch.linalg.inv(camera_to_world(torch.as_tensor(poses, dtype=torch.float64), camera)).numpy()
        pc = np.einsum("fij,nkj->fnki", T[:, :3, :3], corners) + T[:, None, None, :3, 3]
        z = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = camera.fx * pc[..., 0] / z + camera.cx
            v = camera.fy * pc[..., 1] / z + camera.cy
        front = np.all(z > 1e-6, -1)
        out = front & (np.all(u < -1, -1) | np.all(u > camera.width, -1)
                       | np.all(v < -1, -1) | np.all(v > camera.height, -1))
        hidden = np.all(z <= 1e-6, -1) | out
        visible = ~np.all(hidden, 0)  # visible from at least one pose
        nb = len(self.boxes)
        return np.flatnonzero(visible[:nb]), np.flatnonzero(visible[nb:])

    def _surface_coords(self, hits: Hits) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Material id and 2-D surface coordinates (s, t) in metres for every hit (flat arrays)."""
        kind, idx, p, n = hits.kind, hits.index, hits.points, hits.normals
        mat = np.zeros(kind.shape, np.int64)
        s = p[..., 0].copy()
        t = p[..., 1].copy()
        wall = kind == WALL
        mat[wall] = 1 + idx[wall]
        along_y = wall & (np.abs(n[..., 0]) > 0.5)
        s[along_y] = p[along_y, 1]
        t[wall] = p[wall, 2]
        nb = len(self.boxes)
        box = kind == BOX
        mat[box] = 5 + idx[box]
        side_x = box & (np.abs(n[..., 0]) > 0.5)  # face normal along x: coords (y, z)
        side_y = box & (np.abs(n[..., 1]) > 0.5)
        s[side_x] = p[side_x, 1]
        t[side_x] = p[side_x, 2]
        t[side_y] = p[side_y, 2]
        cyl = kind == CYLINDER
        mat[cyl] = 5 + nb + idx[cyl]
        side = cyl & (np.abs(n[..., 2]) < 0.5)
        if side.any():
            r = self.cylinders[idx[side], 2]
            s[side] = np.arctan2(n[side, 1], n[side, 0]) * r
            t[side] = p[side, 2]
        return mat, s, t

    def _shade(self, hits: Hits, dirs: np.ndarray, camera: Camera, ss: int) -> np.ndarray:
        """RGB float32 (..., 3) for hits of rays `dirs` (same leading shape)."""
        shape = hits.depth.shape
        flat = lambda a: a.reshape(-1, *a.shape[len(shape):])  # noqa: E731
        kind = flat(hits.kind)
        rgb = np.zeros((kind.size, 3), np.float32)
        sky = kind == SKY
        noise = self._noise
        if sky.any():
            rgb[sky] = tx.shade_sky(noise, flat(dirs)[sky], np.float32(self.sky["horizon"]),
                                    np.float32(self.sky["zenith"]))
        surf = ~sky
        if surf.any():
            mat, s, t = (flat(a)[surf] for a in self._surface_coords(hits))
            n = flat(hits.normals)[surf]
            d = flat(dirs)[surf]
            z = flat(hits.points)[surf, 2]
            ray_len = flat(hits.depth)[surf] * np.linalg.norm(d, axis=-1)
            cos = np.abs(np.einsum("pi,pi->p", n, d)) / np.linalg.norm(d, axis=-1)
            footprint = (ray_len / (camera.fx * ss) / np.maximum(cos, 0.25)).astype(np.float32)
            sun = np.array([0.45, 0.3, 0.84])
            light = 0.6 + 0.4 * np.clip(n @ sun, 0.0, 1.0)
            vertical = np.abs(n[:, 2]) < 0.5
            light = np.where(vertical, light * (0.65 + 0.35 * np.clip(z / 0.4, 0.0, 1.0)), light)  # contact shade
            if not hasattr(self, "_table"):
                self._table = tx.material_table(self.materials)
            rgb[surf] = tx.shade_surfaces(noise, self._table, mat, s.astype(np.float32), t.astype(np.float32),
                                          footprint, light.astype(np.float32))
        return rgb.reshape(*shape, 3)

    def render_many(self, poses, camera: Camera, supersample: int = 2, chunk: int | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """poses (T, 3) robot poses (numpy or torch) -> rgb uint8 (T, H, W, 3), depth float32 (T, H, W).

        Depth is the camera z of the surface at each pixel centre (+inf for sky); RGB averages
        `supersample`^2 sub-pixel rays.
        """
        poses = np.asarray(poses.detach().cpu() if isinstance(poses, torch.Tensor) else poses, np.float64)
        poses = poses.reshape(-1, 3)
        H, W = camera.height, camera.width
        if chunk is None:
            chunk = max(1, 20_000 // (H * W * supersample * supersample))  # small chunks: cache-friendly
        rgb_out = np.empty((len(poses), H, W, 3), np.uint8)
        depth_out = np.empty((len(poses), H, W), np.float32)
        k = supersample
        grid = (np.arange(k) + 0.5) / k - 0.5
        offsets = np.stack(np.meshgrid(grid, grid, indexing="xy"), -1).reshape(-1, 2)
        for a in range(0, len(poses), chunk):
            b = min(a + chunk, len(poses))
            centre_o, centre_d = self._rays(poses[a:b], camera, np.zeros((1, 2)))
            vis = self._visible(poses[a:b], camera)
            hits = self.cast(centre_o, centre_d[:, 0], k == 1, *vis)
            depth_out[a:b] = hits.depth.reshape(b - a, H, W)
            if k == 1:
                rgb = self._shade(hits, centre_d[:, 0], camera, 1)
            else:
                o, d = self._rays(poses[a:b], camera, offsets)
                d = d.reshape(b - a, -1, 3)
                rgb = self._shade(self.cast(o, d, True, *vis), d, camera, k)
                rgb = rgb.reshape(b - a, k * k, H * W, 3).mean(1)
            rgb_out[a:b] = np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8).reshape(b - a, H, W, 3)
        return rgb_out, depth_out

    def render(self, pose, camera: Camera, supersample: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """pose (3,) -> rgb uint8 (H, W, 3), depth float32 (H, W) (camera z; +inf = sky)."""
        rgb, depth = self.render_many(np.asarray(pose, np.float64).reshape(1, 3), camera, supersample)
        return rgb[0], depth[0]

    def hits(self, pose, camera: Camera) -> Hits:
        """Exact geometry at the pixel centres of one view: Hits with arrays (H, W) / (H, W, 3)."""
        o, d = self._rays(np.asarray(pose, np.float64).reshape(1, 3), camera, np.zeros((1, 2)))
        h = self.cast(o, d[:, 0])
        H, W = camera.height, camera.width
        return Hits(*(a.reshape(H, W, *a.shape[2:]) for a in h))

    def sample_trajectory(self, n_frames: int = 80, rng: np.random.Generator | None = None, **kw) -> np.ndarray:
        """A smooth collision-free trajectory at 4 Hz: float64 (n_frames, 3). See trajectory.py."""
        return sample_trajectory(self, n_frames, rng if rng is not None else np.random.default_rng(0), **kw)
