"""PyTorch's train step split per part, beside `lamvs bench train --parts`.

    python3 scripts/torch_parts.py --size 128x160 [--views 5] [--threads 2] [--reps 3]
                                   [--warmup 1] [--wait-idle 20] [--json OUT.jsonl]
                                   [--ref reference]

The model, the inputs, the loss and the timed train step are the reference's
own, imported from `bench_torch.py` (`build`, `bench_network`), not copied:
first `bench_network(args, train=True)` times `--reps` steps after `--warmup`
(median, min, max, RSS, contention, as bench_torch.py reports them); then a
fresh `build` (same seed, so the same weights and inputs), one untimed step,
and one step split per part:

* Forward per part: pre/post forward hooks on `model.feature` (every view),
  `model.cost_aggregation` (per stage: its `stage_idx` argument) and each
  `model.cost_regularization[s]`, like bench_torch.py's `part_times` for
  inference, in train mode with the graph recorded.
* Backward per part: after the forward, the autograd graph is walked from
  each part call's outputs back to its inputs' `grad_fn`s (or to the
  parameters' AccumulateGrad nodes); every node reached is that part's (the
  first part to reach a node owns it; parts are walked in forward order, so
  FeatureNet owns its nodes before the cost construction walks into them).
  Each owned node gets a pre-hook and a post-hook (`Node.register_prehook` /
  `register_hook`) that read the clock; a node's time is post − pre, summed
  per part. On the CPU the autograd engine runs the nodes one at a time on
  the calling thread (intra-op parallel inside each), so these intervals do
  not overlap and add up; gradient-arrival hooks on the part's outputs and
  inputs would not, because the engine interleaves the parts (FeatureNet's
  nodes run last, after every stage). This is the counterpart of lamvs's
  node tags (autograd::tag). The hooks cost two Python calls per node
  (`parts_hooked_nodes` says how many); `rest` is the backward's time outside
  the owned nodes (loss, softmax, the engine).

Same JSON fields as lamvs: `parts_s` (forward per part, rest, loss,
backward, total), `parts_backward_s` (per part, rest, total) and
`parts_step_s` (forward + backward per part; rest; the measured total). The
hook-timed step is one run, so compare it with the other side's hook-timed
step, and the medians with the medians. A benchmark, not a test: nothing in
the test suites runs it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from time import perf_counter

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

PARTS = ["featurenet"] + ["cost_construction_stage%d" % (s + 1) for s in range(3)] + [
    "costregnet_stage%d" % (s + 1) for s in range(3)]


def tensors(x):
    """The tensors inside nested tuples / lists / dicts."""
    import torch
    if isinstance(x, torch.Tensor):
        return [x]
    if isinstance(x, dict):
        x = list(x.values())
    if isinstance(x, (list, tuple)):
        return [t for v in x for t in tensors(v)]
    return []


def train_step_parts(model, loss_fn, inp):
    """One train step split per part (see the module docstring)."""
    model.train()
    model.zero_grad(set_to_none=True)
    fwd = {p: 0.0 for p in PARTS}
    bwd = {p: 0.0 for p in PARTS}
    calls, t0 = [], {}

    def named(prefix, per_stage):
        def name(args):
            return prefix if per_stage is None else "%s_stage%d" % (prefix, per_stage(args) + 1)
        return name

    def pre(key):
        def f(m, a):
            t0[key] = perf_counter()
        return f

    def post(key, name):
        def f(m, a, o):
            n = name(a)
            fwd[n] += perf_counter() - t0[key]
            calls.append((n, a, o))
        return f

    hooked = [(model.feature, named("featurenet", None)),
              (model.cost_aggregation, named("cost_construction", lambda a: int(a[3])))]
    hooked += [(m, named("costregnet", (lambda s: lambda a: s)(s)))
               for s, m in enumerate(model.cost_regularization)]
    handles = []
    for i, (m, name) in enumerate(hooked):
        handles += [m.register_forward_pre_hook(pre(i)), m.register_forward_hook(post(i, name))]
    t = perf_counter()
    out = model(inp["imgs"], inp["proj"], inp["depth_values"])
    forward_s = perf_counter() - t
    for h in handles:
        h.remove()

    # Own each part's autograd nodes and hook them (outside the timed forward).
    owner, start = {}, {}

    def attach(node, part):
        def before(grad_outputs):
            start[node] = perf_counter()

        def after(grad_inputs, grad_outputs):
            bwd[part] += perf_counter() - start[node]

        node.register_prehook(before)
        node.register_hook(after)

    for part, args, outs in calls:
        stop = {t.grad_fn for t in tensors(args) if t.grad_fn is not None}
        stack = [t.grad_fn for t in tensors(outs) if t.grad_fn is not None]
        while stack:
            node = stack.pop()
            if node is None or node in stop or node in owner:
                continue
            owner[node] = part
            attach(node, part)
            stack.extend(n for n, _ in node.next_functions)
    del calls

    t = perf_counter()
    loss = loss_fn(out, inp["depth_gt"], inp["mask"])
    loss_s = perf_counter() - t
    t = perf_counter()
    loss.backward()
    backward_s = perf_counter() - t
    total_s = forward_s + loss_s + backward_s
    missing = [p for p in PARTS if p not in set(owner.values())]
    if missing:
        raise RuntimeError("no autograd nodes found for %s" % missing)
    n_nodes = len(owner)
    del owner, start, out, loss

    r4 = lambda v: round(v, 4)  # noqa: E731
    fwd_rest = forward_s - sum(fwd.values())
    bwd_rest = backward_s - sum(bwd.values())
    parts_s = {p: r4(fwd[p]) for p in PARTS}
    parts_s.update(rest=r4(fwd_rest), loss=r4(loss_s), backward=r4(backward_s), total=r4(total_s))
    parts_b = {p: r4(bwd[p]) for p in PARTS}
    parts_b.update(rest=r4(bwd_rest), total=r4(backward_s))
    parts_step = {p: r4(fwd[p] + bwd[p]) for p in PARTS}
    parts_step.update(rest=r4(fwd_rest + loss_s + bwd_rest), total=r4(total_s))
    return {"parts_s": parts_s, "parts_backward_s": parts_b, "parts_step_s": parts_step,
            "parts_hooked_nodes": n_nodes,
            "parts_note": "forward: module hooks; backward: pre/post hooks on each part's "
                          "autograd nodes (scripts/torch_parts.py)"}


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="128x160", help="image HxW (multiples of 32)")
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--train-view", type=int, default=5)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--wait-idle", type=float, default=20,
                    help="seconds to wait for a quiet machine before timing (0 = don't)")
    ap.add_argument("--ref", default=os.path.join(REPO, "reference"),
                    help="folder of bench_torch.py and lamvs_ref.py (default: reference/)")
    ap.add_argument("--json", help="append the record to this JSON-lines file")
    args = ap.parse_args()
    # What bench_torch.build / bench_network read beyond the flags above.
    args.impl, args.official_dir, args.aggregation, args.parts = "ref", None, "late", False

    sys.path.insert(0, os.path.abspath(args.ref))
    import torch
    import bench_torch as bt

    torch.set_num_threads(args.threads)
    rec = {"case": "train", "threads": torch.get_num_threads(), "torch": torch.__version__,
           "impl": args.impl, "aggregation": args.aggregation,
           "started": time.strftime("%Y-%m-%d %H:%M:%S"), "loadavg_start": os.getloadavg(),
           "size": args.size, "views": args.views, "batch": args.batch,
           "warmup": args.warmup, "reps": args.reps}
    res = bt.bench_network(args, train=True)
    model, loss_fn, inp = bt.build(args, args.views)
    model.train()
    model.zero_grad(set_to_none=True)
    loss_fn(model(inp["imgs"], inp["proj"], inp["depth_values"]),
            inp["depth_gt"], inp["mask"]).backward()   # untimed: primitives, allocator
    res.update(train_step_parts(model, loss_fn, inp))
    rec["result"] = res
    rec["loadavg_end"] = os.getloadavg()
    print(json.dumps(rec))
    sys.stderr.write("torch train step parts (s): fwd / bwd / step\n")
    fwd = dict(res["parts_s"])
    fwd["rest"] = round(fwd["rest"] + fwd["loss"], 4)
    fwd["total"] = round(fwd["total"] - fwd["backward"], 4)
    for p in PARTS + ["rest", "total"]:
        sys.stderr.write("  %-26s %8.4f %8.4f %8.4f\n" % (
            p, fwd[p], res["parts_backward_s"][p], res["parts_step_s"][p]))
    if args.json:
        with open(args.json, "a") as f:
            f.write(json.dumps(rec) + "\n")


if __name__ == "__main__":
    main()
