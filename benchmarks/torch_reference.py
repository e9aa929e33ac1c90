"""The same DistinaNet in PyTorch, timed like benchmarks/bench_model.py (the ratio's other side).

torchvision's ResNet (random init, BatchNorm in training mode as the JAX model's norm="batch")
+ the FPN of distinajax.models.fpn (P3-P5 top-down, P6 / P7 from C5, same layer names) + the
classification and box heads (4 x conv3x3 + ReLU, 256 wide) + the bottleneck distance head
(1x1 C->128 + ReLU, 3 x (3x3 conv + BN + ReLU), 3x3 output), 9 anchors per location.

train   one step: forward, IoU matching of the anchors to a few boxes, focal + smooth-L1 +
        Huber losses, backward, global-norm clip 0.1, Adam (as make_train_step)
infer   eval-mode forward, top-1000 decode and class-wise batched NMS on the same tensors
layers  (--layers-from JSON) each convolution shape of a `bench_model.py --layers` file
        alone: forward, input gradient, weight gradient
stages  (--train-stages) the train step cut after the backbone, the FPN and the heads
        (forward and backward of a mean-square loss on that stage's outputs), beside the
        whole step, in turns: benchmarks/bench_stages.py's other side

Median of --runs after --warmup, at torch.set_num_threads(--threads, default: all CPUs: what
XLA's CPU client uses); --omp-wait-policy sets OpenMP's waiting (see its help). --device cuda
runs on the GPU (cudnn.benchmark on, as XLA autotunes; every timing ends with
torch.cuda.synchronize), --dtype bfloat16 under torch.autocast. torch is imported lazily;
without it the script says how to get it.
It does not import jax or distinajax, so it runs in a separate venv:

    python3 -m venv /tmp/torchvenv && /tmp/torchvenv/bin/pip install torch torchvision
    /tmp/torchvenv/bin/python benchmarks/torch_reference.py --depths 18 50 --canvas 320x1024 \
        --batch 1 --out /tmp/torch_ref.json
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import platform
import resource
import statistics
import sys
import time

NUM_CLASSES = 8
RATIOS = (0.5, 1.0, 2.0)
SCALES = (1.0, 2 ** (1 / 3), 2 ** (2 / 3))
LEVELS = (3, 4, 5, 6, 7)
BOX_STDS = (0.1, 0.1, 0.2, 0.2)


def _import_torch():
    try:
        import torch
        import torchvision
    except ImportError:
        print("torch_reference.py needs torch and torchvision, which the project venv does not "
              "have. Make a separate one:\n  python3 -m venv /tmp/torchvenv && "
              "/tmp/torchvenv/bin/pip install torch torchvision\nand run this script with "
              "/tmp/torchvenv/bin/python.", file=sys.stderr)
        sys.exit(2)
    return torch, torchvision


def anchors_for(canvas, torch):
    """As distinajax.anchors.AnchorGenerator: [N, 4] x1y1x2y2, level, position, anchor."""
    out = []
    for lv in LEVELS:
        stride, size = 2**lv, 4.0 * 2**lv
        base = []
        for r in RATIOS:
            for s in SCALES:
                w = math.sqrt((size * s) ** 2 / r)
                h = w * r
                base.append((-w / 2, -h / 2, w / 2, h / 2))
        base = torch.tensor(base)
        gh, gw = -(-canvas[0] // stride), -(-canvas[1] // stride)
        cy = (torch.arange(gh) + 0.5) * stride
        cx = (torch.arange(gw) + 0.5) * stride
        yy, xx = torch.meshgrid(cy, cx, indexing="ij")
        shifts = torch.stack([xx, yy, xx, yy], -1).reshape(-1, 1, 4)
        out.append((shifts + base[None]).reshape(-1, 4))
    return torch.cat(out)


def build(depth: int, torch, torchvision):
    nn = torch.nn
    F = torch.nn.functional
    A = len(RATIOS) * len(SCALES)

    class Backbone(nn.Module):
        def __init__(self):
            super().__init__()
            r = getattr(torchvision.models, f"resnet{depth}")(weights=None)
            self.stem = nn.Sequential(r.conv1, r.bn1, r.relu, r.maxpool)
            self.layer1, self.layer2, self.layer3, self.layer4 = (
                r.layer1, r.layer2, r.layer3, r.layer4)
            exp = 1 if depth < 50 else 4
            self.channels = (128 * exp, 256 * exp, 512 * exp)

        def forward(self, x):
            x = self.layer1(self.stem(x))
            c3 = self.layer2(x)
            c4 = self.layer3(c3)
            c5 = self.layer4(c4)
            return c3, c4, c5

    class FPN(nn.Module):
        def __init__(self, c3, c4, c5, ch=256):
            super().__init__()
            self.P5_1, self.P5_2 = nn.Conv2d(c5, ch, 1), nn.Conv2d(ch, ch, 3, padding=1)
            self.P4_1, self.P4_2 = nn.Conv2d(c4, ch, 1), nn.Conv2d(ch, ch, 3, padding=1)
            self.P3_1, self.P3_2 = nn.Conv2d(c3, ch, 1), nn.Conv2d(ch, ch, 3, padding=1)
            self.P6 = nn.Conv2d(c5, ch, 3, stride=2, padding=1)
            self.P7_2 = nn.Conv2d(ch, ch, 3, stride=2, padding=1)

        def forward(self, c3, c4, c5):
            def up(x, like):
                x = F.interpolate(x, scale_factor=2, mode="nearest")
                return x[:, :, : like.shape[2], : like.shape[3]]

            p5 = self.P5_1(c5)
            p4 = self.P4_1(c4) + up(p5, c4)
            p3 = self.P3_1(c3) + up(p4, c3)
            p6 = self.P6(c5)
            return [self.P3_2(p3), self.P4_2(p4), self.P5_2(p5), p6, self.P7_2(F.relu(p6))]

    def trunk(ch=256, depth_=4):
        layers = []
        for _ in range(depth_):
            layers += [nn.Conv2d(ch, ch, 3, padding=1), nn.ReLU()]
        return nn.Sequential(*layers)

    class Head(nn.Module):
        def __init__(self, per_anchor, ch=256):
            super().__init__()
            self.trunk = trunk(ch)
            self.output = nn.Conv2d(ch, A * per_anchor, 3, padding=1)
            self.per_anchor = per_anchor

        def forward(self, x):
            y = self.output(self.trunk(x))  # [B, A*D, H, W] -> [B, H*W*A, D]
            b = y.shape[0]
            return y.permute(0, 2, 3, 1).reshape(b, -1, self.per_anchor)

    class DistanceHead(nn.Module):  # the bottleneck head
        def __init__(self, ch=256):
            super().__init__()
            mods = [nn.Conv2d(ch, 128, 1), nn.ReLU()]
            cin = 128
            for _ in range(3):
                mods += [nn.Conv2d(cin, ch, 3, padding=1, bias=False), nn.BatchNorm2d(ch),
                         nn.ReLU()]
                cin = ch
            self.body = nn.Sequential(*mods)
            self.output = nn.Conv2d(ch, A, 3, padding=1)

        def forward(self, x):
            y = self.output(self.body(x))
            return y.permute(0, 2, 3, 1).reshape(y.shape[0], -1)

    class DistinaNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.backbone = Backbone()
            self.fpn = FPN(*self.backbone.channels)
            self.classification = Head(NUM_CLASSES)
            self.regression = Head(4)
            self.distance = DistanceHead()
            prior = 0.01
            nn.init.zeros_(self.classification.output.weight)
            nn.init.constant_(self.classification.output.bias, -math.log((1 - prior) / prior))
            nn.init.zeros_(self.regression.output.weight)
            nn.init.zeros_(self.regression.output.bias)

        def forward(self, x):
            ps = self.fpn(*self.backbone(x))
            return (torch.cat([self.classification(p) for p in ps], 1),
                    torch.cat([self.regression(p) for p in ps], 1),
                    torch.cat([self.distance(p) for p in ps], 1))

    return DistinaNet()


def load_candidates(model, image, n: int, torch) -> None:
    """A fresh init scores every anchor at the prior (0.01, under the 0.05 threshold): small
    random output kernels and one shift of the class bias so that about `n` (anchor, class)
    scores per image pass it, loading decode and NMS as benchmarks/bench_model.py does."""
    with torch.no_grad():
        for head in (model.classification, model.regression):
            head.output.weight.normal_(0.0, 0.01)
        model.eval()
        cls = model(image)[0].float().reshape(image.shape[0], -1)
        kth = cls.sort(dim=1, descending=True).values[:, max(n, 1) - 1]
        thr = 0.05
        model.classification.output.bias += math.log(thr / (1 - thr)) - float(kth.median())


def encode(boxes, anchors, torch):
    aw, ah = anchors[:, 2] - anchors[:, 0], anchors[:, 3] - anchors[:, 1]
    ax, ay = anchors[:, 0] + 0.5 * aw, anchors[:, 1] + 0.5 * ah
    w = (boxes[:, 2] - boxes[:, 0]).clamp(min=1.0)
    h = (boxes[:, 3] - boxes[:, 1]).clamp(min=1.0)
    x, y = 0.5 * (boxes[:, 0] + boxes[:, 2]), 0.5 * (boxes[:, 1] + boxes[:, 3])
    d = torch.stack([(x - ax) / aw, (y - ay) / ah, torch.log(w / aw), torch.log(h / ah)], -1)
    return d / torch.tensor(BOX_STDS, device=d.device)


def loss_fn(outputs, batch, anchors, torch, torchvision):
    """Focal (alpha .25, gamma 2) + smooth L1 (beta 1/9) + Huber distance (delta .5), each
    normalised by the positives; IoU >= .5 positive, < .4 negative, in between ignored."""
    F = torch.nn.functional
    cls, box, dist = (o.float() for o in outputs)  # the loss in float32 under autocast too
    total = 0.0
    for i in range(cls.shape[0]):
        gt, labels, dists = batch["boxes"][i], batch["labels"][i], batch["distances"][i]
        iou = torchvision.ops.box_iou(anchors, gt)  # [N, M]
        best, idx = iou.max(1)
        pos, neg = best >= 0.5, best < 0.4
        target = torch.zeros_like(cls[i])
        target[pos, labels[idx[pos]]] = 1.0
        keep = pos | neg
        n_pos = pos.sum().clamp(min=1).float()
        l_cls = torchvision.ops.sigmoid_focal_loss(cls[i][keep], target[keep], 0.25, 2.0,
                                                   reduction="sum") / n_pos
        t_box = encode(gt[idx[pos]], anchors[pos], torch)
        l_box = F.smooth_l1_loss(box[i][pos], t_box, beta=1 / 9, reduction="sum") / n_pos
        l_dist = F.huber_loss(dist[i][pos], dists[idx[pos]], delta=0.5, reduction="sum") / n_pos
        total = total + l_cls + l_box + l_dist
    return total / cls.shape[0]


def synthetic(canvas, batch, torch):
    g = torch.Generator().manual_seed(0)
    h, w = canvas
    n = 3
    bw = (0.03 + 0.09 * torch.rand(batch, n, generator=g)) * w
    bh = (0.08 + 0.17 * torch.rand(batch, n, generator=g)) * h
    x1 = torch.rand(batch, n, generator=g) * (w - bw)
    y1 = torch.rand(batch, n, generator=g) * (h - bh)
    return {
        "image": torch.randn(batch, 3, h, w, generator=g),
        "boxes": torch.stack([x1, y1, x1 + bw, y1 + bh], -1),
        "labels": torch.randint(0, NUM_CLASSES, (batch, n), generator=g),
        "distances": 5 + 55 * torch.rand(batch, n, generator=g),
    }


def _status_mib(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def step_memory(fn) -> dict[str, float]:
    """RSS before one call and the high-water mark during it (VmHWM, reset through
    /proc/self/clear_refs just before): the step's transient memory is the difference."""
    before = _status_mib("VmRSS")
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        return {"rss_before_mib": round(before, 1)}
    fn()
    peak = _status_mib("VmHWM")
    return {"rss_before_mib": round(before, 1), "peak_rss_mib": round(peak, 1),
            "step_rss_rise_mib": round(peak - before, 1)}


