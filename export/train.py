"""Train UDP (Rotation Estimator + LSTM denoiser) end to end.

    python -m export.train --config edge --data data/cmu --out runs/edge [--steps N] [--resume]
    torchrun --nproc_per_node 2 -m export.train ...          # DDP (gloo on CPU, nccl on GPUs)

Losses (spec §7.2): 5·MSE(x̂₀, x₀) over all channels + 1·L1 on the 6D channels + 5·MSE on translation
+ 0.3·MSE of root speed (m/s) after the first 10 % of steps. Adam(lr, wd), grad-norm clip 5, StepLR.
Writes ``RUN_DIR/last.pt`` (resume), ``best.pt`` (lowest validation loss), ``config.json``, ``log.jsonl``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from udp_edge.diffusion import Schedule

from .data import Batch, WindowSampler
from .models import CONFIGS, ModelConfig, UDPModel, load_checkpoint


def to_tensors(b: Batch, device) -> dict:
    return {k: torch.as_tensor(getattr(b, k), device=device) for k in b.__dataclass_fields__}


def losses(net: nn.Module, cfg: ModelConfig, t: dict, alpha_bar: torch.Tensor, vel_weight: float,
           gen: torch.Generator | None = None):
    """``net`` is the :class:`UDPModel` or its DDP wrapper."""
    x0 = t["target"]
    B = x0.shape[0]
    steps = torch.randint(0, cfg.diffusion_steps, (B,), generator=gen, device=x0.device)
    noise = torch.randn(x0.shape, generator=gen, device=x0.device)
    ab = alpha_bar[steps][:, None, None]
    x_t = ab.sqrt() * x0 + (1 - ab).sqrt() * noise
    x0_hat = net(t["x_imu"], t["layout"], t["mirrored"], t["scale"], t["history"], t["ar"], x_t, steps)
    # per-joint weights (B, 24) on the rotation dims: 0 where the clip's rig cannot express a joint
    # (export.data.RIG_UNEXPRESSED); means over what is weighted, so all-ones is the plain mean
    w = t["joint_weight"].repeat_interleave(6, -1)[:, None, :].expand(-1, x0.shape[1], -1)  # (B, N, 144)
    err = x0_hat - x0
    n_rot = w.sum().clamp_min(1.0)
    l_simple = ((err[..., :144] ** 2 * w).sum() + (err[..., 144:] ** 2).sum()) / (n_rot + err[..., 144:].numel())
    l_6d = (err[..., :144].abs() * w).sum() / n_rot
    l_tran = (err[..., 144:] ** 2).mean()
    sp = lambda x: 60.0 * (x[:, 1:, 144:] - x[:, :-1, 144:]).norm(dim=-1)  # noqa: E731
    l_vel = ((sp(x0_hat) - sp(x0)) ** 2).mean()
    total = 5.0 * l_simple + 1.0 * l_6d + 5.0 * l_tran + vel_weight * l_vel
    return total, {"simple": l_simple.item(), "6d": l_6d.item(), "tran": l_tran.item(), "vel": l_vel.item()}


def _ddp():
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend)
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def train(cfg: ModelConfig, data: Path, out: Path, steps: int, batch: int = 64, lr: float = 1e-3,
          weight_decay: float = 1e-5, seed: int = 17, val_every: int = 200, resume: bool = False,
          val_batches: int = 4, progress: bool = True, threads: int | None = None,
          train_splits: tuple[str, ...] = ("train",), time_warp: tuple[float, float] | None = None,
          train_fraction: float = 1.0, exclude_sources: tuple[str, ...] = (), mask_unexpressed: bool = False) -> dict:
    """Train ``cfg`` on the ``train_splits`` of ``data`` (see ``export.data``) and checkpoint to ``out``.

    ``time_warp=(lo, hi)`` plays training windows back at a random speed in that range; ``train_fraction``
    trains on that share of the takes (``export.data.in_subset``), for a learning curve; ``exclude_sources``
    leaves whole sources out of training (validation keeps them, so checkpoints are chosen as before);
    ``mask_unexpressed`` leaves the joints a rig cannot express out of the rotation losses
    (``export.data.RIG_UNEXPRESSED``), in training and validation.
    """
    from tqdm import tqdm

    rank, world = _ddp()
    if threads:
        torch.set_num_threads(threads)
    # Ablations zero whole input blocks: the weights behind them get no gradient, only weight decay, and
    # their Adam moments sink into denormal floats, which made CPU steps ~9x slower after ~800 steps.
    torch.set_flush_denormal(True)
    device = torch.device(f"cuda:{rank % torch.cuda.device_count()}" if torch.cuda.is_available() else "cpu")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    model = UDPModel(cfg).to(device)
    sched = Schedule.linear_alpha_bar(cfg.diffusion_steps)
    alpha_bar = torch.as_tensor(sched.alpha_bar, dtype=torch.float32, device=device)
    opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=weight_decay)
    lr_sched = torch.optim.lr_scheduler.StepLR(opt, step_size=max(1, steps // 3), gamma=0.33)
    start, best = 0, float("inf")
    if resume and not (out / "last.pt").is_file() and rank == 0:
        print(f"--resume: no {out / 'last.pt'} yet: starting from step 0", file=sys.stderr)
    if resume and (out / "last.pt").is_file():
        ck = load_checkpoint(out / "last.pt", device)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optim"])
        lr_sched.load_state_dict(ck["lr_sched"])
        start, best = ck["step"], ck["best"]
    net = nn.parallel.DistributedDataParallel(model) if world > 1 else model
    train_s = WindowSampler(data, train_splits, cfg.history, cfg.segment, seed=seed + 1000 * rank + start,
                            time_warp=time_warp, fraction=train_fraction, exclude_sources=exclude_sources,
                            mask_unexpressed=mask_unexpressed)
    val_s = WindowSampler(data, "val", cfg.history, cfg.segment, augment=True, seed=12345, mask_unexpressed=mask_unexpressed)
    val_batches_fixed = [val_s.sample(batch) for _ in range(val_batches)]
    (out / "config.json").write_text(json.dumps({"model": cfg.to_dict(), "data": str(data), "batch": batch, "lr": lr,
                                                 "weight_decay": weight_decay, "seed": seed, "steps": steps,
                                                 "world_size": world, "train_splits": list(train_splits),
                                                 "time_warp": list(time_warp) if time_warp else None,
                                                 "train_fraction": train_fraction,
                                                 "exclude_sources": list(exclude_sources),
                                                 "mask_unexpressed": mask_unexpressed,
                                                 "train_frames": train_s.frames}, indent=2))
    log = open(out / "log.jsonl", "a") if rank == 0 else None
    gen = torch.Generator(device=device).manual_seed(seed + rank + start)
    t0 = time.time()
    bar = tqdm(range(start, steps), desc=f"train {cfg.name}", disable=True if not progress or rank != 0 else None, initial=start, total=steps)
    rec = {}
    for step in bar:
        model.train()
        t = to_tensors(train_s.sample(batch), device)
        vel_w = 0.3 if step >= steps // 10 else 0.0
        loss, parts = losses(net, cfg, t, alpha_bar, vel_w, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        lr_sched.step()
        bar.set_postfix(loss=f"{loss.item():.4f}")
        last = step + 1 == steps
        if (step + 1) % val_every == 0 or last:
            vl = validate(model, val_batches_fixed, alpha_bar, device)
            rec = {"step": step + 1, "train_loss": loss.item(), **{f"train_{k}": v for k, v in parts.items()},
                   "val_loss": vl, "lr": lr_sched.get_last_lr()[0], "wall_s": round(time.time() - t0, 1)}
            if rank == 0:
                log.write(json.dumps(rec) + "\n")
                log.flush()
                ck = {"model": model.state_dict(), "optim": opt.state_dict(), "lr_sched": lr_sched.state_dict(),
                      "step": step + 1, "best": min(best, vl), "config": cfg.to_dict()}
                torch.save(ck, out / "last.pt")
                if vl < best:
                    best = vl
                    torch.save(ck, out / "best.pt")
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    if log:
        log.close()
    return rec


@torch.no_grad()
def validate(model: UDPModel, batches: list[Batch], alpha_bar: torch.Tensor, device) -> float:
    model.eval()
    gen = torch.Generator(device=device).manual_seed(0)
    vals = [losses(model, model.cfg, to_tensors(b, device), alpha_bar, 0.3, gen)[0].item() for b in batches]
    return float(np.mean(vals))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m export.train", description="train UDP")
    p.add_argument("--config", choices=sorted(CONFIGS), default="edge")
    p.add_argument("--data", type=Path, required=True, help="folder written by python -m export.data")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--weight-decay", type=float, default=1e-5)
    p.add_argument("--seed", type=int, default=17)
    p.add_argument("--val-every", type=int, default=200)
    p.add_argument("--segment", type=int, default=None, help="override the config's segment length")
    p.add_argument("--inputs", choices=["full", "no_spl", "imu_only"], default="full", help="input ablation")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/last.pt")
    p.add_argument("--train-splits", default="train",
                   help="comma-separated splits to train on (default train; 'train,unseen' = every non-validation "
                        "take, the split of models before the unseen split)")
    p.add_argument("--time-warp", default=None, metavar="LO,HI",
                   help="play training windows back at a random speed in [LO, HI], e.g. 0.7,1.4 (default: off)")
    p.add_argument("--train-fraction", type=float, default=1.0,
                   help="train on this share of the takes (nested subsets, for a learning curve; default 1)")
    p.add_argument("--exclude-sources", default="", metavar="SRC[,SRC]",
                   help="leave these sources (index.csv 'source') out of training, e.g. jump_cmu_deepmimic")
    p.add_argument("--mask-unexpressed", action="store_true",
                   help="leave the joints a rig cannot express (export.data.RIG_UNEXPRESSED: DeepMimic's toes, collars, "
                   "head, elbows, hands) out of the rotation losses of its clips")
    a = p.parse_args(argv)
    if not 0 < a.train_fraction <= 1:
        p.error(f"--train-fraction: expected a share in (0, 1], got {a.train_fraction}")
    splits = tuple(x.strip() for x in a.train_splits.split(",") if x.strip())
    if not splits or not set(splits) <= {"train", "unseen", "val"}:
        p.error(f"--train-splits: expected names from train,unseen,val, got {a.train_splits!r}")
    warp = None
    if a.time_warp:
        try:
            lo, hi = (float(x) for x in a.time_warp.split(","))
        except ValueError:
            p.error(f"--time-warp: expected LO,HI (two numbers), got {a.time_warp!r}")
        if not 0 < lo <= hi:
            p.error(f"--time-warp: expected 0 < LO <= HI, got {a.time_warp!r}")
        warp = (lo, hi)
    cfg = CONFIGS[a.config] if a.segment is None else replace(CONFIGS[a.config], segment=a.segment)
    cfg = replace(cfg, inputs=a.inputs, name=cfg.name if a.inputs == "full" else f"{cfg.name}_{a.inputs}")
    if not (a.data / "meta.json").is_file():
        p.error(f"--data {a.data}: no meta.json (write the dataset with python -m export.data ... --out {a.data})")
    try:
        rec = train(cfg, a.data, a.out, a.steps, a.batch, a.lr, a.weight_decay, a.seed, a.val_every, a.resume,
                    threads=a.threads, train_splits=splits, time_warp=warp, train_fraction=a.train_fraction,
                    exclude_sources=tuple(x.strip() for x in a.exclude_sources.split(",") if x.strip()),
                    mask_unexpressed=a.mask_unexpressed)
    except ValueError as e:  # a checkpoint --resume cannot read, a dataset without what the run needs
        print(f"python -m export.train: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(rec))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
