"""LAMVSNet in PyTorch: lamvs's numerical oracle and its CPU baseline.

This is the project's own transcription of the network described in
``docs/SPEC.md`` (CasMVSNet's three-stage cascade with the *late*,
view-preserved cost aggregation of "Boosting Multi-view Stereo with Late Cost
Aggregation", AAAI 2024).  The golden cases under ``tests/fixtures`` were
written with it (through ``export_case.py``), and the Rust network is checked
against them.

Parameter names.  The modules are nested so that ``state_dict()`` has the
names, shapes and order of the authors' model (SPEC §3.2-§3.4), e.g.
``feature.conv1.0.conv.weight``, ``cost_aggregation.prob.2.weight``,
``cost_regularization.0.conv7.bn.running_var``.  An official checkpoint's
``model`` entry therefore loads with ``load_state_dict(..., strict=True)``.
The modules are also *created* in that order, so ``torch.manual_seed(s)``
followed by ``LAMVSNet()`` draws the same default initialisation (SPEC §3.6)
as the authors' class.

What a caller passes (SPEC §1.1, §4.1):

* ``imgs``: ``(B, N, 3, H, W)`` float32 in [0, 1], view 0 the reference; H
  and W multiples of 32.
* ``proj_matrices``: ``{"stage1", "stage2", "stage3"} -> (B, N, 2, 4, 4)``;
  ``[..., 0, :, :]`` the world-to-camera extrinsic, ``[..., 1, :3, :3]`` the
  intrinsic at that stage's resolution (1/4, 1/2, 1/1 of the image), every
  other entry 0.
* ``depth_values``: ``(B, L)`` depth list; only its two ends (and batch 0's
  span, SPEC §13.11) are read.

What it returns: one dict per stage (``depth``, ``photometric_confidence``,
``prob_volume``, ``depth_values`` = the hypotheses, ``interval``) under
``"stage1"`` .. ``"stage3"``, plus the last stage's entries at the top level,
as the authors' forward does.

Points that decide bits, all kept on purpose (SPEC §13):

* FeatureNet runs once per view, so train-mode BN statistics are per image
  (§3.2, §13.3); each CostRegNet runs once per stage.
* The warp's sampling grid is built under ``no_grad`` (§4.2, §13.16), in the
  features' dtype (so a ``.double()`` model runs in float64 end to end).
* The reference feature is materialised along D before the Hadamard product
  (same memory profile as the authors' code; the values are those of a
  broadcast).
* Probabilities are ``exp(log_softmax)`` (§5.5), except for the N' > N_t
  subsets, which use ``softmax`` (§5.4), as the authors' code.
* ``aggregation="variance"`` builds the CasMVSNet-style early-aggregation
  ablation (§1.3) with the same cascade, head and loss.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = [
    "ConvBnReLU",
    "FeatureNet",
    "CostRegNet",
    "LateCostAggregation",
    "LAMVSNet",
    "fold_projection",
    "homography_warp",
    "depth_hypotheses",
    "variance_cost",
    "depth_head",
    "classification_loss",
    "lamvs_loss",
    "make_multistage_proj",
    "count_parameters",
]

STAGE_KEYS = ("stage1", "stage2", "stage3")
BN_MOMENTUM = 0.1


# ---------------------------------------------------------------------------
# Blocks (SPEC §3.1)
# ---------------------------------------------------------------------------
class ConvBnReLU(nn.Module):
    """A convolution without bias, BatchNorm, then an in-place ReLU.

    The children are called ``conv`` and ``bn`` so that the block's
    parameters are ``<prefix>.conv.weight`` and ``<prefix>.bn.*``
    (SPEC §3.1: CBR2d, CBR3d and, with a transposed convolution, DBR3d).
    """

    def __init__(self, conv: nn.Module, bn: nn.Module):
        super().__init__()
        self.conv = conv
        self.bn = bn

    def forward(self, x):
        return F.relu(self.bn(self.conv(x)), inplace=True)


def cbr2d(cin: int, cout: int, kernel: int, stride: int = 1, padding: int = 0) -> ConvBnReLU:
    """CBR2d: ``Conv2d(cin, cout, kernel)`` + ``BatchNorm2d`` + ReLU."""
    conv = nn.Conv2d(cin, cout, kernel, stride=stride, padding=padding, bias=False)
    return ConvBnReLU(conv, nn.BatchNorm2d(cout, momentum=BN_MOMENTUM))


def cbr3d(cin: int, cout: int, stride: int = 1) -> ConvBnReLU:
    """CBR3d of the U-Net: 3x3x3 kernel, padding 1, the given stride."""
    conv = nn.Conv3d(cin, cout, 3, stride=stride, padding=1, bias=False)
    return ConvBnReLU(conv, nn.BatchNorm3d(cout, momentum=BN_MOMENTUM))


def dbr3d(cin: int, cout: int) -> ConvBnReLU:
    """DBR3d: ``ConvTranspose3d`` (k 3, stride 2, padding 1, output padding
    1: each of D, H, W doubles; weight ``(cin, cout, 3, 3, 3)``, SPEC §13.7)."""
    deconv = nn.ConvTranspose3d(cin, cout, 3, stride=2, padding=1, output_padding=1, bias=False)
    return ConvBnReLU(deconv, nn.BatchNorm3d(cout, momentum=BN_MOMENTUM))


# ---------------------------------------------------------------------------
# Feature pyramid (SPEC §3.2)
# ---------------------------------------------------------------------------
class FeatureNet(nn.Module):
    """The three-level FPN shared by all views.

    ``forward(x)`` maps ``(B, 3, H, W)`` to ``{"stage1": (B, 4b, H/4, W/4),
    "stage2": (B, 2b, H/2, W/2), "stage3": (B, b, H, W)}`` with ``b`` the
    base width (8).  The top-down path is a nearest x2 upsampling plus a 1x1
    lateral convolution (with bias), and the heads have no BN or ReLU.
    """

    def __init__(self, base_channels: int = 8):
        super().__init__()
        b = base_channels
        # Attribute order = state_dict order = initialisation order.
        self.conv0 = nn.Sequential(cbr2d(3, b, 3, 1, 1), cbr2d(b, b, 3, 1, 1))
        self.conv1 = nn.Sequential(
            cbr2d(b, 2 * b, 5, 2, 2), cbr2d(2 * b, 2 * b, 3, 1, 1), cbr2d(2 * b, 2 * b, 3, 1, 1)
        )
        self.conv2 = nn.Sequential(
            cbr2d(2 * b, 4 * b, 5, 2, 2), cbr2d(4 * b, 4 * b, 3, 1, 1), cbr2d(4 * b, 4 * b, 3, 1, 1)
        )
        self.out1 = nn.Conv2d(4 * b, 4 * b, 1, bias=False)
        self.inner1 = nn.Conv2d(2 * b, 4 * b, 1, bias=True)
        self.inner2 = nn.Conv2d(b, 4 * b, 1, bias=True)
        self.out2 = nn.Conv2d(4 * b, 2 * b, 3, padding=1, bias=False)
        self.out3 = nn.Conv2d(4 * b, b, 3, padding=1, bias=False)
        self.out_channels = [4 * b, 2 * b, b]

    def forward(self, x):
        c0 = self.conv0(x)
        c1 = self.conv1(c0)
        c2 = self.conv2(c1)
        feats = {"stage1": self.out1(c2)}
        t2 = F.interpolate(c2, scale_factor=2, mode="nearest") + self.inner1(c1)
        feats["stage2"] = self.out2(t2)
        t3 = F.interpolate(t2, scale_factor=2, mode="nearest") + self.inner2(c0)
        feats["stage3"] = self.out3(t3)
        return feats


# ---------------------------------------------------------------------------
# Cost regulariser (SPEC §3.4)
# ---------------------------------------------------------------------------
class CostRegNet(nn.Module):
    """3-D U-Net, base width 8: ``(B', in_channels, D, h, w)`` to logits
    ``(B', 1, D, h, w)``.  D, h and w must be divisible by 8.  The skips add
    after the DBR block's ReLU; there is no ``conv8`` or ``conv10``."""

    def __init__(self, in_channels: int, base_channels: int = 8):
        super().__init__()
        b = base_channels
        self.conv0 = cbr3d(in_channels, b)
        self.conv1 = cbr3d(b, 2 * b, stride=2)
        self.conv2 = cbr3d(2 * b, 2 * b)
        self.conv3 = cbr3d(2 * b, 4 * b, stride=2)
        self.conv4 = cbr3d(4 * b, 4 * b)
        self.conv5 = cbr3d(4 * b, 8 * b, stride=2)
        self.conv6 = cbr3d(8 * b, 8 * b)
        self.conv7 = dbr3d(8 * b, 4 * b)
        self.conv9 = dbr3d(4 * b, 2 * b)
        self.conv11 = dbr3d(2 * b, b)
        self.prob = nn.Conv3d(b, 1, 3, stride=1, padding=1, bias=False)

    def forward(self, x):
        a0 = self.conv0(x)
        a2 = self.conv2(self.conv1(a0))
        a4 = self.conv4(self.conv3(a2))
        z = self.conv6(self.conv5(a4))
        z = a4 + self.conv7(z)
        z = a2 + self.conv9(z)
        z = a0 + self.conv11(z)
        return self.prob(z)


# ---------------------------------------------------------------------------
# Geometry (SPEC §4)
# ---------------------------------------------------------------------------
def fold_projection(cam: torch.Tensor) -> torch.Tensor:
    """``(B, 2, 4, 4)`` [extrinsic, intrinsic] to the 4x4 matrix of SPEC
    §4.2: rows 0-2 = ``K @ E[:3, :4]``, row 3 = ``E[3]``."""
    folded = cam[:, 0].clone()
    folded[:, :3, :4] = torch.matmul(cam[:, 1, :3, :3], cam[:, 0, :3, :4])
    return folded


def _pixel_grid(batch: int, height: int, width: int, like: torch.Tensor) -> torch.Tensor:
    """Homogeneous pixel coordinates ``(B, 3, h*w)``: rows x, y, 1, pixel
    centres at integers, row-major (SPEC §4.3); dtype and device of ``like``."""
    rows, cols = torch.meshgrid(
        torch.arange(height, dtype=like.dtype, device=like.device),
        torch.arange(width, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    cols, rows = cols.reshape(-1), rows.reshape(-1)
    return torch.stack((cols, rows, torch.ones_like(cols))).unsqueeze(0).repeat(batch, 1, 1)


def homography_warp(src_fea: torch.Tensor, src_proj: torch.Tensor, ref_proj: torch.Tensor,
                    depth: torch.Tensor) -> torch.Tensor:
    """Sample a source feature map at every reference pixel and hypothesis.

    ``src_fea`` ``(B, C, h, w)``; ``src_proj``, ``ref_proj`` folded ``(B, 4,
    4)`` matrices (``fold_projection``); ``depth`` ``(B, D, h, w)``.  Returns
    the warped volume ``(B, C, D, h, w)``.  Projection SPEC §4.2-§4.3 (with
    the exact-zero guard of §13.6), normalisation §4.4, bilinear sampling
    with zero padding and aligned corners §4.5.  Only ``src_fea`` receives a
    gradient.
    """
    batch, channels, height, width = src_fea.shape
    planes = depth.shape[1]
    with torch.no_grad():
        relative = torch.matmul(src_proj, torch.inverse(ref_proj))
        rot, trans = relative[:, :3, :3], relative[:, :3, 3:4]
        rays = torch.matmul(rot, _pixel_grid(batch, height, width, src_fea))      # (B, 3, hw)
        points = rays.unsqueeze(2).repeat(1, 1, planes, 1) * depth.view(batch, 1, planes, -1)
        points = points + trans.view(batch, 3, 1, 1)                              # (B, 3, D, hw)
        z = points[:, 2:3]
        z = torch.where(z == 0, z + 1e-5, z)
        uv = points[:, :2] / z
        u_n = uv[:, 0] / ((width - 1) / 2) - 1
        v_n = uv[:, 1] / ((height - 1) / 2) - 1
        grid = torch.stack((u_n, v_n), dim=3)                                     # (B, D, hw, 2)
    sampled = F.grid_sample(src_fea, grid.view(batch, planes * height, width, 2),
                            mode="bilinear", padding_mode="zeros", align_corners=True)
    return sampled.view(batch, channels, planes, height, width)


def make_multistage_proj(stage1):
    """Stage-1 cameras ``(..., 2, 4, 4)`` to the three stages' (SPEC §4.1):
    the intrinsic's rows 0-1 times 1, 2 and 4.  Takes numpy or torch."""
    out = {"stage1": stage1}
    for key, factor in (("stage2", 2), ("stage3", 4)):
        cams = stage1.clone() if torch.is_tensor(stage1) else stage1.copy()
        cams[..., 1, :2, :] = stage1[..., 1, :2, :] * factor
        out[key] = cams
    return out


# ---------------------------------------------------------------------------
# Hypotheses (SPEC §5.6)
# ---------------------------------------------------------------------------
def depth_hypotheses(previous: torch.Tensor, ndepth: int, interval, shape):
    """The hypotheses of one stage, before any resize.

    * Stage 1, ``previous`` = the depth list ``(B, L)``: ``ndepth`` planes
      from ``dv[:, 0]`` to ``dv[:, -1]`` inclusive, the same at every pixel of
      ``shape`` = (h, w); ``interval`` is not used; the returned bin width is
      batch 0's spacing.
    * Later stages, ``previous`` = the previous WTA depth ``(B, h', w')``:
      per pixel ``ndepth`` planes from ``d - ndepth/2 * interval`` to ``d +
      ndepth/2 * interval``; bin width ``ndepth * interval / (ndepth - 1)``.
      The caller resizes them to the stage (bilinear, align_corners=False).

    Returns ``(hypotheses (B, ndepth, h', w'), bin width as a 0-dim tensor)``.
    """
    steps = torch.arange(0, ndepth, device=previous.device, dtype=previous.dtype)
    if previous.dim() == 2:
        near, far = previous[:, 0], previous[:, -1]
        spacing = (far - near) / (ndepth - 1)
        planes = near.unsqueeze(1) + steps.reshape(1, -1) * spacing.unsqueeze(1)
        planes = planes.unsqueeze(-1).unsqueeze(-1).repeat(1, 1, shape[0], shape[1])
        return planes, spacing[0]
    near = previous - ndepth / 2 * interval
    far = previous + ndepth / 2 * interval
    spacing = (far - near) / (ndepth - 1)
    planes = near.unsqueeze(1) + steps.reshape(1, -1, 1, 1) * spacing.unsqueeze(1)
    return planes, (ndepth * interval) / (ndepth - 1)


# ---------------------------------------------------------------------------
# Cost construction (SPEC §5.1-§5.2, §1.3)
# ---------------------------------------------------------------------------
class LateCostAggregation(nn.Module):
    """The view-preserved cost: per source view, ``Conv3d_s(C -> 1)`` of the
    Hadamard product of the reference feature and the warped source feature;
    the N-1 results concatenated along channels in source order.  One
    convolution per stage (``cost_aggregation.prob.{s}``, SPEC §3.3)."""

    def __init__(self, in_channels):
        super().__init__()
        self.prob = nn.ModuleList(
            nn.Conv3d(c, 1, 3, stride=1, padding=1, bias=False) for c in in_channels
        )

    def forward(self, features, proj, depth, stage_idx):
        cams = torch.unbind(proj, 1)
        ref_matrix = fold_projection(cams[0])
        ref_volume = features[0].unsqueeze(2).repeat(1, 1, depth.shape[1], 1, 1)
        reduce = self.prob[stage_idx]
        costs = []
        for src_fea, src_cam in zip(features[1:], cams[1:]):
            warped = homography_warp(src_fea, fold_projection(src_cam), ref_matrix, depth)
            costs.append(reduce(ref_volume * warped))
            del warped
        if len(costs) == 1:
            return costs[0]
        return torch.cat(costs, dim=1)


def variance_cost(features, proj, depth):
    """Early aggregation (the CasMVSNet baseline of SPEC §1.3): the variance
    over all views of the reference and warped source features, ``(B, C, D,
    h, w)``, as ``E[x^2] - E[x]^2``."""
    cams = torch.unbind(proj, 1)
    ref_matrix = fold_projection(cams[0])
    views = len(features)
    ref_volume = features[0].unsqueeze(2).repeat(1, 1, depth.shape[1], 1, 1)
    total, total_sq = ref_volume, ref_volume ** 2
    for src_fea, src_cam in zip(features[1:], cams[1:]):
        warped = homography_warp(src_fea, fold_projection(src_cam), ref_matrix, depth)
        total = total + warped
        total_sq = total_sq + warped ** 2
        del warped
    return total_sq / views - (total / views) ** 2


# ---------------------------------------------------------------------------
# Depth head (SPEC §5.4-§5.5)
# ---------------------------------------------------------------------------
def _winner_take_all(prob, hypotheses):
    """The hypothesis of the most probable bin, the first one on ties (§13.15)."""
    _, best = torch.max(prob, dim=1, keepdim=True)
    return torch.gather(hypotheses, 1, best).squeeze(1)


def depth_head(logits, hypotheses, interval, multi_subset=False):
    """Logits ``(B', 1, D, h, w)`` to the stage's output dict.

    With ``multi_subset`` (N' > N_t, batch 1: ``B'`` view subsets, SPEC
    §5.4) each pixel takes depth and confidence from the subset whose
    maximum probability is highest; ``prob_volume`` keeps every subset.
    """
    logits = logits.squeeze(1)
    if multi_subset:
        prob = F.softmax(logits, dim=1)
        depths = _winner_take_all(prob, hypotheses.repeat(logits.shape[0], 1, 1, 1))
        peak, _ = torch.max(prob, dim=1)
        confidence, winner = torch.max(peak, dim=0)
        depth = torch.gather(depths, 0, winner.unsqueeze(0))
        confidence = confidence.unsqueeze(0)
    else:
        prob = torch.exp(F.log_softmax(logits, dim=1))
        depth = _winner_take_all(prob, hypotheses)
        confidence, _ = torch.max(prob, dim=1)
    return {"depth": depth, "photometric_confidence": confidence, "prob_volume": prob,
            "depth_values": hypotheses, "interval": interval}


# ---------------------------------------------------------------------------
# The network (SPEC §1.4)
# ---------------------------------------------------------------------------
class LAMVSNet(nn.Module):
    """The whole network.

    ``ndepths`` and ``depth_interval_ratio``: per-stage plane counts and
    interval ratios (DTU: 48/32/8 and 4/1/0.5).  ``train_view`` = N_t, the
    view count the U-Nets' first layer is built for (SPEC §13.5).
    ``aggregation``: ``"late"`` (the paper's model) or ``"variance"`` (the
    early-aggregation ablation: no per-view convolutions, each U-Net takes
    the feature channels, any number of views).
    """

    def __init__(self, ndepths=(48, 32, 8), depth_interval_ratio=(4, 1, 0.5), train_view=5,
                 aggregation="late", base_channels=8):
        super().__init__()
        if len(ndepths) != 3 or len(depth_interval_ratio) != 3:
            raise ValueError("three stages expected")
        if aggregation not in ("late", "variance"):
            raise ValueError("aggregation must be 'late' or 'variance', got %r" % (aggregation,))
        self.ndepths = list(ndepths)
        self.depth_interval_ratio = list(depth_interval_ratio)
        self.num_stage = 3
        self.train_view = train_view
        self.aggregation = aggregation
        self.feature = FeatureNet(base_channels)
        if aggregation == "late":
            self.cost_aggregation = LateCostAggregation(self.feature.out_channels)
            unet_inputs = [train_view - 1] * self.num_stage
        else:
            unet_inputs = list(self.feature.out_channels)
        self.cost_regularization = nn.ModuleList(CostRegNet(c, 8) for c in unet_inputs)

    def _fit_views(self, cost):
        """Adapt ``(B, N'-1, D, h, w)`` to the U-Net's N_t - 1 channels
        (SPEC §5.4).  Returns (U-Net input, whether it holds view subsets)."""
        views = cost.shape[1] + 1
        if views == self.train_view:
            return cost, False
        if views < self.train_view:
            fill = cost[:, 0:1].repeat(1, self.train_view - views, 1, 1, 1)
            return torch.cat([cost, fill], dim=1), False
        if cost.shape[0] != 1:
            raise ValueError("more views than train_view needs batch size 1 (SPEC §13.12)")
        fixed = self.train_view - 2
        subsets = [torch.cat((cost[:, :fixed], cost[:, fixed + q].unsqueeze(1)), dim=1)
                   for q in range(views - self.train_view + 1)]
        return torch.cat(subsets, dim=0), True

    def forward(self, imgs, proj_matrices, depth_values, collect=None):
        """Run the cascade (module docstring for the arguments and outputs).

        ``collect``: an optional dict that receives, per stage key,
        ``features_<key>`` (list over views), ``cost_<key>`` (the U-Net's
        input) and ``logits_<key>`` (its output).
        """
        base_interval = (depth_values[0, -1] - depth_values[0, 0]) / depth_values.size(1)
        per_view = [self.feature(imgs[:, v]) for v in range(imgs.size(1))]
        height, width = imgs.shape[-2:]

        outputs = {}
        previous = depth_values
        for s, key in enumerate(STAGE_KEYS[:self.num_stage]):
            scale = 2 ** (self.num_stage - 1 - s)
            shape = [height // scale, width // scale]
            feats = [f[key] for f in per_view]
            if s > 0:
                previous = previous.detach()
            hypotheses, interval = depth_hypotheses(
                previous, self.ndepths[s], self.depth_interval_ratio[s] * base_interval, shape)
            if s > 0:
                hypotheses = F.interpolate(hypotheses, shape, mode="bilinear", align_corners=False)

            subsets = False
            if self.aggregation == "late":
                cost, subsets = self._fit_views(
                    self.cost_aggregation(feats, proj_matrices[key], hypotheses, s))
            else:
                cost = variance_cost(feats, proj_matrices[key], hypotheses)
            logits = self.cost_regularization[s](cost)
            stage = depth_head(logits, hypotheses, interval, multi_subset=subsets)
            if collect is not None:
                collect["features_" + key] = feats
                collect["cost_" + key] = cost
                collect["logits_" + key] = logits
            previous = stage["depth"]
            outputs[key] = stage
            outputs.update(stage)
        return outputs


# ---------------------------------------------------------------------------
# Loss (SPEC §6.1)
# ---------------------------------------------------------------------------
def classification_loss(prob, hypotheses, interval, depth_gt, mask, weight):
    """One stage's cross-entropy against the one-hot bin holding the ground
    truth (all zero where no bin holds it), probabilities <= 0 floored at
    1e-4, mean over the ``mask`` pixels, times ``weight``."""
    gt = depth_gt.unsqueeze(1).expand_as(hypotheses)
    lower = ((hypotheses - interval / 2) <= gt).float()
    onehot = lower * ((hypotheses + interval / 2) > gt).float()
    prob = torch.where(prob <= 0.0, torch.zeros_like(prob) + 1e-4, prob)
    return -torch.sum(onehot * torch.log(prob), dim=1)[mask].mean() * weight


def lamvs_loss(outputs, depth_gt_ms, mask_ms, dlossw=(0.5, 1.0, 2.0)):
    """Total loss: the stages' classification losses weighted by ``dlossw``.
    ``depth_gt_ms``, ``mask_ms``: ``{"stageK": (B, h_k, w_k)}``; a pixel is
    supervised where its mask is > 0.5."""
    total = torch.tensor(0.0, dtype=torch.float32, device=mask_ms["stage1"].device)
    for key in (k for k in outputs if k.startswith("stage")):
        stage = outputs[key]
        s = int(key[len("stage"):]) - 1
        total = total + classification_loss(
            stage["prob_volume"], stage["depth_values"], stage["interval"],
            depth_gt_ms[key], mask_ms[key] > 0.5, dlossw[s])
    return total


def count_parameters(model: nn.Module):
    """(trainable parameters, {top-level module name: parameters}); SPEC §3.5
    has the expected numbers (926,312 for the DTU model)."""
    parts = {}
    for name, p in model.named_parameters():
        top = name.split(".")[0]
        parts[top] = parts.get(top, 0) + p.numel()
    return sum(parts.values()), parts
