"""Training-step benchmark of the EPOS network: step time and peak memory with full vs gathered heads, and
images/s of a training step at the demo size.

Part 1 runs, for m = 1, 8, 30 objects at n = 64 fragments and 480x640 input (flags change all of these), one
SGD training step (forward, three-part loss, backward, update) with the fragment and coordinate heads computed
either densely for all objects ("full", 4mn+m+1 channels at every pixel) or only for the GT object at foreground
pixels ("gathered"). Part 2 reports images/s of the gathered training step for MobileNetV3 at the demo size.
Part 3 trains ``configs/demo.yaml`` itself for a few steps through the CLI (data rendered on the fly by the
DataModule's workers, augmentation, logging) and reports images/s with data included, after a warm-up.
Every configuration runs in its own subprocess so that its peak memory is its own: on CUDA
``torch.cuda.max_memory_allocated``, on CPU the process's peak resident set size (``resource.getrusage``), reported
as the increase over the state just before the first step (coarse on CPU: the allocator reuses freed blocks), next
to the exact size of the head outputs of one forward. Batches are random tensors in the data contract
(``--fg-fraction`` of the pixels foreground, spread over the objects); data loading is not included.

Usage::

    python scripts/bench_train.py                       # defaults above, on CUDA if available
    python scripts/bench_train.py --height 240 --width 320 --objects 1 8 --steps 2
    python scripts/bench_train.py --backbone efficientnet_lite0 --output-stride 8 --skip-demo --demo-config ''
    python scripts/bench_train.py --precision-only       # the demo's step: float32 against bfloat16 autocast
    python scripts/bench_train.py --precision-loop 3     # the same through the CLI, data included, 3 rounds each

``--precision-only`` times the demo's network (EfficientNet-Lite0, m = ``--demo-objects``, n = 16, demo size,
trainable batch norm, Adam) one training step in float32, one under bfloat16 autocast (what
``trainer.precision: bf16-mixed`` does), alternating, in this one process, and prints both medians and their ratio.
``--precision-loop R`` runs part 3 (the demo config through the CLI, data rendered on the fly) R times with
``trainer.precision`` 32-true and R times with bf16-mixed, alternating, and prints the images/s of each round and the
ratio of the medians: the step alone leaves out the rendering workers that share the cores with it.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import torch

from epos_lightning.errors import run_command
from epos_lightning.model import EposNet, epos_loss, foreground_index, gather_dense


def _batch(batch_size: int, height: int, width: int, m: int, n: int, fg_fraction: float, device) -> dict:
    g = torch.Generator().manual_seed(0)
    h, w = height // 4, width // 4
    fg = torch.rand(batch_size, h, w, generator=g) < fg_fraction
    obj = torch.randint(1, m + 1, (batch_size, h, w), generator=g) * fg
    return {
        "image": torch.rand(batch_size, 3, height, width, generator=g).to(device),
        "obj_label": obj.to(device),
        "frag_label": torch.randint(0, n, (batch_size, h, w), generator=g).to(device),
        "frag_coords": (torch.rand(batch_size, h, w, 3, generator=g) - 0.5).to(device),
    }


def _median(times: list[float]) -> float:
    return sorted(times)[len(times) // 2]


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kilobytes


def run_single(args) -> dict:
    """One configuration in this process; returns its measurements."""
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    # frozen batch-norm statistics, as in the paper (and needed for a batch of 1)
    net = EposNet(args.m, args.fragments, backbone=args.backbone, output_stride=args.output_stride or None,
                  freeze_bn=True).to(device).train()
    opt = torch.optim.SGD(net.parameters(), lr=1e-4, momentum=0.9)
    batch = _batch(args.batch, args.height, args.width, args.m, args.fragments, args.fg_fraction, device)

    def step():
        opt.zero_grad(set_to_none=True)
        if args.mode == "gathered":
            out = net.forward_train(batch["image"], batch["obj_label"])
        else:
            out = gather_dense(net(batch["image"]), foreground_index(batch["obj_label"], args.m))
        loss = epos_loss(out, batch["obj_label"], batch["frag_label"], batch["frag_coords"]).total
        loss.backward()
        opt.step()
        return float(loss)

    cuda = device.type == "cuda"
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated() / 2**20
    else:
        base = _rss_mb()
    step()  # warm-up (also allocates the optimiser state)
    times = []
    for _ in range(args.steps):
        if cuda:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        step()
        if cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    peak = torch.cuda.max_memory_allocated() / 2**20 if cuda else _rss_mb()
    t = _median(times)
    # Exact size of the head outputs (float32) of one forward: what the two modes differ in.
    pixels = args.batch * (args.height // 4) * (args.width // 4)
    channels = 4 * args.m * args.fragments + args.m + 1
    if args.mode == "full":
        head_mb = channels * pixels * 4 / 2**20
    else:
        fg = int(foreground_index(batch["obj_label"], args.m).shape[0])
        head_mb = ((args.m + 1) * pixels + 4 * args.fragments * fg) * 4 / 2**20
    return {"m": args.m, "mode": args.mode, "step_s": t, "img_per_s": args.batch / t, "peak_mb": peak,
            "step_mb": peak - base, "channels": channels, "head_mb": head_mb}


def _child(args, **over) -> dict:
    cmd = [sys.executable, __file__, "--single", "--device", args.device,
           "--backbone", over.get("backbone", args.backbone),
           "--output-stride", str(over.get("output_stride", args.output_stride)),
           "--fragments", str(over.get("fragments", args.fragments)), "--height", str(over.get("height", args.height)),
           "--width", str(over.get("width", args.width)), "--batch", str(over.get("batch", args.batch)),
           "--steps", str(args.steps), "--fg-fraction", str(args.fg_fraction), "--threads", str(args.threads),
           "--m", str(over["m"]), "--mode", over["mode"]]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        return {"m": over["m"], "mode": over["mode"], "error": (res.stderr.strip().splitlines() or ["?"])[-1]}
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--backbone", default="mobilenet_v3_large")
    p.add_argument("--output-stride", type=int, default=0,
                   help="encoder output stride of the EfficientNet-Lite backbones (8 or 16; 0: the backbone's default)")
    p.add_argument("--objects", type=int, nargs="+", default=[1, 8, 30])
    p.add_argument("--fragments", type=int, default=64)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--steps", type=int, default=3, help="timed steps after one warm-up step (median reported)")
    p.add_argument("--fg-fraction", type=float, default=0.25)
    p.add_argument("--threads", type=int, default=0,
                   help="torch CPU threads (0: torch default; use 1 on a machine shared with other jobs, where "
                        "oversubscribed OpenMP threads make steps several times slower)")
    p.add_argument("--demo-height", type=int, default=240)
    p.add_argument("--demo-width", type=int, default=320)
    p.add_argument("--demo-batch", type=int, default=4)
    p.add_argument("--demo-objects", type=int, default=7)
    p.add_argument("--skip-demo", action="store_true")
    p.add_argument("--demo-config", default="configs/demo.yaml", help="config of part 3 ('' skips it)")
    p.add_argument("--demo-config-steps", type=int, default=20, help="timed steps of part 3 (after 5 warm-up)")
    p.add_argument("--precision-only", action="store_true",
                   help="only the demo's step in float32 against bfloat16 autocast")
    p.add_argument("--precision-loop", type=int, default=0, metavar="R",
                   help="only part 3, R rounds each in 32-true and bf16-mixed, alternating")
    # internal: run one configuration and print JSON
    p.add_argument("--single", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--m", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--mode", choices=["full", "gathered"], default="gathered", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.single:
        print(json.dumps(run_single(args)))
        return

    if args.precision_only:
        _precision_compare(args)
        return
    if args.precision_loop:
        _precision_loop(args)
        return
    threads = args.threads or torch.get_num_threads()
    device_name = torch.cuda.get_device_name() if args.device.startswith("cuda") else f"CPU ({threads} threads)"
    mem = "peak CUDA memory allocated" if args.device.startswith("cuda") else "peak RSS"
    stride = f" OS{args.output_stride}" if args.output_stride else ""
    print(f"# bench_train: {args.backbone}{stride}, n={args.fragments}, {args.height}x{args.width}, "
          f"batch {args.batch}, {device_name}, fg fraction {args.fg_fraction}, median of {args.steps} steps")
    print(f"| m | channels | heads | step time (s) | {mem} (MiB) | step increase (MiB) | head outputs (MiB) |")
    print("|---:|---:|---|---:|---:|---:|---:|")
    for m in args.objects:
        for mode in ("full", "gathered"):
            r = _child(args, m=m, mode=mode)
            if "error" in r:
                print(f"| {m} | {4 * m * args.fragments + m + 1} | {mode} | failed: {r['error']} | | | |")
            else:
                print(f"| {m} | {r['channels']} | {mode} | {r['step_s']:.3f} | {r['peak_mb']:.0f} | {r['step_mb']:.0f} "
                      f"| {r['head_mb']:.1f} |")
            sys.stdout.flush()
    if not args.skip_demo:
        r = _child(args, m=args.demo_objects, mode="gathered", backbone="mobilenet_v3_large", output_stride=0,
                   height=args.demo_height, width=args.demo_width, batch=args.demo_batch)
        if "error" in r:
            print(f"\ndemo training step failed: {r['error']}")
        else:
            print(f"\ndemo training step (mobilenet_v3_large, gathered, m={args.demo_objects}, n={args.fragments}, "
                  f"{args.demo_height}x{args.demo_width}, batch {args.demo_batch}): {r['img_per_s']:.2f} images/s "
                  f"({r['step_s']:.3f} s/step, network only, no data loading)")
    if args.demo_config:
        ips, per_step, bs = _demo_config_throughput(args.demo_config, args.demo_config_steps)
        print(f"{args.demo_config} through the CLI (data rendered on the fly, batch {bs}): {ips:.2f} images/s "
              f"({per_step:.3f} s/step over {args.demo_config_steps} steps after 5 warm-up, data included)")


def _precision_compare(args) -> None:
    """The demo's training step in float32 and under bfloat16 autocast, alternating; medians and their ratio."""
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    m, n, B = args.demo_objects, 16, args.demo_batch
    net = EposNet(m, n, backbone="efficientnet_lite0", freeze_bn=False).to(device).train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    batch = _batch(B, args.demo_height, args.demo_width, m, n, args.fg_fraction, device)

    def step(bf16: bool) -> float:
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            out = net.forward_train(batch["image"], batch["obj_label"])
            loss = epos_loss(out, batch["obj_label"], batch["frag_label"], batch["frag_coords"]).total
        loss.backward()
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter() - t0

    step(False), step(True)  # warm-up, optimiser state
    times = {False: [], True: []}
    for _ in range(max(args.steps, 1)):
        for bf16 in (False, True):
            times[bf16].append(step(bf16))
    fp32, bf16 = _median(times[False]), _median(times[True])
    print(f"# demo training step (efficientnet_lite0, m={m}, n={n}, {args.demo_height}x{args.demo_width}, batch {B}, "
          f"{args.device}, {torch.get_num_threads()} threads), median of {len(times[False])} alternating steps")
    print(f"float32 {fp32:.3f} s, bfloat16 autocast {bf16:.3f} s: bf16 / fp32 time {bf16 / fp32:.3f}")


