"""PyTorch CPU baselines for lamvs: the reference network and its kernels, timed.

One case per process, so that the peak RSS is the case's own:

    python3 reference/bench_torch.py --case train --size 128x160 [--threads 2] [--reps 5]
    python3 reference/bench_torch.py --case infer --size 512x640 [--parts]
    python3 reference/bench_torch.py --case micro [--threads 1]
    python3 reference/bench_torch.py --case flops --size 512x640
    python3 reference/bench_torch.py --case info  [--size 128x160]

* ``train``: ``model.train()``, gradients cleared, forward of ``--views``
  views, classification loss, backward; no optimiser step, BN on batch
  statistics.
* ``infer``: ``model.eval()`` forward under ``torch.no_grad()``.  With
  ``--parts`` one more, untimed-by-the-median pass is split with module hooks
  into FeatureNet, cost construction (all stages together), each stage's
  CostRegNet and the rest.
* ``micro``: single kernels on the network's shapes (mm, Conv3d forward and
  backward, the per-view Conv3d C->1, ConvTranspose3d, grid_sample, Conv2d,
  BN+ReLU) with GFLOP/s.  ``lamvs bench micro`` runs the same names.
* ``flops``: convolution FLOPs (2 per multiply-add) of one forward, by part,
  stage and layer, counted by forward hooks; the parameter count.  No timing.
* ``info``: the torch build and CPU capability, which aten kernel runs each
  convolution of the network (profiler) and which oneDNN implementation
  (oneDNN verbose output).

Protocol, shared with ``lamvs bench`` (same JSON field names, so that
``scripts/bench_vs_torch.sh`` can pair the records): ``--warmup`` untimed
runs, then ``--reps`` timed ones; the median, minimum and maximum of the wall
times (``time.perf_counter``).  Peak RSS is the kernel's VmHWM after it has
been reset through ``/proc/self/clear_refs`` once the model and inputs exist.
The machine may be shared, so each timed run also records the cores this
process kept busy (``own_cores``, about ``--threads`` when undisturbed), the
share of the CPUs other processes used (``others_cpu_frac``) and hypervisor
steal; before timing the script waits (``--wait-idle`` seconds at most) for
the others to quiet down.  Run timings under the machine's benchmark lock
(``flock "$BENCH_LOCK" python3 reference/bench_torch.py ...``).

Inputs are ``synthetic.make_scene`` scenes; weights the seeded default
initialisation with randomised BN affine parameters and running statistics
calibrated on a 128x160 scene (``synthetic.randomize_for_testing``), which
keeps activations away from denormals.  ``--json FILE`` appends the record
as one JSON line.  ``scripts/torch_parts.py`` imports ``build`` and
``bench_network`` for its per-part train-step split.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import tempfile
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from lamvs_ref import LAMVSNet, count_parameters, lamvs_loss  # noqa: E402
from synthetic import make_scene, parse_size, randomize_for_testing, scene_to_torch  # noqa: E402

NDEPTHS = [48, 32, 8]
RATIOS = [4.0, 1.0, 0.5]
DLOSSW = [0.5, 1.0, 2.0]
CALIBRATION_SIZE = (128, 160)


# ---------------------------------------------------------------------------
# Memory
# ---------------------------------------------------------------------------
def _proc_status_kib(field):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return -1


def rss_mib():
    """Resident set size now."""
    return _proc_status_kib("VmRSS") / 1024.0


def peak_rss_mib():
    """High-water mark of the resident set size (VmHWM)."""
    return _proc_status_kib("VmHWM") / 1024.0


def reset_peak_rss():
    """Set VmHWM back to the current RSS (Linux 4.0 and later); False where
    the kernel does not allow it."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


# ---------------------------------------------------------------------------
# Contention on a shared machine
# ---------------------------------------------------------------------------
def _cpu_ticks():
    """(busy, steal, total) clock ticks over all CPUs, from /proc/stat."""
    with open("/proc/stat") as f:
        fields = [int(x) for x in f.readline().split()[1:]]
    user, nice, system, idle, iowait, irq, softirq, steal = (fields + [0] * 8)[:8]
    busy = user + nice + system + irq + softirq
    return busy, steal, busy + idle + iowait + steal