def timed(fn, runs, warmup, sync=lambda: None):
    """Seconds of each of `runs` calls after `warmup`; `sync` waits for queued GPU work."""
    for _ in range(warmup):
        fn()
    sync()
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        sync()
        ts.append(time.perf_counter() - t0)
    return ts


def train_stages(model, image, train_step, autocast, rounds: int,
                 sync=lambda: None) -> dict[str, list]:
    """Seconds per call of each stage program, `rounds` each after two warm-up calls, in
    turns (a, b, c, d, d, c, b, a, ...): backbone, + FPN, + heads (each the forward and
    backward of the mean square of that stage's outputs) and the whole `train_step`."""

    def cut(forward):
        def run():
            model.train()
            model.zero_grad(set_to_none=True)
            with autocast():
                outs = forward()
            sum((o.float() ** 2).mean() for o in outs).backward()
        return run

    stages = {"backbone": cut(lambda: model.backbone(image)),
              "+ FPN": cut(lambda: model.fpn(*model.backbone(image))),
              "+ heads": cut(lambda: model(image)), "train step": train_step}
    for fn in stages.values():
        fn()
        fn()
    sync()
    names = list(stages)
    out: dict[str, list] = {n: [] for n in names}
    for r in range(rounds):
        for n in names if r % 2 == 0 else names[::-1]:
            t0 = time.perf_counter()
            stages[n]()
            sync()
            out[n].append(time.perf_counter() - t0)
    return out


