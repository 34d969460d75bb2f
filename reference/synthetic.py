"""Seeded synthetic inputs and test weights for the PyTorch reference.

Used by ``export_case.py`` (golden cases) and ``bench_torch.py`` (baselines).
Everything here is a pure function of its arguments and the seed, so a case
written twice is the same bit for bit (same numpy and torch builds).

The scene (``make_scene``): a tilted plane with a sphere in front of it,
both coloured by one 3-D solid texture (a sum of random sinusoids), rendered
exactly by casting one ray per pixel and taking the nearest hit.  The
cameras imitate DTU's geometry (SPEC §7.1, §7.2): focal length about 2.26
image widths, the reference looking at a point 650-750 mm away, the sources
on a ring of 60-120 mm radius around it aimed at the same point, and DTU's
depth list (425 mm, interval 2.5 x 1.06 mm, 192 entries).

The weights (``randomize_for_testing``): PyTorch's default initialisation
(seeded by the caller), BN affine parameters drawn at random so that they
are exercised, and BN running statistics calibrated by one train-mode
forward so that eval-mode activations are of a sensible size.
"""

from __future__ import annotations

import numpy as np
import torch

DTU_DEPTH_MIN = 425.0
DTU_DEPTH_INTERVAL = 2.5 * 1.06
DTU_NDEPTH = 192
STAGE_SCALES = (("stage1", 4), ("stage2", 2), ("stage3", 1))


def parse_size(text: str):
    """``"128x160"`` -> ``(128, 160)``: height, then width."""
    height, width = text.lower().split("x")
    return int(height), int(width)