class Contention:
    """Context manager measuring, over its body: ``wall`` seconds, the cores
    this process used (``own_cores``), the share of all CPUs used by other
    processes (``others_frac``) and the share lost to steal (``steal_frac``)."""

    def __enter__(self):
        self._ticks = _cpu_ticks()
        self._cpu = time.process_time()
        self._t = time.perf_counter()
        return self

    def __exit__(self, *exc):
        ticks, cpu, t = _cpu_ticks(), time.process_time(), time.perf_counter()
        per_s = os.sysconf("SC_CLK_TCK")
        cpus = os.cpu_count() or 1
        self.wall = max(t - self._t, 1e-9)
        own = cpu - self._cpu
        busy = (ticks[0] - self._ticks[0]) / per_s
        self.own_cores = own / self.wall
        self.others_frac = max(0.0, busy - own) / (cpus * self.wall)
        self.steal_frac = (ticks[1] - self._ticks[1]) / per_s / (cpus * self.wall)
        return False


def wait_until_idle(max_wait_s, threshold=0.10, window_s=2.0):
    """Wait until other processes use less than ``threshold`` of the CPUs for
    one ``window_s`` window, or ``max_wait_s`` has passed.  Returns (seconds
    waited, the last window's busy share)."""
    start = time.perf_counter()
    while True:
        with Contention() as c:
            time.sleep(window_s)
        waited = time.perf_counter() - start
        if c.others_frac < threshold or waited > max_wait_s:
            return round(waited, 1), round(c.others_frac, 3)


def time_runs(fn, warmup, reps):
    """``warmup`` untimed calls, then ``reps`` timed ones: median, min and max
    wall seconds, every run's time and its contention figures."""
    for _ in range(warmup):
        fn()
    times, own, others, steal = [], [], [], []
    for _ in range(reps):
        with Contention() as c:
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        own.append(round(c.own_cores, 2))
        others.append(round(c.others_frac, 3))
        steal.append(round(c.steal_frac, 3))
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times),
            "runs_s": [round(t, 4) for t in times], "own_cores": own,
            "others_cpu_frac": others, "steal_frac": steal}


# ---------------------------------------------------------------------------
# Network cases
# ---------------------------------------------------------------------------
def build(args, views):
    """(model with test weights, loss function, inputs) for a network case.

    ``args`` needs ``seed``, ``impl`` (``"ref"`` or ``"official"`` with
    ``official_dir``), ``train_view``, ``aggregation``, ``size`` and
    ``batch``; the scene has ``views`` views.
    """
    torch.manual_seed(args.seed)
    if args.impl == "official":
        sys.path.insert(0, os.path.abspath(args.official_dir))
        from loss import mvs_loss  # the authors' code, not part of this repository
        from networks.mvsnet import MVSNet

        model = MVSNet(NDEPTHS, RATIOS, train_view=args.train_view)

        def loss_fn(out, gt, mask):
            return mvs_loss(out, gt, mask, dlossw=DLOSSW)
    else:
        model = LAMVSNet(NDEPTHS, RATIOS, train_view=args.train_view,
                         aggregation=args.aggregation)

        def loss_fn(out, gt, mask):
            return lamvs_loss(out, gt, mask, dlossw=DLOSSW)
    calib = scene_to_torch(make_scene(*CALIBRATION_SIZE, n_views=args.train_view, seed=args.seed))
    randomize_for_testing(model, args.seed, calib=calib)
    height, width = parse_size(args.size)
    inputs = scene_to_torch(make_scene(height, width, n_views=views, seed=args.seed),
                            batch=args.batch)
    return model, loss_fn, inputs


def bench_network(args, train):
    """Time the train step (``train=True``) or the inference pass; with
    ``args.parts`` (inference only) add the per-part split of one more pass.
    Also reads ``wait_idle``, ``warmup`` and ``reps`` from ``args``."""
    model, loss_fn, inputs = build(args, args.views)
    if train:
        model.train()

        def step():
            model.zero_grad(set_to_none=True)
            out = model(inputs["imgs"], inputs["proj"], inputs["depth_values"])
            loss_fn(out, inputs["depth_gt"], inputs["mask"]).backward()
    else:
        model.eval()

        def step():
            with torch.no_grad():
                model(inputs["imgs"], inputs["proj"], inputs["depth_values"])
    rss_before = rss_mib()
    waited = wait_until_idle(args.wait_idle) if args.wait_idle > 0 else None
    peak_reset = reset_peak_rss()
    result = time_runs(step, args.warmup, args.reps)
    result["waited_for_idle_s_and_busy_frac"] = waited
    result["rss_before_mib"] = round(rss_before, 1)
    result["peak_rss_mib"] = round(peak_rss_mib(), 1)
    result["peak_rss_note"] = ("process VmHWM during warm-up + timed runs" if peak_reset
                               else "clear_refs unavailable: VmHWM includes setup")
    if args.parts and not train:
        result["parts_s"] = part_times(model, inputs)
    return result