def time_layers(spec: dict, runs: int, warmup: int, channels_last: bool, torch) -> list[dict]:
    """Every convolution shape of one `bench_model.py --layers` group, in PyTorch: forward,
    input gradient and weight gradient (what autograd's convolution backward runs), in the
    group's dtype (a bfloat16 group: bfloat16 tensors, what autocast hands a convolution),
    NCHW (or channels_last), ms medians. The shapes come from the JAX file, so the two sides
    time exactly the same convolutions."""
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16}[spec.get("dtype", "float32")]
    g_ = torch.Generator().manual_seed(0)
    rows = []
    with torch.no_grad():
        for e in spec["layers"]:
            b, h, w, cin = e["x"]
            k, s, pad, cout = e["k"], e["s"], e["p"], e["cout"]
            x = torch.randn(b, cin, h, w, generator=g_).to(dtype).contiguous(memory_format=fmt)
            wt = torch.randn(cout, cin, k, k, generator=g_).to(dtype).contiguous(
                memory_format=fmt)
            y = torch.nn.functional.conv2d(x, wt, stride=s, padding=pad)
            if list(y.shape) != [e["y"][0], e["y"][3], e["y"][1], e["y"][2]]:
                raise SystemExit(f"layer {e}: torch's output is {list(y.shape)} (NCHW), JAX's "
                                 f"{e['y']} (NHWC): the padding or stride differs")
            gy = torch.randn(y.shape, generator=g_).to(dtype).contiguous(memory_format=fmt)
            fns = {
                "fwd": lambda x=x, wt=wt, s=s, pad=pad: torch.nn.functional.conv2d(
                    x, wt, stride=s, padding=pad),
                "dx": lambda x=x, wt=wt, gy=gy, s=s, pad=pad: torch.nn.grad.conv2d_input(
                    x.shape, wt, gy, stride=s, padding=pad),
                "dw": lambda x=x, wt=wt, gy=gy, s=s, pad=pad: torch.nn.grad.conv2d_weight(
                    x, wt.shape, gy, stride=s, padding=pad),
            }
            rec = {key: e[key] for key in ("x", "k", "cout", "s", "p", "count")}
            for part, fn in fns.items():
                rec[f"{part}_ms"] = 1e3 * statistics.median(timed(fn, runs, warmup))
            rows.append(rec)
            print(f"  torch {e['x']} k{k} s{s} -> {cout} x{e['count']}: " + " ".join(
                f"{part} {rec[f'{part}_ms']:.1f}" for part in fns) + " ms", flush=True)
    return rows