def _axis_angle_to_matrix(vec):
    """Rodrigues' formula: the rotation by ``|vec|`` radians about ``vec``."""
    angle = np.linalg.norm(vec)
    if angle < 1e-12:
        return np.eye(3)
    k = vec / angle
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def _aim(center, target, down):
    """Rotation whose rows are the camera's x, y, z axes for a camera at
    ``center`` looking at ``target``, its image y axis close to ``down``."""
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(down, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def _stage_cameras(K, poses):
    """Per stage ``(N, 2, 4, 4)`` float32 cameras (SPEC §4.1): [extrinsic,
    intrinsic]; stage 1 at a quarter of the image, stages 2 and 3 with rows
    0-1 of the intrinsic times 2 and 4."""
    stage1 = np.zeros((len(poses), 2, 4, 4), dtype=np.float32)
    K_quarter = K.copy()
    K_quarter[:2] /= 4.0
    for i, (R, t) in enumerate(poses):
        E = np.eye(4)
        E[:3, :3], E[:3, 3] = R, t
        stage1[i, 0] = E
        stage1[i, 1, :3, :3] = K_quarter
    cams = {"stage1": stage1}
    for key, factor in (("stage2", 2), ("stage3", 4)):
        scaled = stage1.copy()
        scaled[:, 1, :2, :] = stage1[:, 1, :2, :] * factor
        cams[key] = scaled
    return cams


def make_scene(height, width, n_views=5, seed=0, ndepth=DTU_NDEPTH,
               depth_min=DTU_DEPTH_MIN, depth_interval=DTU_DEPTH_INTERVAL, noise=0.01):
    """Render one sample; returns numpy arrays (float32 unless noted):

    * ``imgs`` ``(N, 3, H, W)`` in [0, 1] with Gaussian noise of std
      ``noise``; view 0 is the reference;
    * ``proj`` ``{"stage1", "stage2", "stage3"}`` -> ``(N, 2, 4, 4)``;
    * ``depth_values`` ``(ndepth,)``: ``depth_min + j * depth_interval``;
    * ``depth_gt`` ``{"stageK": (h_k, w_k)}``: the reference's exact depth
      (mm), subsampled ``[::4, ::4]``, ``[::2, ::2]``, ``[::1, ::1]`` like
      DTU's loader (SPEC §7.2);
    * ``mask`` ``{"stageK": (h_k, w_k)}``: 1 where the depth lies in the
      list's range, minus one random rectangle of a quarter of each side
      (an unsupervised "background").

    The order of the random draws is part of the format: the committed
    golden cases depend on it.
    """
    if height % 32 or width % 32:
        raise ValueError("H and W must be multiples of 32 (got %dx%d)" % (height, width))
    rng = np.random.default_rng(seed)

    # Intrinsics: principal point jittered by up to 2 px, fy by up to 0.5 %.
    f = 2.26 * width
    cx = width / 2 + rng.uniform(-2, 2)
    fy = f * rng.uniform(0.995, 1.005)
    cy = height / 2 + rng.uniform(-2, 2)
    K = np.array([[f, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    # Reference pose in an arbitrary world frame: X_ref = R0 X_world + t0.
    R0 = _axis_angle_to_matrix(rng.normal(size=3) * 0.3)
    t0 = rng.uniform(-200, 200, size=3)
    look = rng.uniform(650, 750)
    aim_ref = np.array([0.0, 0.0, look])
    poses = [(R0, t0)]
    phase = rng.uniform(0, 2 * np.pi)
    for i in range(1, n_views):
        angle = phase + 2 * np.pi * (i - 1) / max(n_views - 1, 1) + rng.uniform(-0.3, 0.3)
        radius = rng.uniform(60, 120)
        center = np.array([radius * np.cos(angle), radius * np.sin(angle), rng.uniform(-10, 10)])
        Ri = _aim(center, aim_ref + rng.uniform(-10, 10, size=3), np.array([0.0, 1.0, 0.0]))
        # Camera i in reference coordinates, composed with the world -> reference map.
        poses.append((Ri @ R0, Ri @ (t0 - center)))

    # Geometry, drawn in reference coordinates and moved to the world frame.
    normal_ref = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), -1.0])
    normal_ref /= np.linalg.norm(normal_ref)
    plane_point_ref = np.array([0.0, 0.0, look + rng.uniform(20, 80)])
    sphere_x = rng.uniform(-0.08, 0.08) * look * width / f
    sphere_y = rng.uniform(-0.08, 0.08) * look * height / f
    sphere_center_ref = np.array([sphere_x, sphere_y, look - rng.uniform(40, 90)])
    sphere_radius = rng.uniform(0.15, 0.25) * look * min(width, height) / f

    def ref_to_world(p):
        return R0.T @ (p - t0)

    plane_normal = R0.T @ normal_ref
    plane_point = ref_to_world(plane_point_ref)
    sphere_center = ref_to_world(sphere_center_ref)

    # Solid texture: 32 sinusoids with wavelengths of 5..60 pixels at the look depth.
    mm_per_px = look / f
    waves = 32
    wavelength = np.exp(rng.uniform(np.log(5 * mm_per_px), np.log(60 * mm_per_px), size=waves))
    directions = rng.normal(size=(waves, 3))
    omega = (directions / np.linalg.norm(directions, axis=1, keepdims=True)
             * (2 * np.pi / wavelength)[:, None])
    phase_k = rng.uniform(0, 2 * np.pi, size=waves)
    amplitude = rng.uniform(0.5, 1.0, size=waves) / np.sqrt(waves)
    tint = rng.uniform(0.7, 1.3, size=(3, waves))

    def colour(points):
        """World points ``(..., 3)`` -> RGB ``(3, ...)`` in [0, 1]."""
        wave = np.sin(points @ omega.T + phase_k)
        rgb = (wave * amplitude) @ tint.T
        return np.moveaxis(np.clip(0.5 + 0.35 * rgb, 0.0, 1.0), -1, 0)

    rows, cols = np.meshgrid(np.arange(height, dtype=np.float64),
                             np.arange(width, dtype=np.float64), indexing="ij")
    pixels = np.stack([cols, rows, np.ones_like(cols)], -1)
    K_inv = np.linalg.inv(K)

    images, ref_depth = [], None
    for view, (R, t) in enumerate(poses):
        origin = -R.T @ t
        # World ray directions scaled so that their camera-z component is 1:
        # the ray parameter of a hit is its depth in this camera.
        rays = (pixels @ K_inv.T) @ R
        facing = rays @ plane_normal
        t_plane = ((plane_point - origin) @ plane_normal) / np.where(
            np.abs(facing) < 1e-12, 1e-12, facing)
        t_plane = np.where(t_plane > 0, t_plane, np.inf)
        to_origin = origin - sphere_center
        qa = np.sum(rays * rays, -1)
        qb = 2 * rays @ to_origin
        qc = to_origin @ to_origin - sphere_radius ** 2
        disc = qb * qb - 4 * qa * qc
        root = np.sqrt(np.maximum(disc, 0))
        t_sphere = (-qb - root) / (2 * qa)
        t_sphere = np.where((disc > 0) & (t_sphere > 0), t_sphere, np.inf)
        t_hit = np.minimum(t_plane, t_sphere)
        image = colour(origin + t_hit[..., None] * rays)
        image = image + rng.normal(scale=noise, size=image.shape)
        images.append(np.clip(image, 0, 1))
        if view == 0:
            ref_depth = t_hit

    depth_values = np.arange(depth_min, depth_interval * (ndepth - 0.5) + depth_min,
                             depth_interval, dtype=np.float32)
    if depth_values.shape[0] != ndepth:
        raise AssertionError("depth list of %d entries, wanted %d"
                             % (depth_values.shape[0], ndepth))

    supervised = (ref_depth >= depth_min) & (ref_depth <= depth_values[-1])
    r0, c0 = rng.integers(0, height // 2), rng.integers(0, width // 2)
    supervised[r0:r0 + height // 4, c0:c0 + width // 4] = False
    depth_gt = {key: ref_depth[::s, ::s].astype(np.float32) for key, s in STAGE_SCALES}
    mask = {key: supervised[::s, ::s].astype(np.float32) for key, s in STAGE_SCALES}
    return {"imgs": np.stack(images).astype(np.float32), "proj": _stage_cameras(K, poses),
            "depth_values": depth_values, "depth_gt": depth_gt, "mask": mask}


def scene_to_torch(scene, batch=1):
    """The scene's arrays as tensors with a leading batch axis (the sample
    repeated ``batch`` times), in the layout ``LAMVSNet`` and ``lamvs_loss``
    take."""
    def batched(a):
        x = torch.from_numpy(np.ascontiguousarray(a)).unsqueeze(0)
        return x.repeat(batch, *([1] * (x.dim() - 1)))

    return {"imgs": batched(scene["imgs"]),
            "proj": {k: batched(v) for k, v in scene["proj"].items()},
            "depth_values": batched(scene["depth_values"]),
            "depth_gt": {k: batched(v) for k, v in scene["depth_gt"].items()},
            "mask": {k: batched(v) for k, v in scene["mask"].items()}}


@torch.no_grad()
def randomize_for_testing(model, seed, calib=None):
    """Turn a freshly initialised model into a test subject, in place.

    Every BatchNorm, in ``model.modules()`` order, gets gamma ~ U(0.75,
    1.25) then beta ~ U(-0.1, 0.1) from a generator seeded with ``seed``.
    With ``calib`` (inputs from ``scene_to_torch``), the running statistics
    are reset and set by one train-mode forward as a cumulative average
    (momentum None), so that they equal that pass's batch statistics
    (averaged over the views for FeatureNet's layers); momentum goes back to
    0.1 afterwards.  Returns the model in eval mode.
    """
    gen = torch.Generator().manual_seed(seed)
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for bn in norms:
        bn.weight.copy_(torch.rand(bn.weight.shape, generator=gen) * 0.5 + 0.75)
        bn.bias.copy_(torch.rand(bn.bias.shape, generator=gen) * 0.2 - 0.1)
    if calib is not None:
        for bn in norms:
            bn.reset_running_stats()
            bn.momentum = None
        model.train()
        model(calib["imgs"], calib["proj"], calib["depth_values"])
        for bn in norms:
            bn.momentum = 0.1
    model.eval()
    return model
