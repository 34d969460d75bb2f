"""Write a golden case of the PyTorch reference, or re-run one.

    python3 reference/export_case.py --out DIR [--seed 0] [--size 64x96] [--views 5]
                                     [--train-view 5] [--intermediates] [--no-grads]
                                     [--threads 2]
    python3 reference/export_case.py --check DIR
    python3 reference/export_case.py --check DIR --official AUTHORS_CODE_DIR

A golden case is what lamvs's network is compared with (``mvs::golden``,
``lamvs forward CASE``; the committed ones are in ``tests/fixtures/golden``,
whose README has the command lines that made them).  ``--out`` builds the
synthetic scene of ``--seed`` (``synthetic.make_scene``), the seeded test
weights (``synthetic.randomize_for_testing``, BN calibrated on an N_t-view
scene of the same seed), runs the reference once in eval mode and, when
N' <= N_t, once in train mode with the loss and its backward, and writes into
DIR (``.npy`` little-endian, C order, float32 unless noted):

  weights.safetensors          every parameter and buffer, official state_dict names
  imgs.npy                     (N, 3, H, W) in [0, 1], view 0 the reference
  proj_stage{1,2,3}.npy        (N, 2, 4, 4) [extrinsic, stage intrinsic] (SPEC §4.1)
  depth_values.npy             (192,) the depth list
  depth_gt_stage{k}.npy        (1, h_k, w_k) reference depth (mm)
  mask_stage{k}.npy            (1, h_k, w_k) 1 = supervised
  {eval,train}_stage{k}_{depth,confidence,prob_volume,hypotheses}.npy
  {eval,train}_intervals.npy   (3,) the loss's bin width per stage
  {eval,train}_loss.npy        (1,) total loss (eval: only when N' <= N_t)
  grads.safetensors            d train_loss / d parameter (unless --no-grads)
  bn_after_train.safetensors   BN buffers after the train pass
  eval_stage{k}_{features,cost,logits}.npy   with --intermediates: per-view
                               features, the U-Net's input and its logits
  manifest.json                every file with shape, dtype and meaning; the
                               run's settings and the conventions followed

The train pass runs after the eval pass from the same weights.  ``--check
DIR`` loads DIR's weights and inputs, re-runs both passes and prints the
largest difference of every output (exit status 1 if any exceeds 1e-4);
with ``--official`` it runs the authors' ``networks.mvsnet.MVSNet`` from
that folder instead of this reference.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import torch
from safetensors.torch import load_file, save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from lamvs_ref import LAMVSNet, lamvs_loss  # noqa: E402
from synthetic import make_scene, parse_size, randomize_for_testing, scene_to_torch  # noqa: E402

NDEPTHS = [48, 32, 8]
RATIOS = [4.0, 1.0, 0.5]
DLOSSW = [0.5, 1.0, 2.0]
STAGES = ("stage1", "stage2", "stage3")
OUTPUT_FIELDS = (  # (key of the stage dict, file name part, description)
    ("depth", "depth", "winner-take-all depth (mm)"),
    ("photometric_confidence", "confidence", "probability of the winning hypothesis"),
    ("prob_volume", "prob_volume", "softmax over the hypotheses"),
    ("depth_values", "hypotheses", "per-pixel depth hypotheses (mm)"),
)

# What a re-implementation has to match, in short; docs/SPEC.md has the details.
CONVENTIONS = {
    "network": "LAMVSNet, reference/lamvs_ref.py (SPEC §3): FeatureNet base 8 giving 32/16/8 "
               "channels at 1/4, 1/2, 1/1; per stage and source view, the warped source feature "
               "times the reference feature reduced by cost_aggregation.prob.{s} (Conv3d C->1, "
               "3x3x3, padding 1, no bias); the N-1 costs concatenated in source order; "
               "CostRegNet (in = train_view-1); probabilities exp(log_softmax); depth = hypothesis "
               "of the first maximum; confidence = maximum probability (SPEC §5.1-§5.5).",
    "proj_matrices": "(N,2,4,4): [0] world-to-camera extrinsic, [1][:3,:3] intrinsic at the "
                     "stage's resolution, zeros elsewhere. M = [K E[:3,:4]; E[3]] per view, "
                     "T = M_src inverse(M_ref); pixel (x, y) = (column, row); point = T[:3,:3] "
                     "(x, y, 1) d + T[:3,3]; a z of exactly 0 becomes 1e-5 "
                     "(SPEC §4.2, §4.3, §13.6).",
    "grid_sample": "bilinear, zero padding, align_corners=True; u_n = u/((w-1)/2) - 1, "
                   "v_n = v/((h-1)/2) - 1 (SPEC §4.4, §4.5).",
    "hypotheses": "base interval = (dv[-1] - dv[0]) / len(dv), from batch 0. Stage 1: 48 planes "
                  "from dv[0] to dv[-1] inclusive at every pixel. Stage s > 1: around the previous "
                  "WTA depth d (detached), nd planes from d - nd/2*iv to d + nd/2*iv, iv = ratio * "
                  "base interval, bin width nd*iv/(nd-1), resized bilinearly (align_corners=False) "
                  "to the stage (SPEC §5.6).",
    "flexible_views": "N' = N_t as is; N' < N_t: source 1's cost repeated to fill the channels; "
                      "N' > N_t (batch 1): subsets [c_1 .. c_{N_t-2}, c_{N_t-1+q}] for q = 0 .. "
                      "N'-N_t through the U-Net as a batch, softmax, each pixel from the subset "
                      "with the highest maximum probability, prob_volume keeping every subset "
                      "(SPEC §5.4).",
    "batchnorm": "eps 1e-5, momentum 0.1; eval uses the running statistics; train normalises with "
                 "the batch statistics (biased variance) of each call and updates the running ones "
                 "with the unbiased variance; FeatureNet is called once per view "
                 "(SPEC §3.1, §13.3).",
    "deconv": "ConvTranspose3d(k 3, stride 2, padding 1, output padding 1, no bias), weight "
              "(C_in, C_out, 3, 3, 3); U-Net skip added after the block's ReLU "
              "(SPEC §3.4, §13.7).",
    "featurenet": "nearest x2 top-down path plus 1x1 lateral convolutions with bias (inner1, "
                  "inner2); heads out1 (1x1), out2, out3 (3x3, padding 1) without bias, BN or ReLU "
                  "(SPEC §3.2).",
    "loss": "per stage, one-hot bin k where h_k - I/2 <= gt < h_k + I/2 (I the stage's bin width); "
            "probabilities <= 0 replaced by 1e-4; mean over mask > 0.5 of -sum one-hot * log p; "
            "total 0.5 L1 + 1 L2 + 2 L3 (SPEC §6.1).",
    "gt_downsampling": "depth_gt and mask per stage are the full-resolution arrays taken "
                       "[::4, ::4], [::2, ::2] and as they are (SPEC §7.2).",
}


def _numpy(t):
    return t.detach().cpu().contiguous().numpy()


class CaseWriter:
    """Writes the case's files and keeps the manifest's file list."""

    def __init__(self, folder):
        self.folder = folder
        self.files = {}
        os.makedirs(folder, exist_ok=True)

    def array(self, name, value, desc):
        value = np.ascontiguousarray(value)
        np.save(os.path.join(self.folder, name + ".npy"), value)
        self.files[name + ".npy"] = {"shape": list(value.shape), "dtype": str(value.dtype),
                                     "desc": desc}

    def tensors(self, file_name, named, desc):
        named = {k: v.detach().contiguous() for k, v in named.items()}
        save_file(named, os.path.join(self.folder, file_name))
        dtypes = sorted({str(v.dtype).replace("torch.", "") for v in named.values()})
        self.files[file_name] = {"format": "safetensors", "tensors": len(named), "desc": desc,
                                 "dtypes": dtypes}


def run_pass(model, inputs, train, collect=None):
    """The eval pass (``train=False``: eval mode, no graph) or the train pass
    (train mode, loss, backward).  The loss is computed only when there is
    one probability volume per sample (not for N' > N_t).  Returns
    ``(outputs, loss or None)``."""
    model.train(train)
    model.zero_grad(set_to_none=True)
    with torch.set_grad_enabled(train):
        outputs = model(inputs["imgs"], inputs["proj"], inputs["depth_values"], collect=collect)
        loss = None
        if outputs["stage1"]["prob_volume"].shape[0] == inputs["imgs"].shape[0]:
            loss = lamvs_loss(outputs, inputs["depth_gt"], inputs["mask"], dlossw=DLOSSW)
        if train and loss is not None:
            loss.backward()
    return outputs, loss


def write_pass(writer, tag, outputs, loss):
    for s in STAGES:
        for key, part, desc in OUTPUT_FIELDS:
            writer.array("%s_%s_%s" % (tag, s, part), _numpy(outputs[s][key]), desc)
    intervals = np.array([float(outputs[s]["interval"]) for s in STAGES], np.float32)
    writer.array(tag + "_intervals", intervals, "per-stage bin width of the loss (mm)")
    if loss is not None:
        writer.array(tag + "_loss", np.array([loss.item()], np.float32), "total loss")


def export(args):
    height, width = parse_size(args.size)
    scene = make_scene(height, width, n_views=args.views, seed=args.seed)
    inputs = scene_to_torch(scene)
    if args.views == args.train_view:
        calib = inputs
    else:  # BN is calibrated in the training setting: N_t views of the same seed
        calib = scene_to_torch(make_scene(height, width, n_views=args.train_view, seed=args.seed))
    torch.manual_seed(args.seed)
    model = LAMVSNet(NDEPTHS, RATIOS, train_view=args.train_view)
    randomize_for_testing(model, args.seed, calib=calib)

    w = CaseWriter(args.out)
    w.tensors("weights.safetensors", model.state_dict(),
              "weights and BN buffers, official state_dict names")
    w.array("imgs", scene["imgs"], "(N,3,H,W) in [0,1], view 0 the reference")
    for s in STAGES:
        w.array("proj_" + s, scene["proj"][s], "(N,2,4,4) [extrinsic, stage intrinsic]")
        w.array("depth_gt_" + s, scene["depth_gt"][s][None], "(1,h,w) ground-truth depth (mm)")
        w.array("mask_" + s, scene["mask"][s][None], "(1,h,w) supervised where > 0.5")
    w.array("depth_values", scene["depth_values"], "(L,) depth list (mm)")

    collect = {} if args.intermediates else None
    outputs, loss = run_pass(model, inputs, train=False, collect=collect)
    write_pass(w, "eval", outputs, loss)
    if collect is not None:
        for s in STAGES:
            per_view = np.concatenate([_numpy(f) for f in collect["features_" + s]])
            w.array("eval_%s_features" % s, per_view, "(N,C,h,w) FeatureNet output per view")
            w.array("eval_%s_cost" % s, _numpy(collect["cost_" + s]),
                    "(Q,train_view-1,D,h,w) U-Net input, after fitting N' to N_t")
            w.array("eval_%s_logits" % s, _numpy(collect["logits_" + s]),
                    "(Q,1,D,h,w) U-Net output")

    scalars = {"eval_loss": None if loss is None else loss.item()}
    has_train = args.views <= args.train_view
    if has_train:
        outputs, loss = run_pass(model, inputs, train=True)
        write_pass(w, "train", outputs, loss)
        scalars["train_loss"] = loss.item()
        if not args.no_grads:
            w.tensors("grads.safetensors", {k: p.grad for k, p in model.named_parameters()},
                      "d train_loss / d parameter, official names")
        w.tensors("bn_after_train.safetensors", dict(model.named_buffers()),
                  "BN running_mean, running_var, num_batches_tracked after the train pass")

    manifest = {
        "format": "lamvsnet-golden-v1",
        "seed": args.seed, "image_hw": [height, width], "views": args.views,
        "train_view": args.train_view, "ndepths": NDEPTHS, "depth_interval_ratio": RATIOS,
        "dlossw": DLOSSW, "batch": 1, "torch_version": torch.__version__,
        "passes": {
            "eval": "model.eval() under torch.no_grad(): BN running statistics",
            "train": "model.train(): BN batch statistics, forward, loss and backward, after the "
                     "eval pass from the same weights"
                     + ("" if has_train else " (not run: N' > train_view has no loss)"),
        },
        "scalars": scalars,
        "file_format": "*.npy: NumPy arrays, little-endian, C order, float32 unless the file "
                       "list says otherwise; *.safetensors: tensors under the official "
                       "state_dict names (num_batches_tracked int64).",
        "tolerance_hint": "a float32 re-implementation should reach about 1e-5 absolute on "
                          "probabilities and confidences, 1e-5 relative on the loss, 1e-4 relative "
                          "on gradients; winner-take-all depths may differ where two hypotheses "
                          "nearly tie, and such a pixel moves the next stage's hypotheses there.",
        "conventions": CONVENTIONS,
        "files": w.files,
    }
    with open(os.path.join(args.out, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=1)
    size = sum(os.path.getsize(os.path.join(args.out, n)) for n in os.listdir(args.out))
    print("wrote %d files (%.2f MB) to %s; eval loss %s, train loss %s" % (
        len(w.files) + 1, size / 2 ** 20, args.out, scalars.get("eval_loss"),
        scalars.get("train_loss")))


def _authors_model(folder, manifest):
    """The authors' MVSNet from their code in ``folder``, called like ours."""
    sys.path.insert(0, os.path.abspath(folder))
    from networks.mvsnet import MVSNet  # the authors' code, not part of this repository

    model = MVSNet(manifest["ndepths"], manifest["depth_interval_ratio"],
                   train_view=manifest["train_view"])
    forward = model.forward
    model.forward = lambda imgs, proj, dv, collect=None: forward(imgs, proj, dv)
    return model


def check(folder, official=None):
    """Re-run the case in ``folder``; print every output's largest absolute
    difference and return the worst one."""
    with open(os.path.join(folder, "manifest.json")) as f:
        manifest = json.load(f)

    def load(name):
        return torch.from_numpy(np.load(os.path.join(folder, name + ".npy")))

    if official:
        model = _authors_model(official, manifest)
    else:
        model = LAMVSNet(manifest["ndepths"], manifest["depth_interval_ratio"],
                         train_view=manifest["train_view"])
    model.load_state_dict(load_file(os.path.join(folder, "weights.safetensors")), strict=True)
    inputs = {"imgs": load("imgs")[None],
              "proj": {s: load("proj_" + s)[None] for s in STAGES},
              "depth_values": load("depth_values")[None],
              "depth_gt": {s: load("depth_gt_" + s) for s in STAGES},
              "mask": {s: load("mask_" + s) for s in STAGES}}
    worst = 0.0
    for tag in ("eval", "train"):
        if tag + "_stage1_depth.npy" not in manifest["files"]:
            continue
        outputs, loss = run_pass(model, inputs, train=(tag == "train"))
        for s in STAGES:
            for key, part, _ in OUTPUT_FIELDS:
                name = "%s_%s_%s" % (tag, s, part)
                if name + ".npy" not in manifest["files"]:
                    continue  # pruned from the case
                diff = (outputs[s][key].detach() - load(name)).abs().max().item()
                worst = max(worst, diff)
                print("%-5s %s %-12s max|diff| %.3e" % (tag, s, part, diff))
        if loss is not None and tag + "_loss.npy" in manifest["files"]:
            diff = abs(loss.item() - load(tag + "_loss").reshape(-1)[0].item())
            worst = max(worst, diff)
            print("%-5s loss %.6f  |diff| %.3e" % (tag, loss.item(), diff))
        if tag == "train" and "grads.safetensors" in manifest["files"]:
            ref = load_file(os.path.join(folder, "grads.safetensors"))
            diff = max((p.grad - ref[k]).abs().max().item() for k, p in model.named_parameters())
            worst = max(worst, diff)
            print("train grads max|diff| %.3e" % diff)
    print("worst %.3e" % worst)
    return worst


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="folder to write the case into")
    ap.add_argument("--check", metavar="DIR", help="re-run the reference on the case in DIR")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", default="64x96", help="HxW, multiples of 32")
    ap.add_argument("--views", type=int, default=5, help="views N' given to the network")
    ap.add_argument("--train-view", type=int, default=5, help="N_t the U-Nets are built for")
    ap.add_argument("--intermediates", action="store_true",
                    help="also write each stage's features, U-Net input and logits (eval pass)")
    ap.add_argument("--no-grads", action="store_true", help="do not write grads.safetensors")
    ap.add_argument("--official", metavar="DIR",
                    help="with --check: run the authors' code, unpacked in DIR, instead")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.check:
        sys.exit(0 if check(args.check, args.official) < 1e-4 else 1)
    if not args.out:
        ap.error("--out or --check is required")
    export(args)


if __name__ == "__main__":
    main()