def main_layers(args, torch, threads: int) -> None:
    with open(args.layers_from) as f:
        groups = json.load(f).get("layers") or []
    if not groups:
        raise SystemExit(f"{args.layers_from} has no 'layers' groups: write it with "
                         "benchmarks/bench_model.py --layers --out FILE")
    out = {"meta": {"date": dt.datetime.now().isoformat(timespec="seconds"),
                    "command": " ".join([os.path.basename(sys.executable), *sys.argv]),
                    "torch": torch.__version__, "threads": threads,
                    "cpu_identity": _cpu_identity(),
                    "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
                    "channels_last": args.channels_last,
                    "load_start": [round(x, 2) for x in os.getloadavg()]},
           "layers": []}
    for grp in groups:
        dtype = grp.get("dtype", "float32")
        print(f"torch ResNet-{grp['depth']} {grp['canvas']} batch {grp['batch']} {dtype}",
              flush=True)
        out["layers"].append({key: grp[key] for key in ("depth", "canvas", "batch")}
                             | {"dtype": dtype,
                                "rows": time_layers(grp, args.runs, args.warmup,
                                                    args.channels_last, torch)})
    out["meta"]["load_end"] = [round(x, 2) for x in os.getloadavg()]
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--depths", type=int, nargs="+", default=[18])
    p.add_argument("--canvas", nargs="+", default=["320x1024"])
    p.add_argument("--batch", type=int, nargs="+", default=[1])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=0, help="0: os.cpu_count()")
    p.add_argument("--no-infer", action="store_true")
    p.add_argument("--omp-wait-policy", default="", choices=["", "ACTIVE", "PASSIVE"],
                   help="OMP_WAIT_POLICY for torch's OpenMP threads when not already set "
                        "(default: OpenMP's own). On a busy shared machine spinning threads "
                        "slow torch 2-3x and PASSIVE is the fair choice; on a quiet one ACTIVE "
                        "is the fastest")
    p.add_argument("--parts", action="store_true",
                   help="also time the inference stages as benchmarks/profile_inference.py")
    p.add_argument("--parts-only", action="store_true", help="--parts, and nothing else")
    p.add_argument("--train-stages", action="store_true",
                   help="only the train step's stages (train_stages), --runs each")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--candidates", type=int, default=300,
                   help="(anchor, class) scores per image above the threshold, about (0: "
                        "the fresh init's, none)")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"],
                   help="bfloat16: forward and loss under torch.autocast")
    p.add_argument("--channels-last", action="store_true",
                   help="model and images in torch.channels_last (NHWC) memory format, as "
                        "PyTorch recommends for CPU bfloat16 (oneDNN's fast path)")
    p.add_argument("--layers-from", default="", metavar="JSON",
                   help="time each convolution of a `bench_model.py --layers --out JSON` file "
                        "alone (forward, input and weight gradient) instead of the model")
    p.add_argument("--out", default="")
    args = p.parse_args()
    if args.omp_wait_policy:  # read when torch loads
        os.environ.setdefault("OMP_WAIT_POLICY", args.omp_wait_policy)
    torch, torchvision = _import_torch()
    threads = args.threads or os.cpu_count()
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    if args.layers_from:
        main_layers(args, torch, threads)
        return
    dev = torch.device(args.device)
    cuda = dev.type == "cuda"
    if cuda:
        torch.backends.cudnn.benchmark = True  # XLA autotunes its convolutions too
    sync = torch.cuda.synchronize if cuda else (lambda: None)

    def autocast():
        return torch.autocast(device_type=dev.type, dtype=torch.bfloat16,
                              enabled=args.dtype == "bfloat16")

    rows = []
    meta = {"date": dt.datetime.now().isoformat(timespec="seconds"),
            "command": " ".join([os.path.basename(sys.executable), *sys.argv]),
            "host": platform.node(), "cpu_identity": _cpu_identity(), "torch": torch.__version__,
            "torchvision": torchvision.__version__, "threads": threads,
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
            "device": args.device, "dtype": args.dtype, "channels_last": args.channels_last,
            "load_start": [round(x, 2) for x in os.getloadavg()]}
    for depth in args.depths:
        for cv in args.canvas:
            h, w = (int(v) for v in cv.lower().split("x"))
            for bsz in args.batch:
                load0 = [round(x, 2) for x in os.getloadavg()]
                model = build(depth, torch, torchvision).to(dev)
                anchors = anchors_for((h, w), torch).to(dev)
                batch = {k: v.to(dev) for k, v in synthetic((h, w), bsz, torch).items()}
                if args.channels_last:
                    model = model.to(memory_format=torch.channels_last)
                    batch["image"] = batch["image"].contiguous(
                        memory_format=torch.channels_last)
                if args.candidates:
                    load_candidates(model, batch["image"], args.candidates, torch)
                opt = torch.optim.Adam(model.parameters(), lr=1e-4)

                def train_step(model=model, opt=opt, batch=batch, anchors=anchors):
                    model.train()
                    opt.zero_grad(set_to_none=True)
                    with autocast():
                        loss = loss_fn(model(batch["image"]), batch, anchors, torch,
                                       torchvision)
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(model.parameters(), 0.1)
                    opt.step()
                    return float(loss)

                def infer(model=model, batch=batch, anchors=anchors):
                    model.eval()
                    with torch.inference_mode(), autocast():
                        cls, box, dist = model(batch["image"])
                        cls, box, dist = cls.float(), box.float(), dist.float()
                        b, n, k = cls.shape
                        top, idx = cls.reshape(b, -1).topk(min(1000, n * k), 1)
                        out = []
                        for i in range(b):
                            a_idx, lab = idx[i] // k, idx[i] % k
                            d = box[i][a_idx] * torch.tensor(BOX_STDS, device=box.device)
                            an = anchors[a_idx]
                            aw, ah = an[:, 2] - an[:, 0], an[:, 3] - an[:, 1]
                            cx = an[:, 0] + 0.5 * aw + d[:, 0] * aw
                            cy = an[:, 1] + 0.5 * ah + d[:, 1] * ah
                            ww = torch.exp(d[:, 2].clamp(max=math.log(1000 / 16))) * aw
                            hh = torch.exp(d[:, 3].clamp(max=math.log(1000 / 16))) * ah
                            bx = torch.stack([cx - ww / 2, cy - hh / 2, cx + ww / 2,
                                              cy + hh / 2], 1)
                            s = torch.sigmoid(top[i])
                            keep = s > 0.05
                            kept = torchvision.ops.batched_nms(bx[keep], s[keep], lab[keep],
                                                               0.5)[:100]
                            out.append((bx[keep][kept], dist[i][a_idx][keep][kept]))
                    return out

                if args.train_stages:
                    st = train_stages(model, batch["image"], train_step, autocast, args.runs,
                                      sync)
                    rows.append({"depth": depth, "canvas": cv, "batch": bsz,
                                 "dtype": args.dtype, "channels_last": args.channels_last,
                                 "threads": threads, "train_stages_s": st})
                    print(f"torch ResNet-{depth} {cv} batch {bsz} stages, ms:",
                          {n: round(1e3 * statistics.median(v), 1) for n, v in st.items()},
                          flush=True)
                    continue
                parts = {}
                if args.parts or args.parts_only:
                    model.eval()
                    x = batch["image"]
                    with torch.inference_mode():
                        stages = {
                            "backbone": lambda m=model, x=x: m.backbone(x),
                            "+ FPN": lambda m=model, x=x: m.fpn(*m.backbone(x)),
                            "+ heads (forward)": lambda m=model, x=x: m(x),
                            "+ decode + NMS": lambda: infer(),
                        }
                        prev = 0.0
                        print(f"torch ResNet-{depth} {cv} batch {bsz}")
                        for name, fn in stages.items():
                            t = statistics.median(timed(fn, args.runs, args.warmup, sync))
                            parts[name] = t
                            print(f"  {name:28s} {t * 1e3:8.1f} ms  (stage "
                                  f"{1e3 * (t - prev):7.1f} ms)", flush=True)
                            prev = t
                if args.parts_only:
                    rows.append({"depth": depth, "canvas": cv, "batch": bsz,
                                 "infer_parts_cumulative_s": parts})
                    continue
                t_train = timed(train_step, args.runs, args.warmup, sync)
                mem = step_memory(train_step)  # after warm-up: Adam's state exists
                rec = {"depth": depth, "canvas": cv, "batch": bsz, "framework": "torch",
                       "device": args.device, "dtype": args.dtype,
                       "channels_last": args.channels_last,
                       "threads": threads, "train_s": statistics.median(t_train),
                       "train_runs": t_train, **mem}
                if parts:
                    rec["infer_parts_cumulative_s"] = parts
                if not args.no_infer:
                    t_inf = timed(infer, args.runs, args.warmup, sync)
                    rec.update(infer_s=statistics.median(t_inf), infer_runs=t_inf)
                rec.update(train_img_s=bsz / rec["train_s"],
                           process_peak_rss_mib=resource.getrusage(
                               resource.RUSAGE_SELF).ru_maxrss / 1024.0, load_before=load0,
                           load_after=[round(x, 2) for x in os.getloadavg()])
                rows.append(rec)
                print(f"torch ResNet-{depth} {cv} batch {bsz}: train {rec['train_s']:.3f} s"
                      f" ({rec['train_img_s']:.2f} img/s), infer "
                      f"{rec.get('infer_s', float('nan')):.3f} s; load {load0} -> "
                      f"{rec['load_after']}", flush=True)
    meta["load_end"] = [round(x, 2) for x in os.getloadavg()]
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"meta": meta, "rows": rows}, f, indent=1)



def _cpu_identity() -> dict:
    """distinajax.hardware.cpu_identity where distinajax imports (it is stdlib only), else
    the model name and flags read here: the PyTorch environment may lack the project."""
    try:
        from distinajax.hardware import cpu_identity

        return cpu_identity()
    except ImportError:
        fields: dict[str, str] = {}
        try:
            with open("/proc/cpuinfo") as f:
                for line in f:
                    if not line.strip():
                        break
                    key, _, value = line.partition(":")
                    fields[key.strip()] = value.strip()
        except OSError:
            pass
        flags = set(fields.get("flags", "").split())
        wanted = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16")
        return {"model": fields.get("model name", platform.processor()),
                "flags": [f for f in wanted if f in flags]}

if __name__ == "__main__":
    main()