def part_times(model, inputs):
    """Wall seconds of one eval forward per part, from pre/post forward
    hooks: ``featurenet`` (every view), ``cost_construction`` (every stage),
    ``costregnet_stage{1,2,3}``, ``rest`` and ``total``."""
    spent, started = {}, {}

    def before(name):
        def hook(module, args):
            started[name] = time.perf_counter()
        return hook

    def after(name):
        def hook(module, args, output):
            spent[name] = spent.get(name, 0.0) + time.perf_counter() - started[name]
        return hook

    parts = [("featurenet", model.feature)]
    if hasattr(model, "cost_aggregation"):
        parts.append(("cost_construction", model.cost_aggregation))
    parts += [("costregnet_stage%d" % (s + 1), m) for s, m in enumerate(model.cost_regularization)]
    handles = []
    for name, module in parts:
        handles.append(module.register_forward_pre_hook(before(name)))
        handles.append(module.register_forward_hook(after(name)))
    model.eval()
    with torch.no_grad():
        t = time.perf_counter()
        model(inputs["imgs"], inputs["proj"], inputs["depth_values"])
        total = time.perf_counter() - t
    for h in handles:
        h.remove()
    spent["rest"] = total - sum(spent.values())
    spent["total"] = total
    return {k: round(v, 4) for k, v in spent.items()}