def _precision_loop(args) -> None:
    rates: dict[str, list[float]] = {"32-true": [], "bf16-mixed": []}
    for r in range(args.precision_loop):
        for precision, got in rates.items():
            ips, per_step, _ = _demo_config_throughput(args.demo_config, args.demo_config_steps,
                                                       ("--trainer.precision", precision))
            got.append(ips)
            print(f"round {r + 1}, {precision}: {ips:.2f} images/s ({per_step:.3f} s/step)", flush=True)
    fp32, bf16 = (_median(v) for v in rates.values())
    print(f"# {args.demo_config} through the CLI, data included, median of {args.precision_loop} rounds of "
          f"{args.demo_config_steps} steps: float32 {fp32:.2f} images/s, bf16-mixed {bf16:.2f}: bf16 / fp32 "
          f"images/s {bf16 / fp32:.3f}")


def _demo_config_throughput(config: str, steps: int, extra: tuple[str, ...] = ()) -> tuple[float, float, int]:
    import tempfile

    from lightning.pytorch import Callback

    from epos_lightning.cli import run_cli

    class StepTimes(Callback):
        def __init__(self):
            self.t = []

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            self.t.append(time.perf_counter())

    warm = 5
    with tempfile.TemporaryDirectory() as tmp:
        cli = run_cli(["-c", config, "--trainer.max_steps", str(warm + steps), "--trainer.limit_val_batches", "0",
                       "--trainer.logger.init_args.save_dir", tmp, "--trainer.enable_checkpointing", "false",
                       "--trainer.callbacks", "[]", "--model.log_images_every_n_steps", "0", *extra], run=False)
        timer = StepTimes()
        cli.trainer.callbacks.append(timer)
        cli.trainer.fit(cli.model, cli.datamodule)
    per_step = (timer.t[-1] - timer.t[warm - 1]) / steps
    bs = cli.datamodule.batch_size
    return bs / per_step, per_step, bs


if __name__ == "__main__":
    sys.exit(run_command(main))