# ---------------------------------------------------------------------------
# FLOPs
# ---------------------------------------------------------------------------
def conv_flops(module, x, y):
    """2 x the multiply-adds of one convolution call, biases not counted.  A
    transposed convolution is counted as every input element scattering
    into C_out x kernel taps (the cropped border included)."""
    taps = 1
    for k in module.kernel_size:
        taps *= k
    if isinstance(module, (nn.ConvTranspose2d, nn.ConvTranspose3d)):
        return 2 * x.numel() * module.out_channels * taps // module.groups
    return 2 * y.numel() * (module.in_channels // module.groups) * taps


def flop_count(args):
    height, width = parse_size(args.size)
    model = LAMVSNet(NDEPTHS, RATIOS, train_view=args.train_view,
                     aggregation=args.aggregation).eval()
    inputs = scene_to_torch(make_scene(height, width, n_views=args.views, seed=args.seed))
    by_part_stage, by_layer = {}, {}
    stage_of_scale = {1: "stage3 (1/1)", 2: "stage2 (1/2)", 4: "stage1 (1/4)"}

    def counter(name):
        def hook(module, args_, output):
            flops = conv_flops(module, args_[0], output)
            if name.startswith("feature."):
                key = ("featurenet", stage_of_scale.get(height // output.shape[-2], "?"))
            elif name.startswith("cost_aggregation."):
                key = ("cost_construction_conv", "stage%d" % (int(name.split(".")[2]) + 1))
            else:
                key = ("costregnet", "stage%d" % (int(name.split(".")[1]) + 1))
            by_part_stage[key] = by_part_stage.get(key, 0) + flops
            by_layer[name] = by_layer.get(name, 0) + flops
        return hook

    handles = [m.register_forward_hook(counter(n)) for n, m in model.named_modules()
               if isinstance(m, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose3d))]
    with torch.no_grad():
        model(inputs["imgs"], inputs["proj"], inputs["depth_values"])
    for h in handles:
        h.remove()

    # The cost construction's other work, estimated: per source view and
    # stage C*D*h*w warped elements, each a 4-tap bilinear gather (about 7
    # flops) and one product.
    sources = args.views - 1
    warp = {}
    for s, (channels, planes, scale) in enumerate(zip([32, 16, 8], NDEPTHS, [4, 2, 1])):
        elements = sources * channels * planes * (height // scale) * (width // scale)
        warp["stage%d" % (s + 1)] = {"warped_elements": elements,
                                     "approx_flops_warp_plus_product": 8 * elements}

    parts = {}
    for (part, stage), flops in by_part_stage.items():
        parts.setdefault(part, {})[stage] = flops
    part_totals = {p: sum(v.values()) for p, v in parts.items()}
    cost_and_reg = {}
    for (part, stage), flops in by_part_stage.items():
        if part in ("cost_construction_conv", "costregnet"):
            cost_and_reg[stage] = cost_and_reg.get(stage, 0) + flops
    total = sum(part_totals.values())
    params, params_by_part = count_parameters(model)
    return {"size": args.size, "views": args.views, "conv_gflop_total": total / 1e9,
            "conv_gflop_by_part": {p: v / 1e9 for p, v in part_totals.items()},
            "conv_gflop_by_part_stage": {p: {s: v / 1e9 for s, v in sorted(d.items())}
                                         for p, d in parts.items()},
            "conv_gflop_cost_plus_reg_by_stage": {s: v / 1e9
                                                  for s, v in sorted(cost_and_reg.items())},
            "featurenet_gflop_per_view": part_totals["featurenet"] / args.views / 1e9,
            "cost_construction_non_conv": warp,
            "per_layer_gflop": {n: v / 1e9 for n, v in by_layer.items()},
            "parameters": params, "parameters_by_part": params_by_part,
            "train_step_estimate_gflop": 3 * total / 1e9}


# ---------------------------------------------------------------------------
# Micro-benchmarks
# ---------------------------------------------------------------------------
KERNEL_OPS = ("mkldnn_convolution", "slow_conv3d_forward", "slow_conv_transpose3d",
              "_slow_conv2d_forward", "slow_conv_dilated3d", "_nnpack", "grid_sampler_2d",
              "addmm", "aten::mm", "native_batch_norm", "convolution_backward")


def which_kernels(fn):
    """The aten kernels of ``KERNEL_OPS`` that one call of ``fn`` runs."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    names = {e.key for e in prof.key_averages()}
    found = sorted(n for n in names if any(op in n for op in KERNEL_OPS))
    if "aten::_convolution" in names and not any("conv" in n for n in found):
        found.append("onednn (called inside aten::_convolution)")  # e.g. transposed convolutions
    return found


def micro(args):
    results = {}
    torch.manual_seed(0)
    if args.wait_idle > 0:
        results["waited_for_idle_s_and_busy_frac"] = wait_until_idle(args.wait_idle)

    def run(name, fn, flops=None, warmup=3, min_reps=5, min_time=1.0, max_reps=200):
        """Time ``fn`` for at least ``min_reps`` calls and ``min_time`` seconds."""
        for _ in range(warmup):
            fn()
        times, start = [], time.perf_counter()
        with Contention() as c:
            while len(times) < min_reps or time.perf_counter() - start < min_time:
                t = time.perf_counter()
                fn()
                times.append(time.perf_counter() - t)
                if len(times) >= max_reps:
                    break
        median = statistics.median(times)
        rec = {"median_ms": median * 1e3, "min_ms": min(times) * 1e3, "reps": len(times),
               "own_cores": round(c.own_cores, 2), "others_cpu_frac": round(c.others_frac, 3),
               "kernels": which_kernels(fn)}
        if flops:
            rec["gflop"] = flops / 1e9
            rec["gflops_per_s"] = flops / median / 1e9
        results[name] = rec
        speed = "  %7.1f GFLOP/s" % (flops / median / 1e9) if flops else ""
        print("  %-58s %9.3f ms%s  (others %.0f%%) %s" % (
            name, median * 1e3, speed, 100 * c.others_frac, ",".join(rec["kernels"])), flush=True)

    with torch.no_grad():
        for n in (1024, 2048):
            a, b = torch.randn(n, n), torch.randn(n, n)
            run("mm %dx%d fp32" % (n, n), lambda: torch.mm(a, b), 2 * n ** 3)

    # The U-Net's first stride-2 layer at stage 1 of 512x640: forward and backward.
    down = nn.Conv3d(8, 16, 3, stride=2, padding=1, bias=False)
    x = torch.randn(1, 8, 48, 128, 160, requires_grad=True)
    grad_y = torch.randn_like(down(x))
    forward_flops = 2 * grad_y.numel() * 8 * 27

    def forward_backward():
        down.zero_grad(set_to_none=True)
        x.grad = None
        down(x).backward(grad_y)

    run("Conv3d 8->16 k3 s2 fwd+bwd (1,8,48,128,160)", forward_backward, 3 * forward_flops)
    with torch.no_grad():
        run("Conv3d 8->16 k3 s2 fwd (1,8,48,128,160)", lambda: down(x), forward_flops)

    with torch.no_grad():
        convs = [  # (name, module, input shape, flops)
            ("Conv3d 32->1 k3 p1 fwd (1,32,48,128,160)",  # stage-1 per-view cost convolution
             nn.Conv3d(32, 1, 3, padding=1, bias=False), (1, 32, 48, 128, 160),
             2 * 48 * 128 * 160 * 32 * 27),
            ("Conv3d 8->1 k3 p1 fwd (1,8,8,512,640)",  # the same at stage 3 of 512x640
             nn.Conv3d(8, 1, 3, padding=1, bias=False), (1, 8, 8, 512, 640),
             2 * 8 * 512 * 640 * 8 * 27),
            ("Conv3d 4->8 k3 p1 fwd (1,4,8,512,640)",  # first U-Net layer, stage 3 of 512x640
             nn.Conv3d(4, 8, 3, padding=1, bias=False), (1, 4, 8, 512, 640),
             2 * 8 * 8 * 512 * 640 * 4 * 27),
        ]
        for name, conv, shape, flops in convs:
            inp = torch.randn(*shape)
            run(name, lambda: conv(inp), flops)
        # Transposed convolutions: the deepest one of stage 1, and one level up at stage 2.
        for cin, cout, shape in ((64, 32, (1, 64, 6, 16, 20)), (16, 8, (1, 16, 16, 128, 160))):
            deconv = nn.ConvTranspose3d(cin, cout, 3, stride=2, padding=1, output_padding=1,
                                        bias=False)
            inp = torch.randn(*shape)
            name = "ConvTranspose3d %d->%d k3 s2 fwd (%s)" % (cin, cout, ",".join(map(str, shape)))
            run(name, lambda: deconv(inp), 2 * inp.numel() * cout * 27)
        # One source view's stage-1 warp: 48 planes of a (1, 32, 128, 160) feature map.
        feature = torch.randn(1, 32, 128, 160)
        grid = torch.rand(1, 48 * 128, 160, 2) * 2.2 - 1.1
        sample_name = "grid_sample bilinear (1,32,128,160) x 48 planes fwd"
        run(sample_name, lambda: F.grid_sample(feature, grid, mode="bilinear",
                                               padding_mode="zeros", align_corners=True))
        results[sample_name]["gsamples_per_s"] = (
            32 * 48 * 128 * 160 / results[sample_name]["median_ms"] / 1e6)
    feature_g = torch.randn(1, 32, 128, 160, requires_grad=True)
    grad_out = torch.randn(1, 32, 48 * 128, 160)

    def sample_forward_backward():
        feature_g.grad = None
        F.grid_sample(feature_g, grid, mode="bilinear", padding_mode="zeros",
                      align_corners=True).backward(grad_out)

    run("grid_sample bilinear (1,32,128,160) x 48 planes fwd+bwd", sample_forward_backward)
    with torch.no_grad():
        for cin in (3, 32):  # FeatureNet's first layer, and out3
            conv = nn.Conv2d(cin, 8, 3, padding=1, bias=False)
            inp = torch.randn(1, cin, 512, 640)
            run("Conv2d %d->8 k3 p1 fwd (1,%d,512,640)" % (cin, cin), lambda: conv(inp),
                2 * 512 * 640 * 8 * cin * 9)
        bn = nn.BatchNorm3d(8).eval()  # on a stage-3 U-Net activation
        inp = torch.randn(1, 8, 8, 512, 640)
        run("BatchNorm3d(eval)+ReLU (1,8,8,512,640)", lambda: F.relu(bn(inp)))
    return results


# ---------------------------------------------------------------------------
# Build and kernel information
# ---------------------------------------------------------------------------
@contextlib.contextmanager
def capture_stdout_fd():
    """Collect what native code writes to file descriptor 1 (oneDNN's verbose
    lines) into ``box["text"]``."""
    sys.stdout.flush()
    saved = os.dup(1)
    sink = tempfile.TemporaryFile(mode="w+b")
    os.dup2(sink.fileno(), 1)
    box = {}
    try:
        yield box
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        sink.seek(0)
        box["text"] = sink.read().decode(errors="replace")
        sink.close()


def info(args):
    from torch.profiler import ProfilerActivity, profile

    res = {"torch": torch.__version__, "num_threads": torch.get_num_threads(),
           "cpu_capability": torch.backends.cpu.get_cpu_capability(),
           "mkldnn_available": torch.backends.mkldnn.is_available(),
           "mkldnn_enabled": torch.backends.mkldnn.enabled,
           "mkl_available": torch.backends.mkl.is_available(),
           "openmp_available": torch.backends.openmp.is_available()}
    print(torch.__config__.show())
    print(torch.__config__.parallel_info())
    for key, value in res.items():
        print("%s: %s" % (key, value))
    model, loss_fn, inputs = build(args, args.views)

    # Which aten kernel each convolution of an eval forward runs: oneDNN
    # (mkldnn_convolution) or PyTorch's own vol2col + GEMM paths, chosen per
    # call from the shapes.
    conv_kernels = ("mkldnn_convolution", "slow_conv3d_forward", "slow_conv_transpose3d",
                    "_slow_conv2d_forward", "thnn_conv2d", "slow_conv_dilated3d", "_nnpack")
    model.eval()
    with torch.no_grad():
        with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            model(inputs["imgs"], inputs["proj"], inputs["depth_values"])
    rows = [{"op": e.key, "input_shapes": str(e.input_shapes[:2]), "calls": e.count,
             "self_ms": round(e.self_cpu_time_total / 1e3, 2)}
            for e in prof.key_averages(group_by_input_shape=True)
            if any(k in e.key for k in conv_kernels)]
    rows.sort(key=lambda r: -r["self_ms"])
    res["conv_kernels_eval_forward"] = rows
    print("\n== conv kernels of one eval forward at %s (self time, profiler overhead included)"
          % args.size)
    for r in rows:
        print("  %-28s %-70s x%-3d %9.1f ms"
              % (r["op"], r["input_shapes"], r["calls"], r["self_ms"]))

    model.train()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        out = model(inputs["imgs"], inputs["proj"], inputs["depth_values"])
        loss_fn(out, inputs["depth_gt"], inputs["mask"]).backward()
    print("\n== aten ops of one train step at %s (top 30 by self CPU time)" % args.size)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=30))
    top = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)[:25]
    res["top_aten_ops_train"] = [{"op": e.key, "calls": e.count,
                                  "self_ms": round(e.self_cpu_time_total / 1e3, 1)} for e in top]

    # oneDNN's primitive and implementation per call, from its verbose output.
    model.eval()
    with capture_stdout_fd() as box:
        with torch.backends.mkldnn.verbose(torch.backends.mkldnn.VERBOSE_ON):
            with torch.no_grad():
                model(inputs["imgs"], inputs["proj"], inputs["depth_values"])
    implementations = {}
    for line in box["text"].splitlines():
        fields = line.split(",")
        if len(fields) > 6 and fields[0] == "onednn_verbose" and "exec" in fields:
            i = fields.index("exec")
            key = "%s %s" % (fields[i + 2], fields[i + 3])
            implementations[key] = implementations.get(key, 0) + 1
    res["onednn_primitives_eval_forward"] = implementations
    print("\n== oneDNN primitive/implementation: call count (eval forward at %s)" % args.size)
    for key, count in sorted(implementations.items()):
        print("  %-60s %d" % (key, count))
    return res


# ---------------------------------------------------------------------------
def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", required=True, choices=["train", "infer", "micro", "flops", "info"])
    ap.add_argument("--size", default="128x160", help="image HxW (multiples of 32)")
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--train-view", type=int, default=5)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parts", action="store_true", help="infer: add the per-part time split")
    ap.add_argument("--aggregation", default="late", choices=["late", "variance"],
                    help="late = LAMVSNet, variance = the CasMVSNet-style ablation")
    ap.add_argument("--impl", default="ref", choices=["ref", "official"])
    ap.add_argument("--official-dir", help="the authors' code, unpacked, for --impl official")
    ap.add_argument("--wait-idle", type=float, default=300,
                    help="before timing, wait up to this many seconds until other processes "
                         "use < 10%% of the CPUs (0 = do not wait)")
    ap.add_argument("--json", help="append the record to this JSON-lines file")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    rec = {"case": args.case, "threads": torch.get_num_threads(), "torch": torch.__version__,
           "impl": args.impl, "aggregation": args.aggregation,
           "started": time.strftime("%Y-%m-%d %H:%M:%S"), "loadavg_start": os.getloadavg()}
    if args.case != "micro":
        rec.update({"size": args.size, "views": args.views, "batch": args.batch})
    if args.case in ("train", "infer"):
        rec.update({"warmup": args.warmup, "reps": args.reps})
        rec["result"] = bench_network(args, train=(args.case == "train"))
    elif args.case == "micro":
        rec["result"] = micro(args)
    elif args.case == "flops":
        rec["result"] = flop_count(args)
    else:
        rec["result"] = info(args)
    rec["loadavg_end"] = os.getloadavg()
    print(json.dumps(rec, indent=1 if args.case == "flops" else None))
    if args.json:
        with open(args.json, "a") as f:
            f.write(json.dumps(rec) + "\n")


if __name__ == "__main__":
    main()
